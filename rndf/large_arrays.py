"""Output arrays too large for the C library's heap, on transparent huge pages.

glibc serves an allocation above its largest mmap threshold (32 MiB on 64-bit Linux) by a fresh
``mmap`` every time, and the kernel then faults in and zeroes it 4 KiB at a time on first
write: a composite's dd/dq for 16,384 samples (16,384 x 29 x 23 float32, 44 MB) cost 18 ms of
page faults against 1.4 ms to fill memory already mapped, about as much as the arm network's
values for those samples. Mapped here with ``madvise(MADV_HUGEPAGE)``, the same array faults in
2 MiB at a time: 4.9 ms (measured on this project's 2-core VM, kernel THP mode "madvise").
Smaller arrays come from torch's allocator, whose freed blocks glibc hands out again unfaulted.

    dd_dq = empty_float32((n, links, joints))   # a CPU float32 tensor; freed with its last view
"""

from __future__ import annotations

import math
import mmap

import numpy as np
import torch
from torch import Tensor

__all__ = ["MMAP_THRESHOLD_BYTES", "empty_float32"]

# glibc's DEFAULT_MMAP_THRESHOLD_MAX on 64-bit: every malloc above it is a fresh mmap
MMAP_THRESHOLD_BYTES = 32 << 20
_ADVICE = getattr(mmap, "MADV_HUGEPAGE", None)  # Linux only


def empty_float32(shape: tuple[int, ...]) -> Tensor:
    """An uninitialised float32 CPU tensor of ``shape``: on huge pages where it is at least
    MMAP_THRESHOLD_BYTES and the platform has them, from torch otherwise."""
    nbytes = 4 * math.prod(shape)
    if nbytes < MMAP_THRESHOLD_BYTES or _ADVICE is None:
        return torch.empty(shape, dtype=torch.float32)
    region = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    try:
        region.madvise(_ADVICE)
    except OSError:  # huge pages turned off ("never"): plain pages, as torch's would be
        pass
    # the array holds the mapping; the tensor holds the array: unmapped with the last of them
    return torch.from_numpy(np.frombuffer(region, dtype=np.float32).reshape(shape))
