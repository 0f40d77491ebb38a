"""The layout of the networks in ``rndf.networks``, written once: their dense layers in order,
with widths, activations, parameter names and, for RNDF, which feature passes to which head.

RNDF for m joints, L links and global feature size K (E = 3 (m + 3) encoding values):

    encoding  [x, sin x, cos x] of x = [q, p]                                 E values
    backbone  E -> K -> K/2 -> K/4 -> K/2 -> K - E, GELU after each, its output
              concatenated with the encoding: the global feature f            K values
    head l    residual block  r = GELU(f + fc_2(GELU(fc_1(f)))),  K -> K/2 -> K
              fc_in           h_l = GELU(fc_in(r)),  K -> 64
              feature passing H_l = h_0 + ... + h_l (H_l is passed on to head l + 1)
              tail            H_l -> 32 -> 16 -> 8 -> 1, GELU between, the last linear: d_l

Built from ``RNDFLayout``: the torch modules (``rndf.networks``, checked against it when
built), the fast path's stacked heads (``rndf.fast``) and the C kernel's weight buffers
(``rndf.native``); ``rndf.native`` refuses a kernel build whose topology string
(``RNDF_TOPOLOGY`` in ``rndf/csrc/rndf_forward.c``) is not ``KERNEL_TOPOLOGY``. Widths are
data here: the kernel reads every width from the buffers it is given (up to its compiled-in
maximum), so changing ``RNDF_HEAD_WIDTHS`` or the backbone's divisors of K is one edit.
A change of topology (activation, residual, where the feature is tapped) is an edit here,
in ``rndf.networks``, in ``rndf.fast`` and in the kernel, and ``KERNEL_TOPOLOGY`` with it.

The baselines (``MultiHeadMLP``, ``NeuralJSDF``) are described by the same ``Dense`` layers.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol

import torch
from torch import Tensor

__all__ = [
    "ENCODING_TERMS",
    "KERNEL_TOPOLOGY",
    "RNDF_HEAD_WIDTHS",
    "RNDF_PARTS",
    "Dense",
    "LayoutMismatch",
    "MultiHeadLayout",
    "NetworkLayout",
    "NeuralJSDFLayout",
    "RNDFLayout",
    "check_rndf_sizes",
    "encoding_size",
]

ENCODING_TERMS = ("x", "sin x", "cos x")  # the position encoding of x = [q, p], in this order
POINT_DIMS = 3  # p: a point in the robot's base frame

# RNDF
RNDF_BACKBONE_DIVISORS = (1, 2, 4, 2)  # backbone hidden widths K / d: K, K/2, K/4, K/2 (then K - E)
RNDF_RESIDUAL_DIVISOR = 2  # the residual block's inner width K / 2
RNDF_HEAD_WIDTHS = (64, 32, 16, 8)  # fc_in's output (the passed feature), then the tail's hidden widths
RNDF_OUTPUTS_PER_HEAD = 1  # one distance per link
RNDF_ACTIVATION = "gelu"
# The kernel's names of the RNDF parts (fields of struct rndf_net / rndf_grads), in its order.
RNDF_PARTS = ("backbone", "res1", "res2", "fc_in", "tail")
# The topology that rndf.fast's torch path and the C kernel implement (RNDFLayout.topology()
# of every RNDF layout; the kernel exports its own as rndf_topology()).
KERNEL_TOPOLOGY = ("encoding=x|sin x|cos x; backbone=gelu*,gelu; feature=backbone|encoding; "
                   "res1=gelu; res2=+input,gelu; fc_in=gelu,+passed; tail=gelu*,linear; outputs=1")

# Baselines: fixed widths, independent of K
MULTIHEAD_WIDTH = 64  # MultiHeadMLP trunk width (the global feature size)
MULTIHEAD_HEAD_WIDTHS = (128, 64, 32, 16)  # MultiHeadMLP head: 64->128->64->32->16->1
NJSDF_WIDTH = 256  # NeuralJSDF hidden width


class LayoutMismatch(ValueError):
    """A network's parameters, or a kernel, do not follow the layout they are used with."""


