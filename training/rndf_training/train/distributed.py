"""Data-parallel training across processes (``torchrun``): the process group, each rank's share
of a global batch, and the exact gradient of the global batch's RMSE.

    torchrun --standalone --nproc-per-node 2 -m rndf_training.cli fit --data D --out R

torchrun sets RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT; :func:`process_group`
joins the group by ``env://`` (gloo on the CPU, NCCL on CUDA, each rank on ``cuda:LOCAL_RANK``).
Without them (a plain ``rndf-train fit``), or with WORLD_SIZE 1, nothing is initialised and every
collective here is a no-op, so a single process trains exactly as before.

Every rank holds the same network (the same seed, and rank 0's parameters broadcast at the
start), draws the same global batch (the same generator) and takes its contiguous slice of it.
The loss is the RMSE over the global batch, sqrt(SSE / W) with SSE = sum_r SSE_r and W = sum_r W_r
over ranks r (W: the loss weights' sum, B L unweighted). Its gradient is
sum_r (W_r RMSE_r) g_r / (W RMSE), with g_r the gradient of rank r's own RMSE, whichever computed
it (the C kernel or autograd): each rank scales g_r by W_r RMSE_r, and one all-reduce sums those
together with the SSE_r and W_r. An average of the ranks' g_r, which is what
``torch.nn.parallel.DistributedDataParallel``'s hooks compute, is not that gradient (the RMSE is
not a mean), and those hooks do not see the C kernel's gradients, which it writes into ``.grad``
itself; so the ranks' gradients are reduced here, with ``torch.distributed``. Every rank then
clips and steps the same gradient, and the parameters stay equal on all of them.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import torch
import torch.distributed as dist

__all__ = ["SINGLE_PROCESS", "Distributed", "is_main_process", "process_group", "torchrun_world_size"]

logger = logging.getLogger(__name__)

T = TypeVar("T")
_CPU = torch.device("cpu")


def torchrun_world_size() -> int:
    """WORLD_SIZE as torchrun sets it; 1 without it."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def is_main_process() -> bool:
    """Whether this process is rank 0 (or the only one): the one that writes and prints."""
    return int(os.environ.get("RANK", "0")) == 0


@dataclass(frozen=True)
class Distributed:
    """This process's place among the ranks, and the collectives training uses. With
    world_size 1 every method returns its input (or runs its function) unchanged."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    collective_device: torch.device = _CPU  # where NCCL needs the tensors

    @property
    def active(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def share(self, index: torch.Tensor) -> torch.Tensor:
        """This rank's contiguous slice of a global batch (or validation) index, (N,) -> (~N / world,)."""
        if not self.active:
            return index
        return torch.tensor_split(index, self.world_size)[self.rank]

    def all_reduce_sum(self, tensor: torch.Tensor) -> torch.Tensor:
        """The sum over ranks of ``tensor``, a new tensor on its device."""
        if not self.active:
            return tensor
        summed = tensor.to(self.collective_device, copy=True)
        dist.all_reduce(summed, op=dist.ReduceOp.SUM)
        return summed.to(tensor.device)

    def all_reduce_max(self, value: float) -> float:
        """The largest of the ranks' ``value`` (the slowest rank's epoch time: all agree)."""
        if not self.active:
            return value
        tensor = torch.tensor([value], dtype=torch.float64, device=self.collective_device)
        dist.all_reduce(tensor, op=dist.ReduceOp.MAX)
        return float(tensor.item())

    def broadcast_parameters(self, parameters: list[torch.Tensor]) -> None:
        """Every rank's parameters set to rank 0's, in place."""
        if not self.active:
            return
        with torch.no_grad():
            for param in parameters:
                shared = param.detach().to(self.collective_device, copy=True)
                dist.broadcast(shared, src=0)
                param.copy_(shared.to(param.device))

    def from_main(self, compute: Callable[[], T]) -> T:
        """``compute()`` run on rank 0 alone, its result (any picklable value) on every rank; where
        it raises, every rank raises: rank 0 the error itself, the others a ValueError with its message."""
        if not self.active:
            return compute()
        outcome: list[Any] = [None]
        error: BaseException | None = None
        if self.is_main:
            try:
                outcome[0] = (True, compute())
            except Exception as exc:  # every rank must leave the collective below
                error = exc
                outcome[0] = (False, str(exc))
        dist.broadcast_object_list(outcome, src=0, device=self.collective_device)
        ok, value = outcome[0]
        if error is not None:
            raise error
        if not ok:
            raise ValueError(value)
        return value

    def reduce_rmse_gradients(self, gradients: list[torch.Tensor], rmse: float, weight_sum: float
                              ) -> tuple[float, float]:
        """Turn each rank's gradients of its own RMSE (``gradients``, set in place) into the
        gradient of the global batch's RMSE, from this rank's RMSE and loss-weight sum (B L
        unweighted); returns the global batch's (SSE, weight sum). See the module's docstring."""
        sse = rmse * rmse * weight_sum
        if not self.active:
            return sse, weight_sum
        # (sum of every gradient's numel + 2,): this rank's W_r RMSE_r g_r, then SSE_r and W_r
        scale = weight_sum * rmse
        packed = torch.cat([g.reshape(-1) * scale for g in gradients]
                           + [torch.tensor([sse, weight_sum], dtype=gradients[0].dtype,
                                           device=gradients[0].device)])
        packed = packed.to(self.collective_device)
        dist.all_reduce(packed, op=dist.ReduceOp.SUM)
        packed = packed.to(gradients[0].device)
        total_sse, total_weight = float(packed[-2]), float(packed[-1])
        total_rmse = math.sqrt(max(total_sse, 0.0) / total_weight)
        inverse = 1.0 / (total_weight * total_rmse) if total_rmse > 0 else 0.0
        offset = 0
        with torch.no_grad():
            for g in gradients:
                g.copy_(packed[offset:offset + g.numel()].view_as(g)).mul_(inverse)
                offset += g.numel()
        return total_sse, total_weight


SINGLE_PROCESS = Distributed()


@contextlib.contextmanager
def process_group(device: torch.device) -> Iterator[tuple[Distributed, torch.device]]:
    """Join torchrun's process group where WORLD_SIZE > 1 (and leave it at the end), else the
    single process: (this rank's Distributed, the device it trains on). ``device``: the run's
    device as configured; on CUDA each rank takes cuda:LOCAL_RANK instead."""
    world_size = torchrun_world_size()
    if world_size <= 1:
        yield SINGLE_PROCESS, device
        return
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    if device.type == "cuda":
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    initialised_here = not dist.is_initialized()
    if initialised_here:
        dist.init_process_group(backend=backend, init_method="env://")
    logger.info("rank %d of %d (local %d) on %s, %s", rank, world_size, local_rank, device, backend)
    try:
        yield Distributed(rank=rank, world_size=world_size, local_rank=local_rank,
                          collective_device=device if backend == "nccl" else _CPU), device
    finally:
        if initialised_here:
            dist.destroy_process_group()
