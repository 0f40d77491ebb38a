"""Where a run trains, and how the reports name it."""

from __future__ import annotations

import platform

import torch

from rndf.device import resolve_device

__all__ = ["describe_hardware", "select_device"]


def select_device(name: str) -> torch.device:
    """``auto`` -> cuda:N when available, else cpu (:func:`rndf.device.resolve_device`, the
    server's too); a CUDA device that is not there raises DeviceUnavailable, a ValueError."""
    return resolve_device(name)


def describe_hardware(device: torch.device) -> str:
    """Processor or GPU name and the torch thread count, for reports."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads"
