"""rndf_server: the batched gRPC inference server of rndf (rndf.v1.RndfService).

    from rndf_server import ServerConfig, run_server

    with run_server(ServerConfig(address="127.0.0.1:0", model_dir="models/")) as server:
        print(server.address)  # the port actually bound

Modules, one job each: ``config`` (settings), ``registry`` (checkpoints -> models),
``compute`` (pure torch), ``batcher`` (dynamic batching), ``codec`` (messages <-> work),
``service`` (the servicer), ``auth``, ``metrics``, ``logs``, ``app`` (assembly) and
``main`` (the ``rndf-server`` entry point); ``testing`` makes tiny checkpoints for tests.
"""

from rndf_server.app import RunningServer, run_server
from rndf_server.config import ServerConfig
from rndf_server.errors import StartupError

__all__ = ["RunningServer", "ServerConfig", "StartupError", "run_server"]
