from rndf_client._gen.rndf.v1 import kinematics_pb2 as _kinematics_pb2
from rndf_client._gen.rndf.v1 import model_pb2 as _model_pb2
from rndf_client._gen.rndf.v1 import scene_pb2 as _scene_pb2
from rndf_client._gen.rndf.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class PointMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    POINT_MODE_UNSPECIFIED: _ClassVar[PointMode]
    POINT_MODE_PAIRED: _ClassVar[PointMode]
    POINT_MODE_CLOUD: _ClassVar[PointMode]
POINT_MODE_UNSPECIFIED: PointMode
POINT_MODE_PAIRED: PointMode
POINT_MODE_CLOUD: PointMode

class ListModelsRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class ListModelsResponse(_message.Message):
    __slots__ = ("models", "default_model_id")
    MODELS_FIELD_NUMBER: _ClassVar[int]
    DEFAULT_MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    models: _containers.RepeatedCompositeFieldContainer[_model_pb2.Model]
    default_model_id: str
    def __init__(self, models: _Optional[_Iterable[_Union[_model_pb2.Model, _Mapping]]] = ..., default_model_id: _Optional[str] = ...) -> None: ...

class GetModelRequest(_message.Message):
    __slots__ = ("model_id",)
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    def __init__(self, model_id: _Optional[str] = ...) -> None: ...

class GetModelResponse(_message.Message):
    __slots__ = ("model",)
    MODEL_FIELD_NUMBER: _ClassVar[int]
    model: _model_pb2.Model
    def __init__(self, model: _Optional[_Union[_model_pb2.Model, _Mapping]] = ...) -> None: ...

class DistanceRequest(_message.Message):
    __slots__ = ("model_id", "q", "points", "point_mode", "return_jacobian", "return_point_gradient", "min_over_links", "strict_joint_limits", "scene_id", "smooth_min_temperature")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    POINT_MODE_FIELD_NUMBER: _ClassVar[int]
    RETURN_JACOBIAN_FIELD_NUMBER: _ClassVar[int]
    RETURN_POINT_GRADIENT_FIELD_NUMBER: _ClassVar[int]
    MIN_OVER_LINKS_FIELD_NUMBER: _ClassVar[int]
    STRICT_JOINT_LIMITS_FIELD_NUMBER: _ClassVar[int]
    SCENE_ID_FIELD_NUMBER: _ClassVar[int]
    SMOOTH_MIN_TEMPERATURE_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    q: _tensor_pb2.Tensor
    points: _tensor_pb2.Tensor
    point_mode: PointMode
    return_jacobian: bool
    return_point_gradient: bool
    min_over_links: bool
    strict_joint_limits: bool
    scene_id: str
    smooth_min_temperature: float
    def __init__(self, model_id: _Optional[str] = ..., q: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., points: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., point_mode: _Optional[_Union[PointMode, str]] = ..., return_jacobian: _Optional[bool] = ..., return_point_gradient: _Optional[bool] = ..., min_over_links: _Optional[bool] = ..., strict_joint_limits: _Optional[bool] = ..., scene_id: _Optional[str] = ..., smooth_min_temperature: _Optional[float] = ...) -> None: ...

class DistanceResponse(_message.Message):
    __slots__ = ("model_id", "model_version", "distance", "closest_link", "jacobian", "point_gradient", "q_clamped")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    CLOSEST_LINK_FIELD_NUMBER: _ClassVar[int]
    JACOBIAN_FIELD_NUMBER: _ClassVar[int]
    POINT_GRADIENT_FIELD_NUMBER: _ClassVar[int]
    Q_CLAMPED_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    model_version: str
    distance: _tensor_pb2.Tensor
    closest_link: _tensor_pb2.Tensor
    jacobian: _tensor_pb2.Tensor
    point_gradient: _tensor_pb2.Tensor
    q_clamped: bool
    def __init__(self, model_id: _Optional[str] = ..., model_version: _Optional[str] = ..., distance: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., closest_link: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., jacobian: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., point_gradient: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., q_clamped: _Optional[bool] = ...) -> None: ...

