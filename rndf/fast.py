"""Fast inference for RNDF: the same answers as ``rndf.networks``, in a fraction of the time.

    fast = fast_evaluator(network)                       # RNDF -> FastRNDF; others -> EagerEvaluator
    d = fast.distance(q, p)                              # q (B, m), p (B, 3) -> (B, L)
    d, dd_dq, dd_dp = fast.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
                                                         # (B, L), (B, L, m), (B, L, 3)
    d, link, dd_dq, dd_dp = fast.min_distance_and_gradient(q, p, wrt_q=True, wrt_p=True)
                                                         # (B, L), (B,) the closest link, (B, m), (B, 3)

``FastRNDF`` evaluates a snapshot of the network's weights. On the CPU in float32 it calls
the compiled C kernel of ``rndf.native`` (values and derivatives), where a C compiler is
found; elsewhere (CUDA, float64, no compiler, ``RNDF_NATIVE=0``) it runs a hand-written
torch pass: the L heads' weights stacked into (L, in, out) tensors by the network's layout
(``rndf.layout``), so that each head layer is one batched product over all heads; feature
passing summed in place; rows in chunks that stay in the L2 cache, on a pool of one-thread
workers on CPU; and the Jacobian from a hand-written reverse pass over all links at once
(``min_distance_and_gradient``: one reverse pass seeded at each row's closest link only).
Both give the eager network's answers to float32 rounding. What was measured to choose
this design: docs/bench/fast-path.md; ``rndf-bench`` measures every path side by side.

Pure torch (no CPU-only ops): runs on CUDA as on CPU (one chunk per 2^20 rows, no worker
pool). The weights are copied at construction: rebuild the evaluator after changing the
network's weights. The results carry no autograd graph (evaluation only; use
``rndf.networks.distance_and_jacobian`` to differentiate with respect to the parameters).
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import ClassVar, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from rndf.layout import KERNEL_TOPOLOGY
from rndf.native import NativeForward, NativeUnavailable, kernel_rows
from rndf.networks import (
    RNDF,
    DistanceJacobian,
    DistanceNetwork,
    MinDistanceGradient,
    check_inputs,
    check_links,
    distance_and_jacobian,
    min_distance_and_gradient,
)

__all__ = ["EagerEvaluator", "FastRNDF", "default_fast_chunks", "fast_evaluator"]

logger = logging.getLogger(__name__)

_gelu_backward = torch.ops.aten.gelu_backward.default


def default_fast_chunks(
    device: torch.device | str, threads: int | None = None, k: int = 64
) -> tuple[int, int]:
    """(values, Jacobian) rows per chunk for an RNDF of feature size ``k``.

    CPU: small, so that a chunk's stacked activations (L heads x rows x K floats, and for the
    Jacobian about ten such arrays) stay in the L2 caches of the ``threads`` cores that share
    each op (default: ``torch.get_num_threads()``): per thread 512 rows for values and
    32768 / K for the Jacobian (512 at K=64, 256 at K=128), the best of the sizes measured.
    CUDA: large, to fill the GPU.
    """
    if torch.device(device).type != "cpu":
        return 1 << 20, 65536
    threads = max(1, threads or torch.get_num_threads())
    return 512 * threads, max(64, 32768 // k) * threads


class _Evaluator:
    """What every evaluator here offers (duck-typed; see FastRNDF for the meaning)."""

    n_joints: int
    n_links: int
    device: torch.device
    dtype: torch.dtype

    def distance(self, q: Tensor, p: Tensor) -> Tensor:
        raise NotImplementedError

    def distance_and_jacobian(
        self, q: Tensor, p: Tensor, *, wrt_q: bool = True, wrt_p: bool = False
    ) -> DistanceJacobian:
        raise NotImplementedError

    def min_distance_and_gradient(
        self, q: Tensor, p: Tensor, *, wrt_q: bool = True, wrt_p: bool = False, link: Tensor | None = None
    ) -> MinDistanceGradient:
        raise NotImplementedError

    def __call__(self, q: Tensor, p: Tensor) -> Tensor:
        return self.distance(q, p)

    def _check(self, q: Tensor, p: Tensor) -> None:
        check_inputs(q, p, self.n_joints)
        if q.dtype != self.dtype or q.device != self.device:
            raise ValueError(
                f"q and p are {q.dtype} on {q.device} but the evaluator is {self.dtype} on "
                f"{self.device}; move them with .to(...)"
            )


class EagerEvaluator(_Evaluator):
    """The eager network behind the evaluator interface, in chunks (any architecture).

    Values under ``torch.inference_mode``; derivatives through
    ``rndf.networks.distance_and_jacobian`` (one forward, L reverse passes), the closest
    link's alone through ``rndf.networks.min_distance_and_gradient`` (one of each).
    """

    def __init__(
        self, network: DistanceNetwork, *, chunk_samples: int = 0, jacobian_chunk_samples: int = 0
    ) -> None:
        weight = next(network.parameters())
        self.network = network
        self.n_joints, self.n_links = network.n_joints, network.n_links
        self.device, self.dtype = weight.device, weight.dtype
        chunk, jacobian_chunk = (8192, 2048) if self.device.type == "cpu" else (1 << 20, 16384)
        self.chunk_samples = chunk_samples or chunk
        self.jacobian_chunk_samples = jacobian_chunk_samples or jacobian_chunk

    def distance(self, q: Tensor, p: Tensor) -> Tensor:
        self._check(q, p)
        step = self.chunk_samples
        with torch.inference_mode():
            parts = [self.network(q[i : i + step], p[i : i + step]) for i in range(0, q.shape[0], step)]
        return _cat(parts, q, (self.n_links,))

    def distance_and_jacobian(
        self, q: Tensor, p: Tensor, *, wrt_q: bool = True, wrt_p: bool = False
    ) -> DistanceJacobian:
        self._check(q, p)
        step = self.jacobian_chunk_samples
        with torch.no_grad():
            parts = [
                distance_and_jacobian(
                    self.network, q[i : i + step], p[i : i + step], wrt_q=wrt_q, wrt_p=wrt_p
                )
                for i in range(0, q.shape[0], step)
            ]
        m, n_links = self.n_joints, self.n_links
        return DistanceJacobian(
            _cat([r.d for r in parts], q, (n_links,)),
            _cat([r.dd_dq for r in parts if r.dd_dq is not None], q, (n_links, m)) if wrt_q else None,
            _cat([r.dd_dp for r in parts if r.dd_dp is not None], q, (n_links, 3)) if wrt_p else None,
        )

    def min_distance_and_gradient(
        self, q: Tensor, p: Tensor, *, wrt_q: bool = True, wrt_p: bool = False, link: Tensor | None = None
    ) -> MinDistanceGradient:
        """d (B, L), the closest link (B,) (or ``link`` where given) and its derivatives
        dd_dq (B, m), dd_dp (B, 3): ``rndf.networks.min_distance_and_gradient`` in chunks."""
        self._check(q, p)
        if link is not None:
            check_links(link, q.shape[0], self.n_links, q.device)
        step = self.jacobian_chunk_samples
        with torch.no_grad():
            parts = [
                min_distance_and_gradient(self.network, q[i : i + step], p[i : i + step], wrt_q=wrt_q,
                                          wrt_p=wrt_p, link=None if link is None else link[i : i + step])
                for i in range(0, q.shape[0], step)
            ]
        return MinDistanceGradient(
            _cat([r.d for r in parts], q, (self.n_links,)),
            torch.cat([r.link for r in parts]) if parts else q.new_zeros(0, dtype=torch.int64),
            _cat([r.dd_dq for r in parts if r.dd_dq is not None], q, (self.n_joints,)) if wrt_q else None,
            _cat([r.dd_dp for r in parts if r.dd_dp is not None], q, (3,)) if wrt_p else None,
        )


def _cat(parts: list[Tensor], like: Tensor, tail: tuple[int, ...]) -> Tensor:
    if not parts:  # B == 0
        return like.new_zeros((0, *tail))
    return parts[0] if len(parts) == 1 else torch.cat(parts)


_MIN_ROWS_PER_WORKER = 128  # a batch is spread over the workers in pieces of at least this


class _WorkerPool:
    """``n`` threads that each run torch with one intra-op thread: data parallelism over
    chunks instead of OpenMP inside every small op (no barrier per op; robust when other
    processes share the cores, where OpenMP teams stall on every op). One pool per size is
    shared by every evaluator of the process (``_WorkerPool.get``).

    ``torch.set_num_threads`` is per thread once a thread has run torch (its OpenMP team
    size and MKL's local setting) but also sets the default of threads that have not yet:
    the default is restored once the workers are set.
    """

    _pools: ClassVar[dict[int, _WorkerPool]] = {}
    _lock = threading.Lock()

    @classmethod
    def get(cls, n: int) -> _WorkerPool:
        with cls._lock:
            if n not in cls._pools:
                cls._pools[n] = cls(n)
            return cls._pools[n]

    @classmethod
    def _forget_all(cls) -> None:  # in a forked child: the threads did not come along
        cls._pools = {}
        cls._lock = threading.Lock()

    def __init__(self, n: int) -> None:
        self.n = n
        self.executor = ThreadPoolExecutor(n, thread_name_prefix="rndf-fast")
        self._threads: set[int] = set()
        ready = threading.Barrier(n + 1)

        def init() -> None:
            torch.set_num_threads(1)
            self._threads.add(threading.get_ident())
            ready.wait(timeout=60)

        previous = torch.get_num_threads()
        futures = [self.executor.submit(init) for _ in range(n)]
        try:
            ready.wait(timeout=60)  # every worker thread exists and is set
            for future in futures:
                future.result()
        finally:
            torch.set_num_threads(previous)

    def run(self, fn: Callable[[int, int], None], ranges: list[tuple[int, int]]) -> None:
        """``fn(start, stop)`` for every range, on the workers; re-raises the first error.
        Called from a worker itself, it runs inline (a worker waiting on its own pool
        could deadlock it)."""
        if threading.get_ident() in self._threads:
            for start, stop in ranges:
                fn(start, stop)
            return
        for future in [self.executor.submit(fn, start, stop) for start, stop in ranges]:
            future.result()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_WorkerPool._forget_all)


class FastRNDF(_Evaluator):
    """A fast evaluator of one RNDF network (a snapshot of its weights).

    Args:
        network: an ``rndf.networks.RNDF``; its dtype and device are kept (float32 or float64,
            CPU or CUDA). Dropout is ignored (evaluation).
        chunk_samples, jacobian_chunk_samples: rows per chunk for values and for
            values + derivatives; 0 = ``default_fast_chunks`` for the device and the threads
            that share a chunk (1 with workers, else torch's intra-op threads).
        workers: CPU only. 1: chunks run one after another in the calling thread, each op
            using torch's intra-op (OpenMP) threads. n > 1: chunks run on n threads of a
            private pool, each with one intra-op thread. 0 = ``torch.get_num_threads()``
            at construction. Ignored (1) on CUDA. Pools are shared by every evaluator of
            the process with the same number of workers. The native kernel instead shares
            each call's blocks between the calling thread and workers - 1 threads of its
            own.
        native: values and derivatives by the compiled C kernel (``rndf.native``; float32
            on CPU): None = where it can be built (else the torch path below, silently),
            True = required (NativeUnavailable if not), False = never.
        amx: the kernel's values pass on the AMX tile unit where there is one (bf16 parts,
            as exact as float32; see ``rndf.native``): None = unless ``RNDF_AMX=0``.

    Shapes: q (B, m) rad, p (B, 3) m -> d (B, L) m, dd_dq (B, L, m), dd_dp (B, L, 3).
    Agrees with the eager network to float32 rounding (about 1e-6 m; tests ask 1e-5 m) and
    with autograd's Jacobians to about 1e-6 of their norm (tests ask 1e-4).
    """

    def __init__(
        self,
        network: RNDF,
        *,
        chunk_samples: int = 0,
        jacobian_chunk_samples: int = 0,
        workers: int = 0,
        native: bool | None = None,
        amx: bool | None = None,
    ) -> None:
        if not isinstance(network, RNDF):
            raise TypeError(f"FastRNDF needs an RNDF network, got {type(network).__name__}")
        layout = network.layout
        layout.check_topology("FastRNDF")
        sd = {k: v.detach().clone() for k, v in network.state_dict().items()}
        layout.check_parameters(sd)
        weight = sd[f"{layout.backbone[0].name}.weight"]
        self.n_joints, self.n_links, self.k = network.n_joints, network.n_links, network.k
        self.device, self.dtype = weight.device, weight.dtype
        self._chunks = (chunk_samples, jacobian_chunk_samples)

        # backbone: W^T (in, out) and bias (out,); the reverse pass uses W (out, in)
        backbone = [dense.stacked(sd, self.n_links) for dense in layout.backbone]  # (1, out, in), (1, out)
        self._bb = [(w[0].T.contiguous(), b[0]) for w, b in backbone]
        self._bb_t = [w[0].contiguous() for w, _ in backbone]
        # the heads, one layer of every head per entry, in the layout's order (res1, res2,
        # fc_in, the tail): W (L, out, in) -> (L, in, out), b (L, out) -> (L, 1, out)
        self._heads = [(w.transpose(1, 2).contiguous(), b[:, None].contiguous())
                       for w, b in (dense.stacked(sd, self.n_links) for dense in layout.head_layers)]
        self._heads_t = [w.transpose(1, 2).contiguous() for w, _ in self._heads]  # (L, out, in)
        # the last layer's weight as a cotangent seed: (L, 1, the tail's last hidden width)
        self._seed = self._heads_t[-1]
        self._one = torch.ones((), dtype=self.dtype, device=self.device)
        if workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        self.workers = 1 if self.device.type != "cpu" else (workers or torch.get_num_threads())
        self._native = self._native_kernel(network, native, amx)
        # the torch path's threads (the native kernel has its own)
        self._pool = _WorkerPool.get(self.workers) if self.workers > 1 and self._native is None else None

    def _native_kernel(self, network: RNDF, native: bool | None, amx: bool | None) -> NativeForward | None:
        if native is False:
            return None
        try:
            if self.device.type != "cpu" or self.dtype != torch.float32:
                raise NativeUnavailable(f"the native kernel is for float32 on the CPU, not "
                                        f"{self.dtype} on {self.device}")
            return NativeForward(network, amx=amx)
        except NativeUnavailable as e:
            if native:
                raise
            logger.debug("values on the torch path: %s", e)
            return None

    @property
    def values_kernel(self) -> str:
        """What computes values and derivatives: "native" (the C kernel, rndf.native) or
        "torch"."""
        return "native" if self._native is not None else "torch"

    @property
    def uses_amx(self) -> bool:
        """Whether the native kernel takes its wider products from the AMX tile unit (rndf.native)."""
        return self._native is not None and self._native.amx

    # ------------------------------------------------------------------ public
    @property
    def chunk_samples(self) -> int:
        """Rows per chunk for values (0 at construction: the default for the device and
        the threads sharing a chunk at the time of the call)."""
        return self._chunks[0] or self._default_chunks()[0]

    @property
    def jacobian_chunk_samples(self) -> int:
        """Rows per chunk for values + derivatives (likewise)."""
        return self._chunks[1] or self._default_chunks()[1]

    def _default_chunks(self) -> tuple[int, int]:
        return default_fast_chunks(self.device, 1 if self.workers > 1 else None, self.k)

    def _ranges(self, n: int, step: int) -> list[tuple[int, int]]:
        """[start, stop) row ranges of at most ``step`` rows; with workers, a batch of
        fewer than ``workers`` chunks is split evenly so that every worker gets rows."""
        if self._pool is not None:
            step = min(step, max(_MIN_ROWS_PER_WORKER, -(-n // self.workers)))
        return [(i, min(i + step, n)) for i in range(0, n, step)]

    def _map(self, fn: Callable[[int, int], None], ranges: list[tuple[int, int]]) -> None:
        # grad and inference modes are per thread: the workers take the caller's, so that
        # they may write into outputs the caller made (under torch.inference_mode, say)
        inference = torch.is_inference_mode_enabled()

        def run(start: int, stop: int) -> None:
            with torch.inference_mode(inference), torch.no_grad():
                fn(start, stop)

        if self._pool is None:
            for start, stop in ranges:
                run(start, stop)
        elif ranges:  # even one range: a worker has one intra-op thread and never waits on OpenMP
            self._pool.run(run, ranges)

    def distance(self, q: Tensor, p: Tensor) -> Tensor:
        """q (B, m), p (B, 3) -> d (B, L)."""
        self._check(q, p)
        n = q.shape[0]
        out = q.new_empty((n, self.n_links))
        if self._native is not None:
            # checked above (_check); q contiguous or one row broadcast (kernel_rows), p
            # contiguous: the kernel's own checks are not repeated
            # one call: the kernel spreads its blocks over the calling thread and its own
            # pool threads (``workers`` in all), and releases the GIL
            self._native.forward_unchecked(kernel_rows(q), p.contiguous(), out, self.workers)
            return out

        def chunk(i: int, j: int) -> None:
            out[i:j] = self._values(q[i:j], p[i:j])

        self._map(chunk, self._ranges(n, self.chunk_samples))
        return out

    def distance_and_jacobian(
        self, q: Tensor, p: Tensor, *, wrt_q: bool = True, wrt_p: bool = False
    ) -> DistanceJacobian:
        """q (B, m), p (B, 3) -> (d (B, L), dd_dq (B, L, m) or None, dd_dp (B, L, 3) or None)."""
        self._check(q, p)
        if not (wrt_q or wrt_p):
            return DistanceJacobian(self.distance(q, p), None, None)
        n, m, n_links = q.shape[0], self.n_joints, self.n_links
        d = q.new_empty((n, n_links))
        dd_dq = q.new_empty((n, n_links, m)) if wrt_q else None
        dd_dp = q.new_empty((n, n_links, 3)) if wrt_p else None
        if self._native is not None:
            self._native.jacobian_unchecked(kernel_rows(q), p.contiguous(), d, dd_dq, dd_dp, self.workers)
            return DistanceJacobian(d, dd_dq, dd_dp)

        def chunk(i: int, j: int) -> None:
            d_i, dx = self._jacobian(q[i:j], p[i:j])  # (b, L), (L, b, m + 3)
            d[i:j] = d_i
            if dd_dq is not None:
                dd_dq[i:j] = dx[..., :m].transpose(0, 1)
            if dd_dp is not None:
                dd_dp[i:j] = dx[..., m:].transpose(0, 1)

        self._map(chunk, self._ranges(n, self.jacobian_chunk_samples))
        return DistanceJacobian(d, dd_dq, dd_dp)

    def min_distance_and_gradient(
        self, q: Tensor, p: Tensor, *, wrt_q: bool = True, wrt_p: bool = False, link: Tensor | None = None
    ) -> MinDistanceGradient:
        """q (B, m), p (B, 3) -> (d (B, L), link (B,) int64, dd_dq (B, m) or None, dd_dp (B, 3)
        or None): every link's distance, and the derivatives of one link per sample, the
        closest (the first of its smallest distances, as ``torch.min`` picks it) or
        ``link`` where given. One forward pass and one reverse pass seeded at that link only,
        where ``distance_and_jacobian`` does the reverse pass of every link: the kernel takes
        each row back through its own link's tail and the heads up to it (a block's rows in
        the order of their links), the torch path through every head up to the chunk's
        highest link (the other rows' cotangents zero there)."""
        self._check(q, p)
        if link is not None:
            check_links(link, q.shape[0], self.n_links, q.device)
        if not (wrt_q or wrt_p):
            d = self.distance(q, p)
            return MinDistanceGradient(d, d.min(dim=1).indices if link is None else link, None, None)
        n, m = q.shape[0], self.n_joints
        d = q.new_empty((n, self.n_links))
        chosen = q.new_empty(n, dtype=torch.int64) if link is None else link.contiguous()
        dd_dq = q.new_empty((n, m)) if wrt_q else None
        dd_dp = q.new_empty((n, 3)) if wrt_p else None
        if self._native is not None:
            self._native.closest_gradient_unchecked(kernel_rows(q), p.contiguous(), d, chosen, dd_dq, dd_dp,
                                                    link is None, self.workers)
            return MinDistanceGradient(d, chosen, dd_dq, dd_dp)

        def chunk(i: int, j: int) -> None:
            d_i, link_i, dx = self._closest(q[i:j], p[i:j], None if link is None else link[i:j])
            d[i:j] = d_i  # (b, L); dx (b, m + 3)
            chosen[i:j] = link_i
            if dd_dq is not None:
                dd_dq[i:j] = dx[:, :m]
            if dd_dp is not None:
                dd_dp[i:j] = dx[:, m:]

        self._map(chunk, self._ranges(n, self.jacobian_chunk_samples))
        return MinDistanceGradient(d, chosen, dd_dq, dd_dp)

    # ------------------------------------------------------------------ one chunk
    def _encode(self, q: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
        x = torch.cat([q, p], 1)  # (b, n), n = m + 3
        return x, torch.cat([x, torch.sin(x), torch.cos(x)], 1)  # (b, 3n)

    def _values(self, q: Tensor, p: Tensor) -> Tensor:
        """One chunk: q (b, m), p (b, 3) -> d (b, L) (a transposed view)."""
        _, enc = self._encode(q, p)
        a = enc
        for w, bias in self._bb:
            a = F.gelu(torch.addmm(bias, a, w))
        f = torch.cat([a, enc], 1)  # (b, K)
        b, n_links = f.shape[0], self.n_links
        (w1, b1), (w2, b2), (w_in, b_in), *rest = self._heads
        a1 = F.gelu(torch.baddbmm(b1, f.expand(n_links, b, -1), w1))  # (L, b, K/2)
        r = F.gelu(torch.baddbmm(f + b2, a1, w2))  # (L, b, K): residual block
        h = F.gelu(torch.baddbmm(b_in, r, w_in))  # (L, b, 64)
        for i in range(1, n_links):  # feature passing: cumulative sum over the heads
            h[i] += h[i - 1]
        a = h
        for i, (w, bias) in enumerate(rest):
            a = torch.baddbmm(bias, a, w)
            if i < len(rest) - 1:
                a = F.gelu(a)
        return a[..., 0].T  # (L, b, 1) -> (b, L)

    def _jacobian(self, q: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
        """One chunk: q (b, m), p (b, 3) -> d (b, L), dd/dx (L, b, m + 3)."""
        saved = self._saved_forward(q, p)
        f, n_links = saved.f, self.n_links
        b, k = f.shape[0], self.k
        # ---- reverse: the head MLPs after the feature sum, every link at once
        w1_t, w2_t, w_in_t, *_ = self._heads_t
        g_h = self._tails_reverse(saved, self._seed)  # (L, b, 64): dd_l / dH_l, H_l the summed feature
        # head j feeds outputs j..L-1 through the feature sum: push those L - j cotangents
        # back through its fc_in and residual block to the global feature f
        g_f = torch.zeros((n_links, b, k), dtype=f.dtype, device=f.device)  # dd_l / df
        for j in range(n_links):
            n = n_links - j
            c = g_h[j:] * saved.dg_in[j]  # (n, b, 64)
            c = torch.matmul(c, w_in_t[j]).mul_(saved.dg2[j])  # (n, b, K): at the residual sum
            u = torch.matmul(c, w2_t[j]).mul_(saved.dg1[j])  # (n, b, K/2)
            g = g_f[j:]
            g += c  # the residual's identity path
            g.view(n * b, k).addmm_(u.view(n * b, -1), w1_t[j])
        # ---- reverse: the backbone, all L cotangents as one batch
        return saved.d, self._backbone_reverse(saved, g_f)  # (b, L), (L, b, n)

    def _closest(self, q: Tensor, p: Tensor, link: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """One chunk, one link per row: q (b, m), p (b, 3), link (b,) int64 or None (each
        row's closest, the first of its smallest distances) -> d (b, L), link (b,),
        dd_link/dx (b, m + 3)."""
        saved = self._saved_forward(q, p)
        d, f = saved.d, saved.f
        if link is None:
            link = d.min(dim=1).indices  # (b,): the first link on ties, as DistanceWork takes it
        # heads beyond the chunk's highest link feed no seeded output: left out
        top = int(link.max()) + 1
        w1_t, w2_t, w_in_t, *_ = self._heads_t
        rows = torch.arange(f.shape[0], device=f.device)
        g_link = self._tails_reverse(saved, self._seed[:top], top)[link, rows]  # (b, 64): dd_link / dH_link
        # feature passing: h_j feeds H_j .. H_(L-1), of which only d_link is seeded, so its
        # cotangent is dd_link / dH_link for the heads j <= link and zero beyond
        reaches = torch.arange(top, device=f.device)[:, None] <= link[None, :]  # (top, b)
        c = (g_link * reaches[..., None]).mul_(saved.dg_in[:top])  # (top, b, 64)
        c = torch.bmm(c, w_in_t[:top]).mul_(saved.dg2[:top])  # (top, b, K): at the residual sums
        u = torch.bmm(c, w2_t[:top]).mul_(saved.dg1[:top])  # (top, b, K/2)
        g_f = torch.baddbmm(c, u, w1_t[:top]).sum(0, keepdim=True)  # (1, b, K): summed over the heads
        return d, link, self._backbone_reverse(saved, g_f)[0]  # (b, L), (b,), (b, n)

    def _saved_forward(self, q: Tensor, p: Tensor) -> _SavedForward:
        """One chunk's forward pass, keeping every GELU's derivative gelu'(z) (computed once
        per layer): q (b, m), p (b, 3)."""
        x, enc = self._encode(q, p)
        one = self._one
        a, dg_bb = enc, []
        for w, bias in self._bb:
            z = torch.addmm(bias, a, w)
            dg_bb.append(_gelu_backward(one.expand_as(z), z))
            a = F.gelu(z)
        f = torch.cat([a, enc], 1)
        b, n_links = f.shape[0], self.n_links
        (w1, b1), (w2, b2), (w_in, b_in), *rest = self._heads
        z = torch.baddbmm(b1, f.expand(n_links, b, -1), w1)  # (L, b, K/2)
        dg1 = _gelu_backward(one.expand_as(z), z)
        z = torch.baddbmm(f + b2, F.gelu(z), w2)  # (L, b, K)
        dg2 = _gelu_backward(one.expand_as(z), z)
        z = torch.baddbmm(b_in, F.gelu(z), w_in)  # (L, b, 64)
        dg_in = _gelu_backward(one.expand_as(z), z)
        h = F.gelu(z)
        for i in range(1, n_links):
            h[i] += h[i - 1]
        a, dg_rest = h, []
        for i, (w, bias) in enumerate(rest):
            a = torch.baddbmm(bias, a, w)
            if i < len(rest) - 1:
                dg_rest.append(_gelu_backward(one.expand_as(a), a))
                a = F.gelu(a)
        return _SavedForward(a[..., 0].T, x, f, dg_bb, dg1, dg2, dg_in, dg_rest)  # d: (L, b, 1) -> (b, L)

    def _tails_reverse(self, saved: _SavedForward, seed: Tensor, heads: int | None = None) -> Tensor:
        """The first ``heads`` (default all L) heads' tails in reverse: ``seed`` (heads, 1 or
        b, 8), the cotangent at the last layer's input (its weight times the output's
        cotangent) -> dd/dH (heads, b, 64), H the summed feature."""
        heads = self.n_links if heads is None else heads
        _, _, _, *rest_t = self._heads_t
        dg_rest = [dg[:heads] for dg in saved.dg_rest]
        c = seed * dg_rest[-1]  # (heads, b, 8)
        for w_t, dg in zip(reversed(rest_t[1:-1]), reversed(dg_rest[:-1]), strict=True):
            c = torch.bmm(c, w_t[:heads]).mul_(dg)
        return torch.bmm(c, rest_t[0][:heads])

    def _backbone_reverse(self, saved: _SavedForward, g_f: Tensor) -> Tensor:
        """Cotangents at the feature f, g_f (c, b, K), through the backbone and the encoding:
        -> dd/dx (c, b, n), n = m + 3."""
        x, k = saved.x, self.k
        n_x = x.shape[1]
        n_enc = 3 * n_x
        g = g_f[..., : k - n_enc]
        for w_t, dg in zip(reversed(self._bb_t), reversed(saved.dg_bb), strict=True):
            g = torch.matmul(g * dg, w_t)
        g_enc = g_f[..., k - n_enc :] + g  # (c, b, 3n): the skip connection and the backbone
        # ---- the encoding [x, sin x, cos x]: d/dx = [1, cos x, -sin x]
        dx = torch.addcmul(g_enc[..., :n_x], g_enc[..., n_x : 2 * n_x], torch.cos(x))
        return torch.addcmul(dx, g_enc[..., 2 * n_x :], torch.sin(x), value=-1.0)


class _SavedForward(NamedTuple):
    """One chunk's forward pass with what its reverse passes need: d (b, L); x = [q, p]
    (b, n); the feature f (b, K); gelu'(z) of every GELU layer: the backbone's (b, width)
    each, the heads' res1 (L, b, K/2), res2 (L, b, K), fc_in (L, b, 64) and their tails'
    (L, b, width) each."""

    d: Tensor
    x: Tensor
    f: Tensor
    dg_bb: list[Tensor]
    dg1: Tensor
    dg2: Tensor
    dg_in: Tensor
    dg_rest: list[Tensor]


def fast_evaluator(
    network: DistanceNetwork,
    *,
    chunk_samples: int = 0,
    jacobian_chunk_samples: int = 0,
    workers: int = 0,
    native: bool | None = None,
) -> FastRNDF | EagerEvaluator:
    """The fastest evaluator for ``network``: ``FastRNDF`` for RNDF (``workers`` and
    ``native`` as there), the eager network (``EagerEvaluator``) for the baselines and for an
    RNDF layout of another topology than FastRNDF computes."""
    if isinstance(network, RNDF) and network.layout.topology() == KERNEL_TOPOLOGY:
        return FastRNDF(
            network,
            chunk_samples=chunk_samples,
            jacobian_chunk_samples=jacobian_chunk_samples,
            workers=workers,
            native=native,
        )
    return EagerEvaluator(network, chunk_samples=chunk_samples, jacobian_chunk_samples=jacobian_chunk_samples)
