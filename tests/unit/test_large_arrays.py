"""rndf.large_arrays: float32 CPU tensors, on huge pages above the heap's mmap threshold."""

from __future__ import annotations

import gc

import torch

import rndf.large_arrays as large_arrays
from rndf.large_arrays import MMAP_THRESHOLD_BYTES, empty_float32


def test_small_arrays_come_from_torch_and_large_ones_from_their_own_mapping():
    small = empty_float32((10, 29, 23))
    assert small.dtype == torch.float32 and small.shape == (10, 29, 23) and small.is_contiguous()
    rows = MMAP_THRESHOLD_BYTES // (4 * 29 * 23) + 1
    large = empty_float32((rows, 29, 23))
    assert large.dtype == torch.float32 and large.shape == (rows, 29, 23) and large.is_contiguous()
    assert large.untyped_storage().data_ptr() % 4096 == 0
    large.fill_(2.5)  # writable, every element
    assert float(large.min()) == float(large.max()) == 2.5


def test_a_view_keeps_the_mapping_alive(monkeypatch):
    monkeypatch.setattr(large_arrays, "MMAP_THRESHOLD_BYTES", 1)
    view = empty_float32((64, 3))[10:20]
    view.fill_(1.0)
    gc.collect()
    assert float(view.sum()) == 30.0
