"""docs/planning.md's scene example runs against a real server on the bundled models."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[2] / "docs" / "planning.md"


def test_the_scene_example_runs():
    from rndf_server import ServerConfig, run_server

    code = re.search(r"```python\n(.*?)```", DOC.read_text(), re.S).group(1)
    assert "Scene.register" in code
    with run_server(ServerConfig(address="127.0.0.1:0", torch_threads=1)) as server:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(code.replace("localhost:50051", f"127.0.0.1:{server.port}"), str(DOC), "exec"), {})
    n_points, free, first, checked = out.getvalue().split()
    assert int(n_points) > 100 and free in ("True", "False")
    assert (int(first) == -1 and int(checked) == 16) or int(checked) == int(first) + 1