def encoding_size(n_joints: int) -> int:
    """Number of values the position encoding gives for m = ``n_joints``: 3 * (m + 3)."""
    return len(ENCODING_TERMS) * (n_joints + POINT_DIMS)


def check_rndf_sizes(n_joints: int, k: int) -> None:
    """Raise ValueError unless an RNDF of feature size ``k`` can be laid out for ``n_joints``."""
    multiple = math.lcm(*RNDF_BACKBONE_DIVISORS, RNDF_RESIDUAL_DIVISOR)
    if k % multiple != 0:
        raise ValueError(f"k must be a multiple of {multiple} for arch 'rndf', got {k}")
    n_enc = encoding_size(n_joints)
    if k <= n_enc:
        raise ValueError(
            f"k must exceed the position encoding size 3 * (n_joints + 3) = {n_enc} "
            f"for arch 'rndf' (the backbone outputs k - {n_enc} features), got {k}"
        )


@dataclass(frozen=True)
class Dense:
    """One dense layer y = act(x W^T + b [+ the block's input]) of a network, as laid out.

    ``name`` is its parameter prefix (``{name}.weight`` (n_out, n_in), ``{name}.bias``
    (n_out,)); a layer that every head has once holds ``{head}`` in it. ``part`` and
    ``index`` place it among the network's parts (for RNDF the kernel's struct fields;
    index None for a part of one layer).
    """

    part: str
    index: int | None
    name: str
    n_in: int
    n_out: int
    activation: str | None  # after the layer (and after the addition); None: linear
    adds_input: bool = False  # the residual block's second layer: its block's input is added
    passes_feature: bool = False  # its activated output is summed over the heads so far and passed on

    @property
    def per_head(self) -> bool:
        return "{head}" in self.name

    def prefixes(self, n_links: int) -> list[str]:
        """The parameter prefix of each copy: one per head, or the one of a shared layer."""
        if not self.per_head:
            return [self.name]
        return [self.name.format(head=head) for head in range(n_links)]

    def shapes(self) -> dict[str, tuple[int, ...]]:
        """Parameter suffix -> shape of one copy."""
        return {"weight": (self.n_out, self.n_in), "bias": (self.n_out,)}

    def stacked(self, params: Mapping[str, Tensor], n_links: int) -> tuple[Tensor, Tensor]:
        """This layer's parameters from ``params`` (a state_dict): W (copies, out, in) and
        b (copies, out), one copy per head (or one for a shared layer)."""
        prefixes = self.prefixes(n_links)
        return (torch.stack([params[f"{prefix}.weight"] for prefix in prefixes]),
                torch.stack([params[f"{prefix}.bias"] for prefix in prefixes]))


class _Shaped(Protocol):
    @property
    def shape(self) -> torch.Size: ...


def _chain(part: str, name: str, widths: Iterable[int], activation: str | None,
           last: str | None, *, step: int = 1) -> tuple[Dense, ...]:
    """Dense layers widths[0] -> widths[1] -> ... named name.format(index=step * i), with
    ``activation`` after each but the last, which takes ``last``."""
    pairs = list(itertools.pairwise(widths))
    return tuple(
        Dense(part, i, name.replace("{index}", str(step * i)), n_in, n_out,
              activation if i < len(pairs) - 1 else last)
        for i, (n_in, n_out) in enumerate(pairs)
    )


