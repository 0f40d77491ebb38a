from rndf_client._gen.rndf.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SceneUpdateMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SCENE_UPDATE_MODE_UNSPECIFIED: _ClassVar[SceneUpdateMode]
    SCENE_UPDATE_MODE_ADD: _ClassVar[SceneUpdateMode]
    SCENE_UPDATE_MODE_REPLACE: _ClassVar[SceneUpdateMode]
SCENE_UPDATE_MODE_UNSPECIFIED: SceneUpdateMode
SCENE_UPDATE_MODE_ADD: SceneUpdateMode
SCENE_UPDATE_MODE_REPLACE: SceneUpdateMode

class Vector3(_message.Message):
    __slots__ = ("x", "y", "z")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    Z_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    z: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., z: _Optional[float] = ...) -> None: ...

class Sphere(_message.Message):
    __slots__ = ("center", "radius")
    CENTER_FIELD_NUMBER: _ClassVar[int]
    RADIUS_FIELD_NUMBER: _ClassVar[int]
    center: Vector3
    radius: float
    def __init__(self, center: _Optional[_Union[Vector3, _Mapping]] = ..., radius: _Optional[float] = ...) -> None: ...

class Cuboid(_message.Message):
    __slots__ = ("center", "half_extents", "qw", "qx", "qy", "qz")
    CENTER_FIELD_NUMBER: _ClassVar[int]
    HALF_EXTENTS_FIELD_NUMBER: _ClassVar[int]
    QW_FIELD_NUMBER: _ClassVar[int]
    QX_FIELD_NUMBER: _ClassVar[int]
    QY_FIELD_NUMBER: _ClassVar[int]
    QZ_FIELD_NUMBER: _ClassVar[int]
    center: Vector3
    half_extents: Vector3
    qw: float
    qx: float
    qy: float
    qz: float
    def __init__(self, center: _Optional[_Union[Vector3, _Mapping]] = ..., half_extents: _Optional[_Union[Vector3, _Mapping]] = ..., qw: _Optional[float] = ..., qx: _Optional[float] = ..., qy: _Optional[float] = ..., qz: _Optional[float] = ...) -> None: ...

class Capsule(_message.Message):
    __slots__ = ("a", "b", "radius")
    A_FIELD_NUMBER: _ClassVar[int]
    B_FIELD_NUMBER: _ClassVar[int]
    RADIUS_FIELD_NUMBER: _ClassVar[int]
    a: Vector3
    b: Vector3
    radius: float
    def __init__(self, a: _Optional[_Union[Vector3, _Mapping]] = ..., b: _Optional[_Union[Vector3, _Mapping]] = ..., radius: _Optional[float] = ...) -> None: ...

class Primitive(_message.Message):
    __slots__ = ("sphere", "box", "capsule")
    SPHERE_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    CAPSULE_FIELD_NUMBER: _ClassVar[int]
    sphere: Sphere
    box: Cuboid
    capsule: Capsule
    def __init__(self, sphere: _Optional[_Union[Sphere, _Mapping]] = ..., box: _Optional[_Union[Cuboid, _Mapping]] = ..., capsule: _Optional[_Union[Capsule, _Mapping]] = ...) -> None: ...

class RegisterSceneRequest(_message.Message):
    __slots__ = ("model_id", "points", "primitives", "primitive_spacing", "ttl_s")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    PRIMITIVES_FIELD_NUMBER: _ClassVar[int]
    PRIMITIVE_SPACING_FIELD_NUMBER: _ClassVar[int]
    TTL_S_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    points: _tensor_pb2.Tensor
    primitives: _containers.RepeatedCompositeFieldContainer[Primitive]
    primitive_spacing: float
    ttl_s: float
    def __init__(self, model_id: _Optional[str] = ..., points: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., primitives: _Optional[_Iterable[_Union[Primitive, _Mapping]]] = ..., primitive_spacing: _Optional[float] = ..., ttl_s: _Optional[float] = ...) -> None: ...

class RegisterSceneResponse(_message.Message):
    __slots__ = ("scene",)
    SCENE_FIELD_NUMBER: _ClassVar[int]
    scene: SceneInfo
    def __init__(self, scene: _Optional[_Union[SceneInfo, _Mapping]] = ...) -> None: ...

class UpdateSceneRequest(_message.Message):
    __slots__ = ("scene_id", "mode", "points", "primitives", "primitive_spacing", "ttl_s")
    SCENE_ID_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    POINTS_FIELD_NUMBER: _ClassVar[int]
    PRIMITIVES_FIELD_NUMBER: _ClassVar[int]
    PRIMITIVE_SPACING_FIELD_NUMBER: _ClassVar[int]
    TTL_S_FIELD_NUMBER: _ClassVar[int]
    scene_id: str
    mode: SceneUpdateMode
    points: _tensor_pb2.Tensor
    primitives: _containers.RepeatedCompositeFieldContainer[Primitive]
    primitive_spacing: float
    ttl_s: float
    def __init__(self, scene_id: _Optional[str] = ..., mode: _Optional[_Union[SceneUpdateMode, str]] = ..., points: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., primitives: _Optional[_Iterable[_Union[Primitive, _Mapping]]] = ..., primitive_spacing: _Optional[float] = ..., ttl_s: _Optional[float] = ...) -> None: ...

class UpdateSceneResponse(_message.Message):
    __slots__ = ("scene",)
    SCENE_FIELD_NUMBER: _ClassVar[int]
    scene: SceneInfo
    def __init__(self, scene: _Optional[_Union[SceneInfo, _Mapping]] = ...) -> None: ...

class DeleteSceneRequest(_message.Message):
    __slots__ = ("scene_id",)
    SCENE_ID_FIELD_NUMBER: _ClassVar[int]
    scene_id: str
    def __init__(self, scene_id: _Optional[str] = ...) -> None: ...

class DeleteSceneResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class SceneInfo(_message.Message):
    __slots__ = ("scene_id", "model_id", "num_points", "ttl_s", "revision", "culled")
    SCENE_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    NUM_POINTS_FIELD_NUMBER: _ClassVar[int]
    TTL_S_FIELD_NUMBER: _ClassVar[int]
    REVISION_FIELD_NUMBER: _ClassVar[int]
    CULLED_FIELD_NUMBER: _ClassVar[int]
    scene_id: str
    model_id: str
    num_points: int
    ttl_s: float
    revision: int
    culled: bool
    def __init__(self, scene_id: _Optional[str] = ..., model_id: _Optional[str] = ..., num_points: _Optional[int] = ..., ttl_s: _Optional[float] = ..., revision: _Optional[int] = ..., culled: _Optional[bool] = ...) -> None: ...
