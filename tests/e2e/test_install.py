"""The README's install commands from a fresh venv: the client alone (no torch), its example
and rndf-query against a server of the project venv, and the extras' commands refusing
with the extra to install."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
README = REPO / "README.md"

pytestmark = pytest.mark.slow  # a venv, a wheel and pip: about a minute


def _block(marker: str, language: str) -> str:
    text = README.read_text()
    match = re.search(rf"```{language}\n(.*?)```", text[text.index(f"<!-- {marker}"):], re.S)
    assert match, f"the README lost its {marker} block"
    return match.group(1)


def _commands(block: str, program: str) -> list[str]:
    """The lines of a README sh block that run ``program``, comments dropped."""
    lines = [line.split("  #")[0].strip() for line in block.splitlines()]
    return [line for line in lines if line.startswith(program + " ")]


@pytest.fixture(scope="module")
def client_venv(tmp_path_factory) -> dict[str, str]:
    """A fresh venv with the client installed by the README's install block; its environment."""
    root = tmp_path_factory.mktemp("client-venv") / "venv"
    venv.EnvBuilder(with_pip=True).create(root)
    env = {**os.environ, "VIRTUAL_ENV": str(root), "PATH": f"{root / 'bin'}{os.pathsep}{os.environ['PATH']}"}
    env.pop("PYTHONPATH", None)
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", _block("readme-install", "sh")], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    return env


def _run(env: dict[str, str], *argv: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(list(argv), env=env, capture_output=True, text=True, timeout=timeout,
                          cwd=env["VIRTUAL_ENV"])


def test_the_install_is_the_client_alone(client_venv):
    python = str(Path(client_venv["VIRTUAL_ENV"]) / "bin" / "python")
    listed = _run(client_venv, python, "-m", "pip", "list", "--format=freeze").stdout.lower()
    names = {line.split("==")[0] for line in listed.splitlines()}
    assert {"rndf", "numpy", "grpcio", "protobuf"} <= names
    assert not names & {"torch", "trimesh", "pytorch-kinematics", "scipy", "matplotlib"}
    where = _run(client_venv, python, "-c", "import rndf_client; print(rndf_client.__file__)")
    assert where.returncode == 0 and where.stdout.startswith(client_venv["VIRTUAL_ENV"])  # not the clone


@pytest.mark.parametrize(("command", "extra"), [("rndf-server", "server"), ("rndf-train", "train"),
                                                ("rndf-bench", "bench")])
def test_the_extras_commands_say_which_extra(client_venv, command, extra):
    done = _run(client_venv, str(Path(client_venv["VIRTUAL_ENV"]) / "bin" / command), "--help")
    assert done.returncode == 2 and done.stdout == ""
    assert f"{command} needs the {extra} extra" in done.stderr
    assert f"pip install 'rndf[{extra}]'" in done.stderr
    assert "Traceback" not in done.stderr and "missing: torch" in done.stderr


def test_installing_from_the_clone_itself(client_venv):
    python = str(Path(client_venv["VIRTUAL_ENV"]) / "bin" / "python")
    # the README's other way: pip install /path/to/clone (reinstalled over the wheel's install)
    done = _run(client_venv, python, "-m", "pip", "install", "-q", "--force-reinstall", "--no-deps",
                str(REPO), timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    version = _run(client_venv, python, "-c", "import importlib.metadata as m; print(m.version('rndf'))")
    assert version.stdout.strip() == "0.1.0"


def test_the_readme_client_example_and_rndf_query_against_a_server(client_venv):
    from rndf_server import ServerConfig, run_server

    example = _block("readme-client-example", "python")
    queries = _commands(README.read_text().split("## Serving", 1)[1], "rndf-query")
    assert len(queries) >= 3  # models, distance, collision
    with run_server(ServerConfig(address="127.0.0.1:0", torch_threads=1)) as server:
        address = f"127.0.0.1:{server.port}"
        python = str(Path(client_venv["VIRTUAL_ENV"]) / "bin" / "python")
        done = _run(client_venv, python, "-c", example.replace("localhost:50051", address))
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == "(1, 8) (1, 8, 7)"
        env = {**client_venv, "RNDF_ADDRESS": address}
        outputs = {}
        for line in queries:
            done = _run(env, *shlex.split(line))
            assert done.returncode == 0, f"{line}: {done.stderr}"
            outputs[line.split()[1]] = done.stdout
    models = outputs["models"]
    assert "rmse_all_mm" in models and "rmse_close_mm" in models
    # the README's figures are the ones rndf-query lists (close: k128 1.10, k64 1.30 mm)
    k128 = next(row for row in models.splitlines() if row.startswith("iiwa-rndf-k128"))
    k64 = next(row for row in models.splitlines() if row.startswith("iiwa-rndf-k64"))
    assert k128.split()[6:8] == ["1.20", "1.10"] and k64.split()[7:9] == ["1.22", "1.30"]  # k64 *
    assert "1.10 against 1.30 mm close RMSE, 1.20 against 1.22 mm over all samples" in README.read_text()
    assert "paired mode, 1 configuration x 1 point" in outputs["distance"]
    assert "model iiwa-rndf-k128" in outputs["collision"]
