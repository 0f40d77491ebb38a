"""RNDF values, Jacobians and training gradients by a compiled C kernel
(``rndf/csrc/rndf_forward.c``): CPU, float32.

    kernel = NativeForward(network)          # an rndf.networks.RNDF; raises NativeUnavailable
    d = kernel(q, p)                         # q (B, m), p (B, 3) float32 CPU -> d (B, L)
    kernel.jacobian(q, p, d, dd_dq, dd_dp)   # fills d (B, L), dd_dq (B, L, m), dd_dp (B, L, 3)
    kernel.closest_gradient(q, p, d, link, dd_dq, dd_dp)  # d (B, L); link (B,) int64 the closest link;
                                             # dd_dq (B, m), dd_dp (B, 3) of that link only
    kernel.refresh(network); kernel.train_gradients(q, p, y, d, grads)  # see rndf_training.native_step

The kernel takes blocks of rows through every layer while they stay in cache, with bias,
residual, GELU and the feature sum on each register tile, and gives the eager network's
values to float32 rounding (tests hold values to 1e-5 m and Jacobians to 1e-4 of their norm
against autograd). Its weight buffers are packed here layer by layer from the network's
layout (``rndf.layout.RNDFLayout``), one entry of ``NativeForward.layers`` per dense layer.

The kernel is compiled on first use with the machine's C compiler (``$CC``, else ``cc``)
for the machine's own vector units (``-march=native``), into a cache directory keyed by
the source, the compiler and the CPU (``$RNDF_NATIVE_CACHE``, default
``~/.cache/rndf/native``); ``RNDF_NATIVE=0`` turns it off. At load the build's own account
of what it was compiled for (ABI version, padding, maximum layers and width, the sizes and
field offsets of its structs, its topology) is compared with this module's ctypes mirror
and with ``rndf.layout``; a build that differs is refused. Without a compiler, or refused,
``NativeUnavailable`` says why and callers (``rndf.fast``) fall back to the torch path.

Where the CPU, the compiler and Linux offer AMX bf16 matrix units, the values and
derivatives passes take their wider products there with every operand split into three
bf16 parts (as exact as float32; ``RNDF_AMX=0`` turns it off); training stays float32.
A call's rows are shared by the calling thread and up to ``threads - 1`` of the kernel's
own pool threads; the C call releases the GIL (ctypes). Design and measurements:
docs/bench/fast-path.md.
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
from typing import NamedTuple

import torch
from torch import Tensor

from rndf.layout import KERNEL_TOPOLOGY, RNDF_PARTS, Dense, LayoutMismatch
from rndf.networks import RNDF, check_inputs

__all__ = ["KernelLayer", "NativeForward", "NativeUnavailable", "check_build", "kernel_rows", "load_library",
           "native_enabled"]

logger = logging.getLogger(__name__)

_SOURCE = Path(__file__).with_name("csrc") / "rndf_forward.c"
_SOURCES = (_SOURCE, _SOURCE.with_name("gelu_table.h"))  # what the build key hashes
# What the kernel is compiled for (rndf_forward.c's RNDF_ABI_VERSION, MAX_LAYERS, MAX_WIDTH, PAD);
# check_build compares them, and the structs below, with what a build reports
_ABI_VERSION = 11
_MAX_LAYERS = 8  # dense layers per repeated part (backbone, tail)
_MAX_WIDTH = 1024  # widest padded activation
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


_STRUCTS: dict[str, type[ctypes.Structure]] = {
    "rndf_dense": _Dense, "rndf_net": _Net, "rndf_grad": _Grad, "rndf_grads": _Grads}


class KernelLayer(NamedTuple):
    """One dense layer as the kernel reads it (the struct points into these tensors)."""

    dense: Dense  # its place in the layout (dense.part: the struct field, dense.index)
    prefixes: list[str]  # the parameter prefix of each copy (head)
    w: Tensor  # W^T (copies, in, n_pad), for the forward pass
    wt: Tensor  # W (copies, out, n_in_pad), for the reverse pass
    b: Tensor  # (copies, n_pad)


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
            _library = build_library(native_cache())
        return _library


def build_library(cache: Path, extra_flags: tuple[str, ...] = ()) -> ctypes.CDLL:
    """Compile the kernel into ``cache`` (unless it is there already), load and bind it.
    ``extra_flags`` go after the usual ones: the tests build the generic-vector variant
    with ``-mno-avx512f``."""
    if platform.system() == "Windows":
        raise NativeUnavailable("the native RNDF kernel is built on Linux and macOS only")
    lib = compile_shared("rndf_forward", _SOURCES, cache, [*_FLAGS, *extra_flags])
    check_build(lib, lib._name)
    lib.rndf_vector_width.restype = ctypes.c_int
    lib.rndf_forward.argtypes = [ctypes.POINTER(_Net), ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p,
                                 ctypes.c_long, ctypes.c_void_p, ctypes.c_int]
    lib.rndf_forward.restype = ctypes.c_int
    lib.rndf_jacobian.argtypes = [ctypes.POINTER(_Net), ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p,
                                  ctypes.c_long, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                                  ctypes.c_int]
    lib.rndf_jacobian.restype = ctypes.c_int
    lib.rndf_closest_gradient.argtypes = [
        ctypes.POINTER(_Net), ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p, ctypes.c_long, ctypes.c_void_p,
        ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
    lib.rndf_closest_gradient.restype = ctypes.c_int
    lib.rndf_train_gradients.argtypes = [
        ctypes.POINTER(_Net), ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
        ctypes.c_long, ctypes.c_void_p, ctypes.POINTER(_Grads), ctypes.POINTER(ctypes.c_double), ctypes.c_int]
    lib.rndf_train_gradients.restype = ctypes.c_int
    lib.rndf_amx_enable.restype = ctypes.c_int
    lib.rndf_amx_enable.argtypes = []
    return lib


def compile_shared(stem: str, sources: tuple[Path, ...], cache: Path, flags: list[str]) -> ctypes.CDLL:
    """Compile ``sources[0]`` (the others: headers it includes) into ``cache`` unless a build
    of the same sources, compiler, CPU and flags is there already, and load it. Raises
    NativeUnavailable (no compiler, a failed build). The native kernel and the scene culling
    (``rndf.scene_cull``) are built so."""
    cc = _compiler()
    try:
        cc_version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as e:
        raise NativeUnavailable(f"the C compiler {cc} does not run: {e}") from e
    source = b"\0".join(path.read_bytes() for path in sources)
    key = hashlib.sha256(b"\0".join([source, cc_version.encode(), _cpu_id().encode(),
                                     " ".join(flags).encode()])).hexdigest()[:16]
    target = Path(cache) / f"{stem}-{key}.so"
    if not target.exists():
        _build(cc, target, flags, sources[0])
    try:
        return ctypes.CDLL(str(target))
    except OSError as e:
        raise NativeUnavailable(f"cannot load {target}: {e}") from e


def native_cache() -> Path:
    """Where compiled builds are kept: ``$RNDF_NATIVE_CACHE``, default ``~/.cache/rndf/native``."""
    return Path(os.environ.get("RNDF_NATIVE_CACHE") or Path.home() / ".cache" / "rndf" / "native")


def expected_build() -> dict[str, int]:
    """What a build must report (``rndf_layout_name`` / ``rndf_layout_value``): this module's
    compiled-in constants, and the size and every field offset of its ctypes structs."""
    expected = {"abi_version": _ABI_VERSION, "pad": _PAD, "max_layers": _MAX_LAYERS, "max_width": _MAX_WIDTH}
    for c_name, struct in _STRUCTS.items():
        expected[f"sizeof {c_name}"] = ctypes.sizeof(struct)
        for field, *_ in struct._fields_:
            expected[f"{c_name}.{field}"] = getattr(struct, field).offset
    return expected


def reported_build(lib: ctypes.CDLL) -> tuple[dict[str, int], str]:
    """What a build says it was compiled for: (name -> value, its topology string)."""
    lib.rndf_layout_count.restype = ctypes.c_int
    lib.rndf_layout_name.restype = ctypes.c_char_p
    lib.rndf_layout_name.argtypes = [ctypes.c_int]
    lib.rndf_layout_value.restype = ctypes.c_long
    lib.rndf_layout_value.argtypes = [ctypes.c_int]
    lib.rndf_topology.restype = ctypes.c_char_p
    values = {}
    for i in range(lib.rndf_layout_count()):
        name = lib.rndf_layout_name(i)
        values[(name or b"").decode()] = int(lib.rndf_layout_value(i))
    return values, (lib.rndf_topology() or b"").decode()


def check_build(lib: ctypes.CDLL, where: str = "the native RNDF kernel") -> None:
    """Raise NativeUnavailable, naming every difference, unless ``lib`` was compiled for this
    module's ABI and structs (``expected_build``) and for rndf.layout's KERNEL_TOPOLOGY, and
    the structs hold a field for each of the layout's parts (RNDF_PARTS)."""
    try:
        reported, topology = reported_build(lib)
    except AttributeError as e:
        raise NativeUnavailable(f"{where} does not report what it was compiled for ({e}): rebuild it from "
                                "rndf/csrc") from e
    expected = expected_build()
    differences = [f"{name}: {reported.get(name, 'absent')} in the kernel, {value} in rndf.native"
                   for name, value in expected.items() if reported.get(name) != value]
    differences += [f"{name}: {value} in the kernel, absent in rndf.native"
                    for name, value in reported.items() if name not in expected]
    if topology != KERNEL_TOPOLOGY:
        differences.append(f"topology {topology!r} in the kernel, {KERNEL_TOPOLOGY!r} in rndf.layout")
    for c_name in ("rndf_net", "rndf_grads"):
        fields = [field for field, *_ in _STRUCTS[c_name]._fields_]
        if [field for field in fields if field in RNDF_PARTS] != list(RNDF_PARTS):
            differences.append(f"struct {c_name} holds the parts {fields}, rndf.layout lays out {RNDF_PARTS}")
    if differences:
        raise NativeUnavailable(f"{where} was compiled for another layout than rndf.native and rndf.layout "
                                f"describe: {'; '.join(differences)}")


