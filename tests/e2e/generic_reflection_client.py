"""A generic gRPC client that knows nothing of rndf: it discovers the service through
server reflection, builds request messages from the reflected descriptors, and calls
ListModels and Distance (what grpcurl does). Run as a script:

    python generic_reflection_client.py HOST:PORT

Imports only grpcio, grpcio-reflection, protobuf and the stdlib, and refuses to run if
any rndf module is importable from its path.
"""

from __future__ import annotations

import base64
import json
import struct
import sys

import grpc
from google.protobuf import descriptor_pool, json_format, message_factory
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)


def main(address: str) -> int:
    assert not any(name.startswith("rndf") for name in sys.modules), "rndf code was imported"
    with grpc.insecure_channel(address) as channel:
        database = ProtoReflectionDescriptorDatabase(channel)
        services = [s for s in database.get_services() if not s.startswith("grpc.")]
        pool = descriptor_pool.DescriptorPool(database)
        service = pool.FindServiceByName(services[0])
        methods = {m.name: m for m in service.methods}

        def call(name: str, request_json: dict) -> dict:
            method = methods[name]
            request_class = message_factory.GetMessageClass(method.input_type)
            response_class = message_factory.GetMessageClass(method.output_type)
            rpc = channel.unary_unary(
                f"/{service.full_name}/{name}",
                request_serializer=request_class.SerializeToString,
                response_deserializer=response_class.FromString,
            )
            request = json_format.ParseDict(request_json, request_class())
            return json_format.MessageToDict(rpc(request, timeout=10))

        listing = call("ListModels", {})
        model = listing["models"][0]
        m = len(model["robot"]["joints"])
        q = struct.pack(f"<{m}f", *([0.0] * m))
        p = struct.pack("<3f", 0.5, 0.0, 0.5)
        def tensor(data: bytes, shape: list[int]) -> dict:
            return {"dtype": "DATA_TYPE_FLOAT32", "shape": shape, "data": base64.b64encode(data).decode()}

        reply = call("Distance", {"modelId": model["id"], "q": tensor(q, [1, m]),
                                  "points": tensor(p, [1, 3]), "pointMode": "POINT_MODE_PAIRED"})
        distance = reply["distance"]
        raw = base64.b64decode(distance["data"])
        values = struct.unpack(f"<{len(raw) // 4}f", raw)
        print(json.dumps({"service": service.full_name, "methods": sorted(methods),
                          "model": model["id"], "shape": [int(s) for s in distance["shape"]],
                          "distance": values}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
