"""RNDF values, Jacobians and training gradients by a compiled C kernel
(``rndf/csrc/rndf_forward.c``): CPU, float32.

    kernel = NativeForward(network)          # an rndf.networks.RNDF; raises NativeUnavailable
    d = kernel(q, p)                         # q (B, m), p (B, 3) float32 CPU -> d (B, L)
    kernel.jacobian(q, p, d, dd_dq, dd_dp)   # fills d (B, L), dd_dq (B, L, m), dd_dp (B, L, 3)
    kernel.refresh(network); kernel.train_gradients(q, p, y, d, grads)  # see rndf_training.native_step

Why C: the RNDF layers are narrow (K/2 .. 8 columns), so eager PyTorch spends most of its
time outside the matrix products: one pass over memory per bias, GELU, residual add and
feature sum, and per-op dispatch. The kernel takes blocks of 64 rows (32 with derivatives)
through every layer while they stay in the L1/L2 caches, with bias, residual, GELU and the
feature sum done on each register tile (8 rows x 32 columns of accumulators). It gives the
eager network's values to float32 rounding: GELU and its derivative come from tables of
degree-4 polynomials picked by AVX-512 permutes (``scripts/gelu_table.py``; no division or
exp, 2.4e-7 from exact GELU, where torch's own float32 GELU is 1e-6 off), or from erf
formulas on CPUs without AVX-512. Tests hold the values to 1e-5 m and the Jacobians to
1e-4 of their norm against autograd. Every product is an explicit FMA (or, without FMA
units, an unfused multiply and add), so a row's answer does not depend on the other rows of
its batch.

Vectors are one register of the build's widest unit (``rndf_vector_width``): 16 floats with
AVX-512 (tiles of 8 rows x 2 vectors), 8 with AVX2 (6 rows), 4 otherwise (SSE, NEON). Widths
stay padded to 16 whatever the build. On an AVX2 EPYC (one thread) the bundled K=64's
values take 4.2 us a sample (4,096 rows) and a training step at batch 1,024 12.6 ms
(autograd: 26.5); with 16-float vectors there, twice the register, they took 99 us (16,384
rows; eager PyTorch: 8.3) and 406 ms (GCC moves such vectors through the stack).

GELU's cost, K=64, one thread, 16,384 rows (alternating in one process): the values pass
took 2.13 us/sample with the rational erf, 1.92 with the tables, and 1.55 with GELU left
out (a wrong answer, to bound what GELU costs). The derivatives' pass went from 13.95 to
8.14 us/sample (4,096 rows) when its Abramowitz & Stegun erf with a polynomial exp gave
way to the tables.

Derivatives: one forward pass keeping each GELU's derivative, then one reverse pass for
all L links (the multiply-adds of exact derivatives are about 4.9x those of the values,
the time at least about 4.1x, see ``rndf.fast``), with transposed weight copies so that
every reverse product uses the same kernel.

The kernel is compiled on first use with the machine's C compiler (``$CC``, else ``cc``)
for the machine's own vector units (``-march=native``), into a cache directory keyed by
the source, the compiler and the CPU (``$RNDF_NATIVE_CACHE``, default
``~/.cache/rndf/native``); ``RNDF_NATIVE=0`` turns it off. Without a compiler,
``NativeUnavailable`` says why and callers (``rndf.fast``) fall back to the torch path.

Reduced precision, as exact as float32 (``scripts/reduced_precision.py`` measured the
candidates): this CPU has AMX bf16 matrix units (about 1,250 GMAC/s per core at peak, 16x
its float32 FMAs). Products of operands split into bf16 parts reach the 1e-5 m bound on
values only with three parts each and six products (bf16x3: 3.2e-5 m, bf16x5: 2.3e-5 m,
bf16x6: 1.9e-6 m on the bundled K=64 model; for derivatives, bound 1e-4 of their norm,
bf16x4 in the reverse pass gave 5.9e-5 and bf16x3 7e-5 to 1.2e-4). The kernel does bf16x6
for the products wide enough to gain (see "AMX products" in rndf_forward.c), forward and
reverse: the input's parts by truncation (exact, one word permute per 32 values), the
weights' prepared here (``_amx_tiles``), the bias, residual and GELU on the vector units as
before; values 1.25-1.4x faster, derivatives about 1.1x. Training stays float32. Where the
CPU, the compiler or Linux does not offer AMX, or with ``RNDF_AMX=0``, every product takes
the float32 FMA path.

Threads: a call's rows are cut into blocks that the calling thread and up to ``threads - 1``
of the kernel's own pool threads (started on first use, asleep between calls) take from one
shared counter; a pool thread that wakes late takes fewer blocks instead of delaying the
call. One call holds the pool at a time; a call that finds it held runs on its own thread.
The C call releases the GIL (ctypes).
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import torch
from torch import Tensor

from rndf.networks import RNDF, check_inputs

__all__ = ["NativeForward", "NativeUnavailable", "kernel_rows", "load_library", "native_enabled"]

logger = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("csrc") / "rndf_forward.c"
_SOURCES = (_SOURCE, _SOURCE.with_name("gelu_table.h"))  # what the build key hashes
_ABI_VERSION = 9
_MAX_LAYERS = 8
_MAX_WIDTH = 1024
_PAD = 16  # output widths are padded to a multiple of this (the C kernel's PAD; its vectors divide it)
_FLAGS = ["-O3", "-march=native", "-fopenmp-simd", "-std=gnu11", "-ffp-contract=off", "-fPIC", "-shared",
          "-pthread"]


class NativeUnavailable(RuntimeError):
    """The C kernel cannot be used here (no compiler, turned off, or a network it does not
    take); the message says which."""


class _Dense(ctypes.Structure):
    _fields_ = [
        ("n_in", ctypes.c_int),
        ("n_out", ctypes.c_int),
        ("n_pad", ctypes.c_int),
        ("n_in_pad", ctypes.c_int),
        ("w", ctypes.c_void_p),
        ("b", ctypes.c_void_p),
        ("wt", ctypes.c_void_p),
        ("wb", ctypes.c_void_p),
        ("wtb", ctypes.c_void_p),
    ]


class _Net(ctypes.Structure):
    _fields_ = [
        ("n_joints", ctypes.c_int),
        ("k", ctypes.c_int),
        ("n_links", ctypes.c_int),
        ("n_backbone", ctypes.c_int),
        ("backbone", _Dense * _MAX_LAYERS),
        ("res1", _Dense),
        ("res2", _Dense),
        ("fc_in", _Dense),
        ("n_tail", ctypes.c_int),
        ("tail", _Dense * _MAX_LAYERS),
        ("amx", ctypes.c_int),
    ]


class _Grad(ctypes.Structure):
    _fields_ = [("w", ctypes.c_void_p), ("b", ctypes.c_void_p)]


class _Grads(ctypes.Structure):
    _fields_ = [
        ("backbone", _Grad * _MAX_LAYERS),
        ("res1", _Grad),
        ("res2", _Grad),
        ("fc_in", _Grad),
        ("tail", _Grad * _MAX_LAYERS),
    ]


def _env_on(name: str) -> bool:
    return os.environ.get(name, "1").strip().lower() not in ("0", "false", "no", "off")


def native_enabled() -> bool:
    """False when ``RNDF_NATIVE`` is 0, false, no or off."""
    return _env_on("RNDF_NATIVE")


def amx_wanted() -> bool:
    """False when ``RNDF_AMX`` is 0, false, no or off: every product keeps to float32 FMAs."""
    return _env_on("RNDF_AMX")


def _cpu_id() -> str:
    """The CPU's model and feature flags (what -march=native compiles for)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor() or platform.machine()
    keep = [line for line in text.splitlines() if line.startswith(("model name", "flags", "Features"))]
    return "\n".join(sorted(set(keep)))


