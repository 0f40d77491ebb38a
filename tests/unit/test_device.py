"""rndf.device.resolve_device, the one resolver the server and training share; rndf.bundled and
rndf.ports beside it."""

from __future__ import annotations

import socket

import pytest
import torch

from rndf.bundled import bundled_model_dir
from rndf.device import DeviceUnavailable, resolve_device
from rndf.ports import free_port


def test_cpu_and_auto_without_cuda(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(DeviceUnavailable, match="'cuda' asked for, but torch sees no CUDA device"):
        resolve_device("cuda")
    with pytest.raises(DeviceUnavailable, match="'cuda:1'"):
        resolve_device("cuda:1")
    assert issubclass(DeviceUnavailable, ValueError)  # training's CLI reports ValueErrors as usage errors


def test_cuda_comes_back_with_its_index(monkeypatch):
    """Without a GPU here, torch.cuda is stood in for: one device, current index 0."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    assert resolve_device("auto") == torch.device("cuda", 0)
    assert resolve_device("cuda") == torch.device("cuda", 0)
    assert str(resolve_device("cuda:0")) == "cuda:0"
    with pytest.raises(DeviceUnavailable, match="'cuda:1' asked for, but torch sees 1 CUDA devices"):
        resolve_device("cuda:1")


def test_an_unknown_name_is_torchs_error():
    with pytest.raises(RuntimeError):
        resolve_device("tpu")


def test_server_and_training_call_it(monkeypatch):
    from rndf_server.errors import StartupError
    from rndf_server.registry import resolve_device as server_resolve
    from rndf_training.train import select_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert server_resolve("auto") == select_device("auto") == torch.device("cpu")
    with pytest.raises(StartupError, match="torch sees no CUDA device"):
        server_resolve("cuda")
    with pytest.raises(DeviceUnavailable, match="torch sees no CUDA device"):
        select_device("cuda")


def test_bundled_model_dir_is_the_packages_models():
    import rndf
    from rndf_server.config import BUNDLED_DEFAULT_MODEL
    from rndf_server.config import bundled_model_dir as server_bundled

    assert server_bundled is bundled_model_dir
    assert bundled_model_dir().name == "models"
    assert bundled_model_dir().parent.samefile(rndf.__path__[0])
    assert (bundled_model_dir() / f"{BUNDLED_DEFAULT_MODEL}.safetensors").is_file()


def test_free_port_can_be_listened_on():
    port = free_port()
    assert 0 < port < 65536
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", port))
        sock.listen()
