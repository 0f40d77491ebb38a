from rndf_client._gen.rndf.v1 import tensor_pb2 as _tensor_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ForwardKinematicsRequest(_message.Message):
    __slots__ = ("model_id", "q", "return_jacobian")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    Q_FIELD_NUMBER: _ClassVar[int]
    RETURN_JACOBIAN_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    q: _tensor_pb2.Tensor
    return_jacobian: bool
    def __init__(self, model_id: _Optional[str] = ..., q: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., return_jacobian: _Optional[bool] = ...) -> None: ...

class ForwardKinematicsResponse(_message.Message):
    __slots__ = ("model_id", "model_version", "link_poses", "jacobian")
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    LINK_POSES_FIELD_NUMBER: _ClassVar[int]
    JACOBIAN_FIELD_NUMBER: _ClassVar[int]
    model_id: str
    model_version: str
    link_poses: _tensor_pb2.Tensor
    jacobian: _tensor_pb2.Tensor
    def __init__(self, model_id: _Optional[str] = ..., model_version: _Optional[str] = ..., link_poses: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ..., jacobian: _Optional[_Union[_tensor_pb2.Tensor, _Mapping]] = ...) -> None: ...
