"""The torch device a ``--device`` name means, for the server and for training alike."""

from __future__ import annotations

import torch

__all__ = ["DeviceUnavailable", "resolve_device"]


class DeviceUnavailable(ValueError):
    """The device asked for is not there (no CUDA, or no CUDA device of that index)."""


def resolve_device(name: str) -> torch.device:
    """``auto`` -> cuda:N when available, else cpu; ``cuda`` or ``cuda:N`` without such a GPU
    raises DeviceUnavailable. A CUDA device comes back with its index, so that logs and
    reports say "cuda:0"; a name torch does not know raises torch's RuntimeError."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    if device.type != "cuda":
        return device
    if not torch.cuda.is_available():
        raise DeviceUnavailable(f"device {name!r} asked for, but torch sees no CUDA device")
    index = torch.cuda.current_device() if device.index is None else device.index
    if index >= torch.cuda.device_count():
        count = torch.cuda.device_count()
        raise DeviceUnavailable(f"device {name!r} asked for, but torch sees {count} CUDA devices")
    return torch.device("cuda", index)