class CheckCollisionRequest(_message.Message):
    __slots__ = ("model_id", "q", "obstacle_points", "safety_margin", "return_link_collided", "strict_joint_limits", "scene_id", "stop_at_first_collision")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    OBSTACLE_POINTS_FIELD_NUMBER: _ClassVar[int]
    SAFETY_MARGIN_FIELD_NUMBER: _ClassVar[int]
    RETURN_LINK_COLLIDED_FIELD_NUMBER: _ClassVar[int]
    STRICT_JOINT_LIMITS_FIELD_NUMBER: _ClassVar[int]
    SCENE_ID_FIELD_NUMBER: _ClassVar[int]
    STOP_AT_FIRST_COLLISION_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    q: _tensor_pb2.Tensor
    obstacle_points: _tensor_pb2.Tensor
    safety_margin: float
    return_link_collided: bool
    strict_joint_limits: bool
    scene_id: str
    stop_at_first_collision: bool
    def __init__(self, model_id: _Optional[str] = ..., q: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., obstacle_points: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., safety_margin: _Optional[float] = ..., return_link_collided: _Optional[bool] = ..., strict_joint_limits: _Optional[bool] = ..., scene_id: _Optional[str] = ..., stop_at_first_collision: _Optional[bool] = ...) -> None: ...

class CheckCollisionResponse(_message.Message):
    __slots__ = ("model_id", "model_version", "collided", "min_distance", "closest_link", "closest_point", "link_collided", "q_clamped", "first_collision", "num_checked")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    COLLIDED_FIELD_NUMBER: _ClassVar[int]
    MIN_DISTANCE_FIELD_NUMBER: _ClassVar[int]
    CLOSEST_LINK_FIELD_NUMBER: _ClassVar[int]
    CLOSEST_POINT_FIELD_NUMBER: _ClassVar[int]
    LINK_COLLIDED_FIELD_NUMBER: _ClassVar[int]
    Q_CLAMPED_FIELD_NUMBER: _ClassVar[int]
    FIRST_COLLISION_FIELD_NUMBER: _ClassVar[int]
    NUM_CHECKED_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    model_version: str
    collided: _tensor_pb2.Tensor
    min_distance: _tensor_pb2.Tensor
    closest_link: _tensor_pb2.Tensor
    closest_point: _tensor_pb2.Tensor
    link_collided: _tensor_pb2.Tensor
    q_clamped: bool
    first_collision: int
    num_checked: int
    def __init__(self, model_id: _Optional[str] = ..., model_version: _Optional[str] = ..., collided: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., min_distance: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., closest_link: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., closest_point: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., link_collided: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., q_clamped: _Optional[bool] = ..., first_collision: _Optional[int] = ..., num_checked: _Optional[int] = ...) -> None: ...

class StreamDistanceRequest(_message.Message):
    __slots__ = ("request_id", "distance", "check_collision")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    CHECK_COLLISION_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    distance: DistanceRequest
    check_collision: CheckCollisionRequest
    def __init__(self, request_id: _Optional[str] = ..., distance: _Optional[_Union[DistanceRequest, _Mapping]] = ..., check_collision: _Optional[_Union[CheckCollisionRequest, _Mapping]] = ...) -> None: ...

class StreamDistanceResponse(_message.Message):
    __slots__ = ("request_id", "distance", "check_collision", "error")
    REQUEST_ID_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    CHECK_COLLISION_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    request_id: str
    distance: DistanceResponse
    check_collision: CheckCollisionResponse
    error: QueryError
    def __init__(self, request_id: _Optional[str] = ..., distance: _Optional[_Union[DistanceResponse, _Mapping]] = ..., check_collision: _Optional[_Union[CheckCollisionResponse, _Mapping]] = ..., error: _Optional[_Union[QueryError, _Mapping]] = ...) -> None: ...

class QueryError(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: int
    message: str
    def __init__(self, code: _Optional[int] = ..., message: _Optional[str] = ...) -> None: ...
