from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class JointType(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    JOINT_TYPE_UNSPECIFIED: _ClassVar[JointType]
    JOINT_TYPE_REVOLUTE: _ClassVar[JointType]
    JOINT_TYPE_CONTINUOUS: _ClassVar[JointType]
    JOINT_TYPE_PRISMATIC: _ClassVar[JointType]
JOINT_TYPE_UNSPECIFIED: JointType
JOINT_TYPE_REVOLUTE: JointType
JOINT_TYPE_CONTINUOUS: JointType
JOINT_TYPE_PRISMATIC: JointType

class Model(_message.Message):
    __slots__ = ("id", "version", "robot", "architecture", "accuracy", "compute_dtype", "device", "trained_box")
    ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    ROBOT_FIELD_NUMBER: _ClassVar[int]
    ARCHITECTURE_FIELD_NUMBER: _ClassVar[int]
    ACCURACY_FIELD_NUMBER: _ClassVar[int]
    COMPUTE_DTYPE_FIELD_NUMBER: _ClassVar[int]
    DEVICE_FIELD_NUMBER: _ClassVar[int]
    TRAINED_BOX_FIELD_NUMBER: _ClassVar[int]
    id: str
    version: str
    robot: Robot
    architecture: str
    accuracy: Accuracy
    compute_dtype: str
    device: str
    trained_box: Box
    def __init__(self, id: _Optional[str] = ..., version: _Optional[str] = ..., robot: _Optional[_Union[Robot, _Mapping]] = ..., architecture: _Optional[str] = ..., accuracy: _Optional[_Union[Accuracy, _Mapping]] = ..., compute_dtype: _Optional[str] = ..., device: _Optional[str] = ..., trained_box: _Optional[_Union[Box, _Mapping]] = ...) -> None: ...

class Box(_message.Message):
    __slots__ = ("lower", "upper")
    LOWER_FIELD_NUMBER: _ClassVar[int]
    UPPER_FIELD_NUMBER: _ClassVar[int]
    lower: _containers.RepeatedScalarFieldContainer[float]
    upper: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, lower: _Optional[_Iterable[float]] = ..., upper: _Optional[_Iterable[float]] = ...) -> None: ...

class Robot(_message.Message):
    __slots__ = ("name", "joints", "link_names")
    NAME_FIELD_NUMBER: _ClassVar[int]
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    LINK_NAMES_FIELD_NUMBER: _ClassVar[int]
    name: str
    joints: _containers.RepeatedCompositeFieldContainer[Joint]
    link_names: _containers.RepeatedScalarFieldContainer[str]
    def __init__(self, name: _Optional[str] = ..., joints: _Optional[_Iterable[_Union[Joint, _Mapping]]] = ..., link_names: _Optional[_Iterable[str]] = ...) -> None: ...

class Joint(_message.Message):
    __slots__ = ("name", "type", "lower", "upper", "trained_lower", "trained_upper")
    NAME_FIELD_NUMBER: _ClassVar[int]
    TYPE_FIELD_NUMBER: _ClassVar[int]
    LOWER_FIELD_NUMBER: _ClassVar[int]
    UPPER_FIELD_NUMBER: _ClassVar[int]
    TRAINED_LOWER_FIELD_NUMBER: _ClassVar[int]
    TRAINED_UPPER_FIELD_NUMBER: _ClassVar[int]
    name: str
    type: JointType
    lower: float
    upper: float
    trained_lower: float
    trained_upper: float
    def __init__(self, name: _Optional[str] = ..., type: _Optional[_Union[JointType, str]] = ..., lower: _Optional[float] = ..., upper: _Optional[float] = ..., trained_lower: _Optional[float] = ..., trained_upper: _Optional[float] = ...) -> None: ...

class Accuracy(_message.Message):
    __slots__ = ("rmse", "mae", "max_abs_error", "num_samples", "dataset", "extra")
    class ExtraEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    RMSE_FIELD_NUMBER: _ClassVar[int]
    MAE_FIELD_NUMBER: _ClassVar[int]
    MAX_ABS_ERROR_FIELD_NUMBER: _ClassVar[int]
    NUM_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    DATASET_FIELD_NUMBER: _ClassVar[int]
    EXTRA_FIELD_NUMBER: _ClassVar[int]
    rmse: float
    mae: float
    max_abs_error: float
    num_samples: int
    dataset: str
    extra: _containers.ScalarMap[str, float]
    def __init__(self, rmse: _Optional[float] = ..., mae: _Optional[float] = ..., max_abs_error: _Optional[float] = ..., num_samples: _Optional[int] = ..., dataset: _Optional[str] = ..., extra: _Optional[_Mapping[str, float]] = ...) -> None: ...