class NetworkLayout:
    """What every layout offers: its dense layers in evaluation order, and checks of a
    network's parameters against them."""

    arch: str
    n_joints: int
    n_links: int

    @property
    def layers(self) -> tuple[Dense, ...]:
        raise NotImplementedError

    @property
    def n_enc(self) -> int:
        return encoding_size(self.n_joints)

    def part(self, name: str) -> tuple[Dense, ...]:
        """The layers of one part, in order."""
        return tuple(d for d in self.layers if d.part == name)

    def parameter_shapes(self) -> dict[str, tuple[int, ...]]:
        """Every parameter's name and shape, in the modules' (state_dict) order: the shared
        layers, then head by head its layers."""
        shapes: dict[str, tuple[int, ...]] = {}
        shared = [d for d in self.layers if not d.per_head]
        per_head = [d for d in self.layers if d.per_head]
        for d in shared:
            shapes.update({f"{d.name}.{key}": shape for key, shape in d.shapes().items()})
        for head in range(self.n_links):
            for d in per_head:
                prefix = d.name.format(head=head)
                shapes.update({f"{prefix}.{key}": shape for key, shape in d.shapes().items()})
        return shapes

    def parameter_count(self) -> int:
        return sum(math.prod(shape) for shape in self.parameter_shapes().values())

    def check_parameters(self, params: Mapping[str, _Shaped], what: str = "the network") -> None:
        """Raise LayoutMismatch, naming the differences, unless ``params`` (a state_dict, or
        named parameters) holds exactly this layout's parameters with its shapes."""
        want = self.parameter_shapes()
        problems = [f"{name} missing" for name in want if name not in params]
        problems += [f"{name} not in the layout" for name in params if name not in want]
        problems += [f"{name} is {tuple(params[name].shape)}, the layout says {shape}"
                     for name, shape in want.items() if name in params and tuple(params[name].shape) != shape]
        if problems:
            shown = "; ".join(problems[:6]) + (f"; and {len(problems) - 6} more" if len(problems) > 6 else "")
            raise LayoutMismatch(f"{what} does not follow its {self.arch} layout {self}: {shown}")


def _default_head_widths() -> tuple[int, ...]:
    return RNDF_HEAD_WIDTHS  # read when a layout is made, so that tests may change it