def _compiler() -> str:
    cc = os.environ.get("CC") or "cc"
    path = shutil.which(cc)
    if path is None:
        raise NativeUnavailable(f"no C compiler ({cc!r} is not on PATH; set CC) for the native RNDF kernel")
    return path


_lock = threading.Lock()
_library: ctypes.CDLL | None = None


def load_library() -> ctypes.CDLL:
    """Compile (once per source, compiler and CPU) and load the kernel; thread-safe."""
    global _library
    with _lock:
        if _library is None:
            if not native_enabled():
                raise NativeUnavailable("the native RNDF kernel is turned off (RNDF_NATIVE=0)")
            cache = Path(os.environ.get("RNDF_NATIVE_CACHE") or Path.home() / ".cache" / "rndf" / "native")
            _library = build_library(cache)
        return _library


def build_library(cache: Path, extra_flags: tuple[str, ...] = ()) -> ctypes.CDLL:
    """Compile the kernel into ``cache`` (unless it is there already), load and bind it.
    ``extra_flags`` go after the usual ones: the tests build the generic-vector variant
    with ``-mno-avx512f``."""
    if platform.system() == "Windows":
        raise NativeUnavailable("the native RNDF kernel is built on Linux and macOS only")
    cc = _compiler()
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as e:
        raise NativeUnavailable(f"the C compiler {cc} does not run: {e}") from e
    flags = [*_FLAGS, *extra_flags]
    source = b"\0".join(path.read_bytes() for path in _SOURCES)
    key = hashlib.sha256(b"\0".join([source, version.encode(), _cpu_id().encode(),
                                     " ".join(flags).encode()])).hexdigest()[:16]
    target = Path(cache) / f"rndf_forward-{key}.so"
    if not target.exists():
        _build(cc, target, flags)
    lib = ctypes.CDLL(str(target))
    lib.rndf_abi_version.restype = ctypes.c_int
    if lib.rndf_abi_version() != _ABI_VERSION:
        raise NativeUnavailable(f"{target} has ABI {lib.rndf_abi_version()}, expected {_ABI_VERSION}")
    lib.rndf_vector_width.restype = ctypes.c_int
    lib.rndf_forward.argtypes = [ctypes.POINTER(_Net), ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p,
                                 ctypes.c_long, ctypes.c_void_p, ctypes.c_int]
    lib.rndf_forward.restype = ctypes.c_int
    lib.rndf_jacobian.argtypes = [ctypes.POINTER(_Net), ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p,
                                  ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                  ctypes.c_int]
    lib.rndf_jacobian.restype = ctypes.c_int
    lib.rndf_train_gradients.argtypes = [
        ctypes.POINTER(_Net), ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
        ctypes.c_long, ctypes.c_void_p, ctypes.POINTER(_Grads), ctypes.POINTER(ctypes.c_double), ctypes.c_int]
    lib.rndf_train_gradients.restype = ctypes.c_int
    lib.rndf_amx_enable.restype = ctypes.c_int
    lib.rndf_amx_enable.argtypes = []
    return lib