_amx_granted: dict[int, bool] = {}


def _amx_available(lib: ctypes.CDLL) -> bool:
    """Whether ``lib`` was built with AMX and Linux grants this process the tile state
    (asked once per library)."""
    key = id(lib)
    with _lock:
        if key not in _amx_granted:
            _amx_granted[key] = bool(lib.rndf_amx_enable())
        return _amx_granted[key]


def _build(cc: str, target: Path, flags: list[str], source: Path = _SOURCE) -> None:
    """Compile into a temporary file and rename it into place (atomic: processes that
    build at the same time do not see each other's half-written files)."""
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
        os.close(fd)
    except OSError as e:
        raise NativeUnavailable(f"cannot write the native kernel's cache {target.parent}: {e}") from e
    cmd = [cc, *flags, "-o", tmp, str(source), "-lm"]
    try:
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        if result.returncode != 0:
            raise NativeUnavailable(f"compiling {source.name} failed ({' '.join(cmd)}):\n"
                                    f"{result.stderr[-2000:]}")
        os.replace(tmp, target)
        logger.info("compiled %s into %s", source.name, target)
    except (OSError, subprocess.SubprocessError) as e:
        raise NativeUnavailable(f"compiling {source.name} failed: {e}") from e
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _pad(n: int) -> int:
    return -(-n // _PAD) * _PAD


class NativeForward:
    """The C kernel bound to a snapshot of one RNDF network's weights (float32, CPU).

    Raises NativeUnavailable if the kernel cannot be built here or does not take this
    network (another topology than the kernel's, more than 8 backbone or tail layers, or
    wider than 1,024), LayoutMismatch if the network's parameters do not follow its layout.
    The buffers are packed by the network's layout (``rndf.layout``). ``amx``: let the
    values and derivatives passes use the AMX tile unit where the CPU and the build have it
    (None: unless ``RNDF_AMX=0``; training passes False, since it refreshes the weights every
    step and its own pass is float32 throughout).
    """

    def __init__(self, network: RNDF, library: ctypes.CDLL | None = None, *, amx: bool | None = None) -> None:
        if not isinstance(network, RNDF):
            raise NativeUnavailable(f"the native kernel takes RNDF networks, not {type(network).__name__}")
        layout = network.layout
        try:
            layout.check_topology("the native kernel")
        except LayoutMismatch as e:
            raise NativeUnavailable(str(e)) from e
        sd = {k: v.detach().to("cpu", torch.float32) for k, v in network.state_dict().items()}
        layout.check_parameters(sd)
        n_backbone, n_tail = len(layout.backbone), len(layout.tail)
        widest = max(dense.n_out for dense in layout.layers)
        if n_backbone > _MAX_LAYERS or n_tail > _MAX_LAYERS or max(layout.k, widest) > _MAX_WIDTH:
            raise NativeUnavailable(f"the native kernel takes at most {_MAX_LAYERS} layers per part and "
                                    f"widths up to {_MAX_WIDTH}")
        self._lib = library or load_library()  # library: one from build_library (tests)
        self.layout = layout
        self.n_joints, self.n_links, self.k = network.n_joints, network.n_links, layout.k
        # per dense layer, in the layout's order (the C struct's): its buffers, which the
        # struct points into
        self.layers: list[KernelLayer] = []
        net = _Net()
        net.n_joints, net.k, net.n_links = self.n_joints, self.k, self.n_links
        net.n_backbone, net.n_tail = n_backbone, n_tail
        for dense in layout.layers:
            prefixes = dense.prefixes(self.n_links)
            n_pad, n_in_pad = _pad(dense.n_out), _pad(dense.n_in)
            w = torch.zeros((len(prefixes), dense.n_in, n_pad))
            wt = torch.zeros((len(prefixes), dense.n_out, n_in_pad))
            b = torch.zeros((len(prefixes), n_pad))
            self.layers.append(KernelLayer(dense, prefixes, w, wt, b))
            entry = _Dense(dense.n_in, dense.n_out, n_pad, n_in_pad,
                           w.data_ptr(), b.data_ptr(), wt.data_ptr())
            if dense.index is None:
                setattr(net, dense.part, entry)
            else:
                getattr(net, dense.part)[dense.index] = entry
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
        self.layout.check_parameters(sd)
        self.load_stacks([layer.dense.stacked(sd, self.n_links) for layer in self.layers])

    def load_stacks(self, stacks: list[tuple[Tensor, Tensor]]) -> None:
        """Copy weights in from one (W (heads, out, in), b (heads, out)) pair per entry of
        ``layers`` (float32 CPU): what ``refresh`` does from a network, without gathering
        its parameters (rndf_training.native_step keeps them in such stacks)."""
        for layer, (weight, bias) in zip(self.layers, stacks, strict=True):
            n_out, n_in = weight.shape[1:]
            layer.w[:, :, :n_out] = weight.transpose(1, 2)
            layer.wt[:, :, :n_in] = weight
            layer.b[:, :n_out] = bias
        if not self.amx:
            return
        for layer in self.layers:  # the bf16 parts of the products wide enough
            part, index = layer.dense.part, layer.dense.index
            for name, matrix in (("wb", layer.w), ("wtb", layer.wt)):
                if matrix.shape[1] >= _AMX_MIN_IN and matrix.shape[2] >= _AMX_MIN_OUT:
                    parts = _amx_tiles(matrix)
                    self._amx_parts[(part, index, name)] = parts  # keeps the memory the struct points into
                    entry = getattr(self._net, part)
                    setattr(entry if index is None else entry[index], name, parts.data_ptr())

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

    def closest_gradient(
        self, q: Tensor, p: Tensor, d: Tensor, link: Tensor, dd_dq: Tensor | None, dd_dp: Tensor | None, *,
        choose: bool = True, threads: int = 1,
    ) -> None:
        """One link's derivatives per row: fill d (B, L) (every link's value) and, for link
        (B,) int64, dd_dq (B, m) and dd_dp (B, 3) of that link (contiguous; either derivative
        may be None). ``choose``: the kernel writes into ``link`` each row's closest link (the
        first of its smallest distances, as ``torch.min`` picks it); else it reads the links
        to take from it (each in [0, L)). One forward pass keeping the GELU derivatives, then
        one reverse pass seeded at that link only, per block of 32 rows: about the cost of a
        values pass more, where ``jacobian`` costs L reverse passes' worth."""
        q, p = self._inputs(q, p)
        n = q.shape[0]
        _check_output("d", d, (n, self.n_links))
        if tuple(link.shape) != (n,) or link.dtype != torch.int64 or link.device.type != "cpu" \
                or not link.is_contiguous():
            raise ValueError(f"link must be a contiguous int64 CPU tensor of shape ({n},), got "
                             f"{link.dtype} {tuple(link.shape)} on {link.device}")
        if not choose and n and (int(link.min()) < 0 or int(link.max()) >= self.n_links):
            raise ValueError(f"link must hold links in [0, {self.n_links}), got {int(link.min())} to "
                             f"{int(link.max())}")
        if dd_dq is not None:
            _check_output("dd_dq", dd_dq, (n, self.n_joints))
        if dd_dp is not None:
            _check_output("dd_dp", dd_dp, (n, 3))
        self.closest_gradient_unchecked(q, p, d, link, dd_dq, dd_dp, choose, _threads(threads))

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

    def closest_gradient_unchecked(
        self, q: Tensor, p: Tensor, d: Tensor, link: Tensor, dd_dq: Tensor | None, dd_dp: Tensor | None,
        choose: bool = True, threads: int = 1,
    ) -> None:
        _raise_for(self._lib.rndf_closest_gradient(
            ctypes.byref(self._net), q.data_ptr(), q.stride(0), p.data_ptr(), q.shape[0], d.data_ptr(),
            link.data_ptr(), int(choose), None if dd_dq is None else dd_dq.data_ptr(),
            None if dd_dp is None else dd_dp.data_ptr(), threads))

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
        for layer, (dw, db) in zip(self.layers, grads, strict=True):
            _check_output("dW", dw, tuple(layer.w.shape))
            _check_output("db", db, tuple(layer.b.shape))
            entry = _Grad(dw.data_ptr(), db.data_ptr())
            if layer.dense.index is None:
                setattr(g, layer.dense.part, entry)
            else:
                getattr(g, layer.dense.part)[layer.dense.index] = entry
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
