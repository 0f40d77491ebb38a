"""The README's client example runs against a real server on the bundled models."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[2] / "README.md"


def _client_example() -> str:
    text = README.read_text()
    marker = text.index("<!-- readme-client-example")
    match = re.search(r"```python\n(.*?)```", text[marker:], re.S)
    assert match, "the README lost its client example"
    return match.group(1)


def test_readme_client_example_runs():
    from rndf_server import ServerConfig, run_server
    from rndf_server.config import bundled_model_dir

    if not any(Path(bundled_model_dir()).glob("*.safetensors")):
        pytest.fail("no bundled model in rndf/models: the README's main command would serve nothing")
    code = _client_example()
    assert len([line for line in code.splitlines() if line.strip()]) <= 8
    config = ServerConfig(address="127.0.0.1:0", torch_threads=1)
    with run_server(config) as server:
        code = code.replace("localhost:50051", f"127.0.0.1:{server.port}")
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(code, str(README), "exec"), {})
    assert out.getvalue().strip() == "(1, 8) (1, 8, 7)"