_amx_granted: dict[int, bool] = {}


def _amx_available(lib: ctypes.CDLL) -> bool:
    """Whether ``lib`` was built with AMX and Linux grants this process the tile state
    (asked once per library)."""
    key = id(lib)
    with _lock:
        if key not in _amx_granted:
            _amx_granted[key] = bool(lib.rndf_amx_enable())
        return _amx_granted[key]


def _build(cc: str, target: Path, flags: list[str]) -> None:
    """Compile into a temporary file and rename it into place (atomic: processes that
    build at the same time do not see each other's half-written files)."""
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
        os.close(fd)
    except OSError as e:
        raise NativeUnavailable(f"cannot write the native kernel's cache {target.parent}: {e}") from e
    cmd = [cc, *flags, "-o", tmp, str(_SOURCE), "-lm"]
    try:
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        if result.returncode != 0:
            raise NativeUnavailable(f"compiling the native RNDF kernel failed ({' '.join(cmd)}):\n"
                                    f"{result.stderr[-2000:]}")
        os.replace(tmp, target)
        logger.info("compiled the native RNDF kernel into %s", target)
    except (OSError, subprocess.SubprocessError) as e:
        raise NativeUnavailable(f"compiling the native RNDF kernel failed: {e}") from e
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _pad(n: int) -> int:
    return -(-n // _PAD) * _PAD


class NativeForward:
    """The C kernel bound to a snapshot of one RNDF network's weights (float32, CPU).

    Raises NativeUnavailable if the kernel cannot be built here or does not take this
    network (more than 8 backbone or tail layers, or wider than 1,024). ``amx``: let the
    values and derivatives passes use the AMX tile unit where the CPU and the build have it
    (None: unless ``RNDF_AMX=0``; training passes False, since it refreshes the weights every
    step and its own pass is float32 throughout).
    """

    def __init__(self, network: RNDF, library: ctypes.CDLL | None = None, *, amx: bool | None = None) -> None:
        if not isinstance(network, RNDF):
            raise NativeUnavailable(f"the native kernel takes RNDF networks, not {type(network).__name__}")
        sd = {k: v.detach().to("cpu", torch.float32) for k, v in network.state_dict().items()}
        n_links, k = network.n_links, network.k
        n_backbone = len(network.backbone.layers)
        n_tail = sum(1 for name in sd if name.startswith("heads.0.rest.") and name.endswith(".weight"))
        widest = max(w.shape[0] for w in sd.values() if w.ndim == 2)
        if n_backbone > _MAX_LAYERS or n_tail > _MAX_LAYERS or max(k, widest) > _MAX_WIDTH:
            raise NativeUnavailable(f"the native kernel takes at most {_MAX_LAYERS} layers per part and "
                                    f"widths up to {_MAX_WIDTH}")
        self._lib = library or load_library()  # library: one from build_library (tests)
        self.n_joints, self.n_links, self.k = network.n_joints, n_links, k
        # per dense layer, in the C struct's order: (field, index or None, the parameter name
        # prefix of each copy (head), W^T (heads, in, n_pad) for the forward, W (heads, out,
        # n_in_pad) for the reverse pass, b (heads, n_pad)); the struct points into them
        self.layers: list[tuple[str, int | None, list[str], Tensor, Tensor, Tensor]] = []

        def dense(field: str, index: int | None, prefixes: list[str]) -> _Dense:
            n_out, n_in = sd[f"{prefixes[0]}.weight"].shape
            n_pad, n_in_pad = _pad(n_out), _pad(n_in)
            w = torch.zeros((len(prefixes), n_in, n_pad))
            wt = torch.zeros((len(prefixes), n_out, n_in_pad))
            b = torch.zeros((len(prefixes), n_pad))
            self.layers.append((field, index, prefixes, w, wt, b))
            return _Dense(n_in, n_out, n_pad, n_in_pad, w.data_ptr(), b.data_ptr(), wt.data_ptr())

        def head(field: str, name: str, index: int | None = None) -> _Dense:
            return dense(field, index, [f"heads.{i}.{name}" for i in range(n_links)])

        net = _Net()
        net.n_joints, net.k, net.n_links = self.n_joints, k, n_links
        net.n_backbone = n_backbone
        for i in range(n_backbone):
            net.backbone[i] = dense("backbone", i, [f"backbone.layers.{i}"])
        net.res1, net.res2 = head("res1", "res.fc_1"), head("res2", "res.fc_2")
        net.fc_in = head("fc_in", "fc_in")
        net.n_tail = n_tail
        for i in range(n_tail):
            net.tail[i] = head("tail", f"rest.{2 * i}", i)
        self._net = net
        # AMX (see rndf_forward.c, "AMX products"): the products wide enough to gain, at
        # least 30 inputs and 32 outputs (a narrower one spends more on splitting its input
        # into bf16 parts than the tile unit saves): W's parts in tile layout for the forward
        # ("wb"), W^T's for the reverse ("wtb"), by layer
        self.amx = (amx_wanted() if amx is None else amx) and _amx_available(self._lib)
        net.amx = int(self.amx)
        self._amx_parts: dict[tuple[str, int | None, str], Tensor] = {}  # made by _load
        self._load(sd)

    def refresh(self, network: RNDF) -> None:
        """Copy ``network``'s current weights in (the one this kernel was made for, or one of
        the same architecture), e.g. after an optimiser step."""
        with torch.no_grad():
            self._load({k: v.detach().to("cpu", torch.float32) for k, v in network.state_dict().items()})

    def _load(self, sd: dict[str, Tensor]) -> None:
        self.load_stacks([(torch.stack([sd[f"{prefix}.weight"] for prefix in prefixes]),
                           torch.stack([sd[f"{prefix}.bias"] for prefix in prefixes]))
                          for _, _, prefixes, *_ in self.layers])

    def load_stacks(self, stacks: list[tuple[Tensor, Tensor]]) -> None:
        """Copy weights in from one (W (heads, out, in), b (heads, out)) pair per entry of
        ``layers`` (float32 CPU): what ``refresh`` does from a network, without gathering
        its parameters (rndf_training.native_step keeps them in such stacks)."""
        for (_, _, _, w, wt, b), (weight, bias) in zip(self.layers, stacks, strict=True):
            n_out, n_in = weight.shape[1:]
            w[:, :, :n_out] = weight.transpose(1, 2)
            wt[:, :, :n_in] = weight
            b[:, :n_out] = bias
        if not self.amx:
            return
        for field, index, _, w, wt, _ in self.layers:  # the bf16 parts of the products wide enough
            for name, matrix in (("wb", w), ("wtb", wt)):
                if matrix.shape[1] >= _AMX_MIN_IN and matrix.shape[2] >= _AMX_MIN_OUT:
                    parts = _amx_tiles(matrix)
                    self._amx_parts[(field, index, name)] = parts  # keeps the memory the struct points into
                    dense = getattr(self._net, field)
                    setattr(dense if index is None else dense[index], name, parts.data_ptr())

    def __call__(self, q: Tensor, p: Tensor, out: Tensor | None = None, threads: int = 1) -> Tensor:
        """q (B, m), p (B, 3) float32 CPU -> d (B, L); ``out``, if given, is a contiguous
        float32 (B, L) tensor to write into. ``threads``: the calling thread and up to
        threads - 1 of the kernel's own pool threads share the rows."""
        q, p = self._inputs(q, p)
        if out is None:
            out = torch.empty((q.shape[0], self.n_links), dtype=torch.float32)
        _check_output("out", out, (q.shape[0], self.n_links))
        self.forward_unchecked(q, p, out, _threads(threads))
        return out

    def jacobian(
        self, q: Tensor, p: Tensor, d: Tensor, dd_dq: Tensor | None, dd_dp: Tensor | None, threads: int = 1
    ) -> None:
        """Fill d (B, L), dd_dq (B, L, m) and dd_dp (B, L, 3) (contiguous float32; either
        derivative may be None) for q (B, m), p (B, 3): one forward pass keeping the GELU
        derivatives and one reverse pass over all links, per block of 32 rows; ``threads``
        as for values."""
        q, p = self._inputs(q, p)
        n, n_links = q.shape[0], self.n_links
        _check_output("d", d, (n, n_links))
        if dd_dq is not None:
            _check_output("dd_dq", dd_dq, (n, n_links, self.n_joints))
        if dd_dp is not None:
            _check_output("dd_dp", dd_dp, (n, n_links, 3))
        self.jacobian_unchecked(q, p, d, dd_dq, dd_dp, _threads(threads))

    # The C calls themselves, for callers that have checked every tensor already (as above:
    # float32 on the CPU, of these shapes, contiguous, except that q may be one row
    # broadcast to every row, as ``kernel_rows`` leaves it); rndf.fast calls them once per batch.
    def forward_unchecked(self, q: Tensor, p: Tensor, out: Tensor, threads: int = 1) -> None:
        _raise_for(self._lib.rndf_forward(ctypes.byref(self._net), q.data_ptr(), q.stride(0), p.data_ptr(),
                                          q.shape[0], out.data_ptr(), threads))

    def jacobian_unchecked(
        self, q: Tensor, p: Tensor, d: Tensor, dd_dq: Tensor | None, dd_dp: Tensor | None, threads: int = 1
    ) -> None:
        _raise_for(self._lib.rndf_jacobian(
            ctypes.byref(self._net), q.data_ptr(), q.stride(0), p.data_ptr(), q.shape[0], d.data_ptr(),
            None if dd_dq is None else dd_dq.data_ptr(), None if dd_dp is None else dd_dp.data_ptr(),
            threads))

    def train_gradients(self, q: Tensor, p: Tensor, y: Tensor, d: Tensor, grads: list[tuple[Tensor, Tensor]],
                        threads: int = 1, weights: Tensor | None = None) -> float:
        """d (B, L) as the values, and the gradient of sum(w (d - y)^2) / 2 with respect to the
        network's weights added into ``grads``: per entry of ``layers``, (dW like its W^T (heads,
        in, n_pad), db like its b (heads, n_pad)), contiguous float32; returns sum(w (d - y)^2).
        q, p, y, d as for ``jacobian`` (y (B, L) targets); ``weights`` (B, L) the loss weight
        w of each output, None for all 1. See rndf_training.native_step."""
        q, p = self._inputs(q, p)
        q = q.contiguous()  # the training entry point reads q's rows m floats apart
        _check_output("y", y, (q.shape[0], self.n_links))
        _check_output("d", d, (q.shape[0], self.n_links))
        if weights is not None:
            _check_output("weights", weights, (q.shape[0], self.n_links))
        g = _Grads()
        for (field, index, _, w, _, b), (dw, db) in zip(self.layers, grads, strict=True):
            _check_output("dW", dw, tuple(w.shape))
            _check_output("db", db, tuple(b.shape))
            entry = _Grad(dw.data_ptr(), db.data_ptr())
            if index is None:
                setattr(g, field, entry)
            else:
                getattr(g, field)[index] = entry
        sse = ctypes.c_double(0.0)
        _raise_for(self._lib.rndf_train_gradients(
            ctypes.byref(self._net), q.data_ptr(), p.data_ptr(), y.data_ptr(),
            None if weights is None else weights.data_ptr(), q.shape[0], d.data_ptr(),
            ctypes.byref(g), ctypes.byref(sse), _threads(threads)))
        return sse.value

    def _inputs(self, q: Tensor, p: Tensor) -> tuple[Tensor, Tensor]:
        """The C code reads raw pointers: anything but contiguous float32 CPU tensors of the
        right shapes would be read wrongly (or crash), so it is refused here."""
        check_inputs(q, p, self.n_joints)
        for name, t in (("q", q), ("p", p)):
            if t.dtype != torch.float32 or t.device.type != "cpu":
                raise ValueError(f"{name} must be float32 on the CPU for the native kernel, got "
                                 f"{t.dtype} on {t.device}")
        return kernel_rows(q), p.contiguous()


def kernel_rows(q: Tensor) -> Tensor:
    """q (B, m) as the kernel reads it: rows q.stride(0) floats apart, each row contiguous.

    A contiguous q is returned as it is, and so is one configuration broadcast to every row
    (``q[b].expand(B, -1)``, row stride 0: a cloud's rows, read without a copy per row);
    anything else is copied into a contiguous tensor.
    """
    rows, m = q.shape
    unit_columns = q.stride(1) == 1 or m == 1
    if unit_columns and (rows <= 1 or q.stride(0) in (0, m)):  # one row: its stride is never used
        return q
    return q.contiguous()


_AMX_MIN_IN, _AMX_MIN_OUT = 30, 32
_AMX_K, _AMX_N = 32, 16  # a tile row's bf16 inputs, its float32 outputs


def _amx_tiles(w: Tensor) -> Tensor:
    """W (heads, n_in, n_pad) float32 (or W^T, (heads, n_out, n_in_pad)) as the AMX kernel
    reads it: three bf16 parts, W = W0 + W1 + W2 (each the rounding to nearest of what the
    parts before it left), inputs zero-padded to a multiple of 32, laid out
    [head][part][kc][ct][i][n][t] = part[32 kc + 2 i + t][16 ct + n] (the VNNI pairs of
    TDPBF16PS)."""
    heads, n_in, n_pad = w.shape
    kp = -(-n_in // _AMX_K) * _AMX_K
    rest = torch.zeros((heads, kp, n_pad))
    rest[:, :n_in] = w
    parts = []
    for _ in range(3):
        part = rest.bfloat16()
        parts.append(part)
        rest = rest - part.float()
    stacked = torch.stack(parts, 1)  # (heads, 3, kp, n_pad)
    n_kc, n_ct = kp // _AMX_K, n_pad // _AMX_N
    tiles = stacked.view(heads, 3, n_kc, _AMX_K // 2, 2, n_ct, _AMX_N)  # (h, j, kc, i, t, ct, n)
    return tiles.permute(0, 1, 2, 5, 3, 6, 4).contiguous()  # (h, j, kc, ct, i, n, t)


def _threads(threads: int) -> int:
    if not isinstance(threads, int) or isinstance(threads, bool) or threads < 1:
        raise ValueError(f"threads must be a positive int, got {threads!r}")
    return threads


def _check_output(name: str, t: Tensor, shape: tuple[int, ...]) -> None:
    if tuple(t.shape) != shape or t.dtype != torch.float32 or t.device.type != "cpu" or not t.is_contiguous():
        raise ValueError(f"{name} must be a contiguous float32 CPU tensor of shape {shape}, got "
                         f"{t.dtype} {tuple(t.shape)} on {t.device}")


def _raise_for(status: int) -> None:
    if status == -2:
        raise MemoryError("the native RNDF kernel could not allocate its work area")
    if status != 0:
        raise RuntimeError(f"the native RNDF kernel failed (status {status})")
