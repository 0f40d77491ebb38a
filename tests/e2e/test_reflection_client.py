"""A client with no access to our code discovers and calls the service by reflection."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from rndf.checkpoint import load_checkpoint
from rndf_server import ServerConfig, run_server
from rndf_server.testing import make_checkpoint

SCRIPT = Path(__file__).with_name("generic_reflection_client.py")


def test_generic_client_discovers_and_calls_distance(tmp_path):
    path = make_checkpoint(tmp_path / "arm.safetensors", model_id="arm", weight_gain=1.5)
    network = load_checkpoint(path).network
    config = ServerConfig(address="127.0.0.1:0", model_dir=tmp_path, torch_threads=1)
    with run_server(config) as server:
        # -I: isolated mode, so neither the repository nor the editable install is on sys.path
        # beyond site-packages; the script also asserts that it imported no rndf module.
        out = subprocess.run([sys.executable, "-I", str(SCRIPT), f"127.0.0.1:{server.port}"],
                             check=True, capture_output=True, text=True, timeout=60).stdout
    reply = json.loads(out)
    assert reply["service"] == "rndf.v1.RndfService"
    assert {"ListModels", "GetModel", "Distance", "CheckCollision", "StreamDistance"} <= set(
        reply["methods"])
    assert reply["model"] == "arm" and reply["shape"] == [1, 8]
    with torch.no_grad():
        expected = network(torch.zeros(1, 7), torch.tensor([[0.5, 0.0, 0.5]])).numpy()[0]
    np.testing.assert_allclose(reply["distance"], expected, atol=1e-6)