@dataclass(frozen=True)
class RNDFLayout(NetworkLayout):
    """The RNDF network for ``n_joints`` m, ``n_links`` L and feature size ``k`` K (see the
    module's docstring); ``head_widths``: fc_in's output width (the passed feature), then the
    tail's hidden widths."""

    n_joints: int
    n_links: int
    k: int
    head_widths: tuple[int, ...] = field(default_factory=_default_head_widths)
    arch: str = field(default="rndf", init=False)

    def __post_init__(self) -> None:
        check_rndf_sizes(self.n_joints, self.k)
        if self.n_links < 1:
            raise ValueError(f"n_links must be positive, got {self.n_links}")
        if len(self.head_widths) < 2 or any(w < 1 for w in self.head_widths):
            raise ValueError(f"head_widths must be positive widths, the passed feature's and at least one "
                             f"hidden width of the tail, got {self.head_widths}")

    @cached_property
    def backbone(self) -> tuple[Dense, ...]:
        """E -> K -> K/2 -> K/4 -> K/2 -> K - E, GELU after each (its output is then
        concatenated with the encoding)."""
        widths = (self.n_enc, *(self.k // d for d in RNDF_BACKBONE_DIVISORS), self.k - self.n_enc)
        return _chain("backbone", "backbone.layers.{index}", widths, RNDF_ACTIVATION, RNDF_ACTIVATION)

    @cached_property
    def residual(self) -> tuple[Dense, Dense]:
        """Each head's residual block: fc_1 K -> K/2 (GELU), fc_2 K/2 -> K (+ f, GELU)."""
        inner = self.k // RNDF_RESIDUAL_DIVISOR
        return (Dense("res1", None, "heads.{head}.res.fc_1", self.k, inner, RNDF_ACTIVATION),
                Dense("res2", None, "heads.{head}.res.fc_2", inner, self.k, RNDF_ACTIVATION, adds_input=True))

    @cached_property
    def fc_in(self) -> Dense:
        """Each head's K -> 64: its activated output is what the head adds to the passed feature."""
        return Dense("fc_in", None, "heads.{head}.fc_in", self.k, self.head_widths[0], RNDF_ACTIVATION,
                     passes_feature=True)

    @cached_property
    def tail(self) -> tuple[Dense, ...]:
        """Each head's 64 -> 32 -> 16 -> 8 -> 1 after the feature sum, GELU between; the
        modules' ``rest`` Sequential, whose Linear layers sit at even indices."""
        return _chain("tail", "heads.{head}.rest.{index}", (*self.head_widths, RNDF_OUTPUTS_PER_HEAD),
                      RNDF_ACTIVATION, None, step=2)

    @property
    def passed_width(self) -> int:
        """The width of the feature passed from head to head."""
        return self.fc_in.n_out

    @property
    def head_layers(self) -> tuple[Dense, ...]:
        """One head's layers in order: res1, res2, fc_in, then the tail."""
        return (*self.residual, self.fc_in, *self.tail)

    @property
    def layers(self) -> tuple[Dense, ...]:
        """The backbone, then one head's layers: the kernel's order of its parts (RNDF_PARTS)."""
        return (*self.backbone, *self.head_layers)

    def topology(self) -> str:
        """What is fixed in code rather than widths: the encoding, each part's activations and
        additions, and the outputs per head; ``KERNEL_TOPOLOGY`` for the layout implemented by
        rndf.fast and the C kernel."""
        res1, res2 = self.residual
        return "; ".join([
            f"encoding={'|'.join(ENCODING_TERMS)}",
            f"backbone={_repeated(self.backbone)}",
            "feature=backbone|encoding",
            f"res1={_single(res1)}",
            f"res2={_single(res2)}",
            f"fc_in={_single(self.fc_in)}",
            f"tail={_repeated(self.tail)}",
            f"outputs={self.tail[-1].n_out}",
        ])

    def check_topology(self, what: str) -> None:
        """Raise LayoutMismatch unless this layout's topology is KERNEL_TOPOLOGY (what rndf.fast
        and the C kernel compute); ``what`` names the one that would compute it."""
        if self.topology() != KERNEL_TOPOLOGY:
            raise LayoutMismatch(f"{what} computes the RNDF topology {KERNEL_TOPOLOGY!r}, "
                                 f"not this layout's {self.topology()!r}")

    def with_head_widths(self, head_widths: tuple[int, ...]) -> RNDFLayout:
        return dataclasses.replace(self, head_widths=head_widths)


def _single(d: Dense) -> str:
    words = ["+input"] if d.adds_input else []
    words.append(d.activation or "linear")
    if d.passes_feature:
        words.append("+passed")
    return ",".join(words)


def _repeated(layers: tuple[Dense, ...]) -> str:
    """A part of two or more layers: "<the hidden layers' activation>*,<the last's>"."""
    hidden = {_single(d) for d in layers[:-1]}
    if len(hidden) != 1:
        return ",".join(_single(d) for d in layers)
    return f"{hidden.pop()}*,{_single(layers[-1])}"


@dataclass(frozen=True)
class MultiHeadLayout(NetworkLayout):
    """MultiHeadMLP: trunk E -> 64 -> 64 -> 64 -> 64 - E, GELU after each, concatenated with the
    encoding (64); per link a head 64 -> 128 -> 64 -> 32 -> 16 -> 1, GELU between."""

    n_joints: int
    n_links: int
    arch: str = field(default="multihead", init=False)

    @property
    def layers(self) -> tuple[Dense, ...]:
        w = MULTIHEAD_WIDTH
        trunk_widths = (self.n_enc, w, w, w, w - self.n_enc)
        trunk = _chain("trunk", "trunk.{index}", trunk_widths, "gelu", "gelu", step=2)
        heads = _chain("heads", "heads.{head}.{index}", (w, *MULTIHEAD_HEAD_WIDTHS, 1), "gelu", None, step=2)
        return (*trunk, *heads)


@dataclass(frozen=True)
class NeuralJSDFLayout(NetworkLayout):
    """NeuralJSDF: E -> 256 -> 256 - E, ReLU after each, concatenated with the encoding (256),
    then 256 -> 256 -> 256 -> L, ReLU between."""

    n_joints: int
    n_links: int
    arch: str = field(default="njsdf", init=False)

    @property
    def layers(self) -> tuple[Dense, ...]:
        w = NJSDF_WIDTH
        inner = _chain("inner", "inner.{index}", (self.n_enc, w, w - self.n_enc), "relu", "relu", step=2)
        outer = _chain("outer", "outer.{index}", (w, w, w, self.n_links), "relu", None, step=2)
        return (*inner, *outer)
