"""Neural networks of the model core: RNDF and the two baselines it is compared with.

Every network maps joint angles ``q`` (B, m) in radians and points ``p`` (B, 3) in metres,
in the robot base frame, to one signed distance per link ``d`` (B, L) in metres
(negative inside, positive outside).  All three start from the same position encoding
``[x, sin x, cos x]`` of ``x = [q, p]`` (3 * (m + 3) values) and end in L outputs:

- ``RNDF``          the paper's model: an hourglass backbone shared by all links, one head
                    per link, and *feature passing* along the kinematic chain.
- ``MultiHeadMLP``  baseline: a plain trunk and one plain head per link, no passing.
- ``NeuralJSDF``    baseline: one MLP with a skip connection and L outputs.

``build_network(NetworkConfig(...))`` builds any of them; ``distance_and_jacobian`` gives
d together with dd/dq and/or dd/dp for any of them.  Their layers (widths, order,
activations, parameter names) are described once, in ``rndf.layout``: the modules here are
built from those layouts and checked against them when built.  Parameter counts for the
iiwa (m=7, L=8): RNDF 95,098 at K=64 and 243,466 at K=128, MultiHeadMLP 166,122,
NeuralJSDF 199,658 (tests/unit/test_networks.py).

This module knows nothing of gRPC, files or robots: it is pure torch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

import rndf.layout as _layout
from rndf.layout import (
    MULTIHEAD_WIDTH,
    NJSDF_WIDTH,
    Dense,
    MultiHeadLayout,
    NetworkLayout,
    NeuralJSDFLayout,
    RNDFLayout,
    check_rndf_sizes,
    encoding_size,
)

__all__ = [
    "ARCHS",
    "RNDF",
    "DistanceJacobian",
    "DistanceNetwork",
    "MinDistanceGradient",
    "MultiHeadMLP",
    "NetworkConfig",
    "NeuralJSDF",
    "build_network",
    "check_inputs",
    "check_links",
    "count_parameters",
    "distance_and_jacobian",
    "encoding_size",
    "min_distance_and_gradient",
    "position_encoding",
]

logger = logging.getLogger(__name__)

ARCHS = ("rndf", "multihead", "njsdf")


def position_encoding(q: Tensor, p: Tensor) -> Tensor:
    """Encode ``x = [q, p]`` as ``[x, sin x, cos x]``.

    q: (B, m) joint angles in rad, p: (B, 3) points in m  ->  (B, 3 * (m + 3)),
    laid out as [q, p, sin q, sin p, cos q, cos p] (the reference release's order).
    """
    x = torch.cat([q, p], dim=-1)  # (B, m + 3)
    return torch.cat([x, torch.sin(x), torch.cos(x)], dim=-1)  # (B, 3 * (m + 3))


def check_inputs(q: Any, p: Any, n_joints: int | None) -> None:
    """Raise ValueError, naming the argument, unless q is (B, n_joints) and p is (B, 3).

    Both must be floating-point tensors of one dtype on one device.  n_joints=None
    accepts any m.
    """
    for name, t in (("q", q), ("p", p)):
        if not isinstance(t, Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise ValueError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")
    if q.ndim != 2 or (n_joints is not None and q.shape[1] != n_joints):
        raise ValueError(
            f"q must have shape (B, {'m' if n_joints is None else n_joints}) (joint angles in rad), "
            f"got {tuple(q.shape)}"
        )
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"p must have shape (B, 3) (points in m), got {tuple(p.shape)}")
    if q.shape[0] != p.shape[0]:
        raise ValueError(
            f"q and p must have the same batch size B, got q {tuple(q.shape)} "
            f"and p {tuple(p.shape)}"
        )
    if q.dtype != p.dtype:
        raise ValueError(f"q and p must have the same dtype, got q {q.dtype} and p {p.dtype}")
    if q.device != p.device:
        raise ValueError(f"q and p must be on the same device, got q {q.device}, p {p.device}")


# ---------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class NetworkConfig:
    """Which network to build, and its sizes.  JSON-safe via to_dict() / from_dict()."""

    arch: str = "rndf"  # "rndf" | "multihead" | "njsdf"
    n_joints: int = 7  # m: joint angles in q (iiwa: 7)
    n_links: int = 8  # L: links, i.e. distances out (iiwa: 8, base link included)
    k: int = 64  # RNDF global feature size K (paper: 64 or 128); multiple of 4, more than
    #              3 * (m + 3). Ignored by the baselines, whose widths are fixed.
    dropout: float = 0.0  # RNDF backbone dropout, active in train() mode only (the reference
    #                       release trains with 0.2); ignored by the baselines.
    # RNDF heads: fc_in's output (the feature passed from head to head), then the tail's hidden
    # widths (rndf.layout.RNDF_HEAD_WIDTHS, the paper's 64, 32, 16, 8, unless given; checkpoints
    # from before this field have those). Ignored by the baselines.
    head_widths: tuple[int, ...] = dataclasses.field(default_factory=lambda: _layout.RNDF_HEAD_WIDTHS)

    def __post_init__(self) -> None:
        widths = self.head_widths
        if isinstance(widths, (str, bytes)) or not isinstance(widths, Sequence) or not all(
                isinstance(w, int) and not isinstance(w, bool) for w in widths):
            raise ValueError(f"head_widths must be a sequence of ints, got {widths!r}")
        object.__setattr__(self, "head_widths", tuple(widths))  # a JSON list -> a tuple, comparable
        if len(self.head_widths) < 2 or min(self.head_widths) < 1:
            raise ValueError(f"head_widths must hold the passed feature's width and at least one hidden "
                             f"width of the tail, every one >= 1, got {list(self.head_widths)}")
        if self.arch not in ARCHS:
            raise ValueError(f"arch must be one of {ARCHS}, got {self.arch!r}")
        # n_joints may be 0: a chain with no joints (the Allegro palm) is a field of p alone
        for name, least in (("n_joints", 0), ("n_links", 1), ("k", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < least:
                raise ValueError(f"{name} must be an int >= {least}, got {value!r}")
        if not isinstance(self.dropout, (int, float)) or isinstance(self.dropout, bool):
            raise ValueError(f"dropout must be a float in [0, 1), got {self.dropout!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        n_enc = encoding_size(self.n_joints)
        if self.arch == "rndf":
            check_rndf_sizes(self.n_joints, self.k)
        width = {"multihead": MULTIHEAD_WIDTH, "njsdf": NJSDF_WIDTH}.get(self.arch)
        if width is not None and width <= n_enc:
            raise ValueError(
                f"arch {self.arch!r} has fixed width {width}, which must exceed the position "
                f"encoding size 3 * (n_joints + 3) = {n_enc}; use arch 'rndf' with a larger k"
            )

    def to_dict(self) -> dict[str, Any]:
        """A JSON-safe dict of every field."""
        return {**dataclasses.asdict(self), "head_widths": list(self.head_widths)}

    def describe(self) -> str:
        """E.g. "rndf K=64", "rndf K=24 (heads 24-16-8)" (head widths named where they are not
        the paper's), "njsdf"."""
        if self.arch != "rndf":
            return self.arch
        heads = "" if self.head_widths == _layout.RNDF_HEAD_WIDTHS else \
            f" (heads {'-'.join(map(str, self.head_widths))})"
        return f"rndf K={self.k}{heads}"

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> NetworkConfig:
        """Inverse of to_dict().  Missing keys take their defaults; unknown keys and bad
        values raise ValueError."""
        if not isinstance(data, Mapping):
            raise ValueError(f"network config must be a mapping, got {type(data).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"unknown network config key(s) {unknown}; known keys are {sorted(known)}"
            )
        return cls(**data)


# ---------------------------------------------------------------------------------------
# Building blocks


ACTIVATIONS: dict[str, Callable[[Tensor], Tensor]] = {"gelu": F.gelu, "relu": F.relu}
ACTIVATION_MODULES: dict[str, type[nn.Module]] = {"gelu": nn.GELU, "relu": nn.ReLU}


def linear(layer: Dense) -> nn.Linear:
    """The torch layer of one laid-out dense layer (without its activation)."""
    return nn.Linear(layer.n_in, layer.n_out)


def activation(layer: Dense) -> Callable[[Tensor], Tensor]:
    """The function applied after ``layer``: its activation, or the identity."""
    if layer.activation is None:
        return _identity
    return ACTIVATIONS[layer.activation]


def _identity(x: Tensor) -> Tensor:
    return x


def sequential(layers: Sequence[Dense]) -> nn.Sequential:
    """Linear layers in order, each followed by its activation module where it has one
    (Linear layers at even indices while every layer but the last has one)."""
    modules: list[nn.Module] = []
    for layer in layers:
        modules.append(linear(layer))
        if layer.activation is not None:
            modules.append(ACTIVATION_MODULES[layer.activation]())
    return nn.Sequential(*modules)


class DistanceNetwork(nn.Module):
    """Base class: checks q and p, encodes them, and leaves the rest to ``encoded_forward``."""

    layout: NetworkLayout

    def __init__(self, n_joints: int, n_links: int) -> None:
        super().__init__()
        self.n_joints = n_joints
        self.n_links = n_links

    @property
    def config(self) -> NetworkConfig:
        raise NotImplementedError

    def _check_layout(self) -> None:
        """Raise LayoutMismatch unless the modules built hold exactly the layout's parameters."""
        self.layout.check_parameters(dict(self.named_parameters()), f"the {type(self).__name__} modules")

    def forward(self, q: Tensor, p: Tensor) -> Tensor:
        """q: (B, m) joint angles in rad, p: (B, 3) points in m -> d: (B, L) in m.

        q and p must share the dtype and device of the network's parameters.
        """
        check_inputs(q, p, self.n_joints)
        weight = self.first_layer.weight
        if q.dtype != weight.dtype or q.device != weight.device:
            raise ValueError(
                f"q and p are {q.dtype} on {q.device} but the network's parameters are "
                f"{weight.dtype} on {weight.device}; move one with .to(...)"
            )
        return self.encoded_forward(position_encoding(q, p))

    @property
    def first_layer(self) -> nn.Linear:
        raise NotImplementedError

    def encoded_forward(self, x: Tensor) -> Tensor:
        """x: (B, 3 * (m + 3)) position encoding -> d: (B, L)."""
        raise NotImplementedError


# ---------------------------------------------------------------------------------------
# RNDF


class HourglassBackbone(nn.Module):
    """Encoding (B, E) -> global feature (B, K).

    The layout's backbone (Linear E->K, K->K/2, K/2->K/4, K/4->K/2, K/2->(K-E), GELU after
    each), then the encoding is concatenated back on (skip connection).
    """

    def __init__(self, layers: Sequence[Dense], dropout: float = 0.0) -> None:
        super().__init__()
        self.layers = nn.ModuleList(linear(layer) for layer in layers)
        self._activations = [activation(layer) for layer in layers]
        # Dropout before every layer but the first, as in the reference release.  An
        # Identity when off, so that vmap-based Jacobians never meet a random op.
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(self, enc: Tensor) -> Tensor:
        x = enc
        for i, (layer, act) in enumerate(zip(self.layers, self._activations, strict=True)):
            if i > 0:
                x = self.dropout(x)
            x = act(layer(x))
        return torch.cat([x, enc], dim=-1)  # (B, K - E) + (B, E) -> (B, K)


class ResidualBlock(nn.Module):
    """(B, K) -> (B, K): GELU(x + fc_2(GELU(fc_1(x)))), with fc_1: K->K/2, fc_2: K/2->K
    (the layout's residual layers; fc_2 adds the block's input before its activation)."""

    def __init__(self, fc_1: Dense, fc_2: Dense) -> None:
        super().__init__()
        if fc_1.adds_input or not fc_2.adds_input:
            raise ValueError("a residual block adds its input before its second layer's activation only")
        self.fc_1 = linear(fc_1)
        self.fc_2 = linear(fc_2)
        self._act_1, self._act_2 = activation(fc_1), activation(fc_2)

    def forward(self, x: Tensor) -> Tensor:
        return self._act_2(x + self.fc_2(self._act_1(self.fc_1(x))))


class LinkHead(nn.Module):
    """One link's head: residual block, then K->64 (``fc_in``), then 64->32->16->8->1.

    Feature passing: the 64-d feature after ``fc_in`` *and its GELU* is summed with the
    feature passed on by the previous head, and that sum both feeds this head's remaining
    layers and is passed on to the next head:

        h_k = GELU(fc_in_k(res_k(f))) + h_{k-1},   h_{-1} = 0,   d_k = rest_k(h_k)

    so h_k is the cumulative sum of the heads' activated features up to k.  This is the
    reference release's order (it taps and adds at the layer after the first GELU); adding
    before the GELU instead would give the same parameter count.  There is no GELU after
    the sum: the next layer is linear.
    """

    def __init__(self, layout: RNDFLayout) -> None:
        super().__init__()
        self.res = ResidualBlock(*layout.residual)
        self.fc_in = linear(layout.fc_in)
        self._act_in = activation(layout.fc_in)
        self.rest = sequential(layout.tail)  # 64 -> 32 -> 16 -> 8 -> 1

    def forward(self, f: Tensor, passed: Tensor | None) -> tuple[Tensor, Tensor]:
        """f: (B, K) global feature, passed: (B, 64) or None -> (d (B, 1), h (B, 64))."""
        h = self._act_in(self.fc_in(self.res(f)))  # (B, 64)
        if passed is not None:
            h = h + passed
        return self.rest(h), h


class RNDF(DistanceNetwork):
    """Robot Neural Distance Function: the layout ``rndf.layout.RNDFLayout``.

    (q, p) -> encoding (B, E) -> hourglass backbone -> global feature (B, K) -> one
    ``LinkHead`` per link, links in kinematic-chain order (base first), each head passing
    its 64-d feature on to the next -> d (B, L).
    Parameters for m=7, L=8: 95,098 at K=64, 243,466 at K=128.
    """

    layout: RNDFLayout

    def __init__(self, n_joints: int = 7, n_links: int = 8, k: int = 64, dropout: float = 0.0,
                 head_widths: Sequence[int] | None = None):
        """``head_widths``: fc_in's output, then the tail's hidden widths; None: the layout's
        (``rndf.layout.RNDF_HEAD_WIDTHS``)."""
        widths = tuple(_layout.RNDF_HEAD_WIDTHS if head_widths is None else head_widths)
        NetworkConfig("rndf", n_joints, n_links, k, dropout, widths)  # validates the sizes
        super().__init__(n_joints, n_links)
        self.k = k
        self.dropout = dropout
        self.layout = RNDFLayout(n_joints, n_links, k, widths)
        self.backbone = HourglassBackbone(self.layout.backbone, dropout)
        self.heads = nn.ModuleList(LinkHead(self.layout) for _ in range(n_links))
        self._check_layout()

    @property
    def config(self) -> NetworkConfig:
        return NetworkConfig("rndf", self.n_joints, self.n_links, self.k, self.dropout,
                             self.layout.head_widths)

    @property
    def first_layer(self) -> nn.Linear:
        layer = self.backbone.layers[0]
        assert isinstance(layer, nn.Linear)
        return layer

    def encoded_forward(self, x: Tensor) -> Tensor:
        f = self.backbone(x)  # (B, K)
        d, passed = [], None
        for head in self.heads:
            d_k, passed = head(f, passed)  # (B, 1), (B, 64)
            d.append(d_k)
        return torch.cat(d, dim=-1)  # L x (B, 1) -> (B, L)


# ---------------------------------------------------------------------------------------
# Baselines


class MultiHeadMLP(DistanceNetwork):
    """Multi-head baseline: RNDF's layout with plain layers and no feature passing.

    Trunk E->64->64->64->(64-E), GELU after each, concatenated with the encoding (-> 64),
    then per link a head 64->128->64->32->16->1 with GELU between layers
    (``rndf.layout.MultiHeadLayout``).
    166,122 parameters for m=7, L=8.  The paper gives no code; this layout reproduces its
    count, and GELU matches RNDF so that the comparison isolates the architecture.
    """

    def __init__(self, n_joints: int = 7, n_links: int = 8) -> None:
        NetworkConfig("multihead", n_joints, n_links)  # validates the sizes
        super().__init__(n_joints, n_links)
        self.layout = MultiHeadLayout(n_joints, n_links)
        self.trunk = sequential(self.layout.part("trunk"))  # GELU after its last layer too
        self.heads = nn.ModuleList(sequential(self.layout.part("heads")) for _ in range(n_links))
        self._check_layout()

    @property
    def config(self) -> NetworkConfig:
        return NetworkConfig("multihead", self.n_joints, self.n_links)

    @property
    def first_layer(self) -> nn.Linear:
        layer = self.trunk[0]
        assert isinstance(layer, nn.Linear)
        return layer

    def encoded_forward(self, x: Tensor) -> Tensor:
        f = torch.cat([self.trunk(x), x], dim=-1)  # (B, 64 - E) + (B, E) -> (B, 64)
        return torch.cat([head(f) for head in self.heads], dim=-1)  # L x (B, 1) -> (B, L)


class NeuralJSDF(DistanceNetwork):
    """Neural-JSDF baseline: one ReLU MLP with a skip connection of the encoding.

    E->256->(256-E), ReLU after each, concatenated with the encoding (-> 256), then
    256->256->256->L with ReLU between layers (``rndf.layout.NeuralJSDFLayout``).
    199,658 parameters for m=7, L=8.
    """

    def __init__(self, n_joints: int = 7, n_links: int = 8) -> None:
        NetworkConfig("njsdf", n_joints, n_links)  # validates the sizes
        super().__init__(n_joints, n_links)
        self.layout = NeuralJSDFLayout(n_joints, n_links)
        self.inner = sequential(self.layout.part("inner"))  # ReLU after its last layer too
        self.outer = sequential(self.layout.part("outer"))
        self._check_layout()

    @property
    def config(self) -> NetworkConfig:
        return NetworkConfig("njsdf", self.n_joints, self.n_links)

    @property
    def first_layer(self) -> nn.Linear:
        layer = self.inner[0]
        assert isinstance(layer, nn.Linear)
        return layer

    def encoded_forward(self, x: Tensor) -> Tensor:
        f = torch.cat([self.inner(x), x], dim=-1)  # (B, 256 - E) + (B, E) -> (B, 256)
        out: Tensor = self.outer(f)  # (B, L)
        return out


def build_network(config: NetworkConfig) -> DistanceNetwork:
    """A freshly initialised network (float32, CPU, train mode) for ``config``."""
    if not isinstance(config, NetworkConfig):
        raise TypeError(f"config must be a NetworkConfig, got {type(config).__name__}")
    if config.arch == "rndf":
        net: DistanceNetwork = RNDF(config.n_joints, config.n_links, config.k, config.dropout,
                                    config.head_widths)
    elif config.arch == "multihead":
        net = MultiHeadMLP(config.n_joints, config.n_links)
    else:
        net = NeuralJSDF(config.n_joints, config.n_links)
    logger.debug("built %s, %d parameters", config, count_parameters(net))
    return net


def count_parameters(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(t.numel() for t in model.parameters() if t.requires_grad)


# ---------------------------------------------------------------------------------------
# Derivatives


class DistanceJacobian(NamedTuple):
    """d: (B, L); dd_dq: (B, L, m) or None; dd_dp: (B, L, 3) or None."""

    d: Tensor
    dd_dq: Tensor | None
    dd_dp: Tensor | None


def distance_and_jacobian(
    model: nn.Module, q: Tensor, p: Tensor, *, wrt_q: bool = True, wrt_p: bool = False
) -> DistanceJacobian:
    """Distances and their derivatives with respect to the inputs, for any network here.

    q: (B, m), p: (B, 3)  ->  DistanceJacobian(d (B, L), dd_dq (B, L, m) if wrt_q else None,
    dd_dp (B, L, 3) if wrt_p else None).

    The caller need not set requires_grad, and it works under torch.no_grad() and
    torch.inference_mode().  Under plain grad mode, with parameters that require grad, the
    results stay differentiable with respect to the parameters (for a loss on the
    Jacobian); wrap the call in torch.no_grad() to evaluate only.  Memory is about L times
    a forward pass's activations: chunk large batches.

    Method: one forward pass, then L reverse passes (one per link) batched with vmap over
    one-hot cotangents.  Measured on 2 Xeon cores, fp32, batch 4096, m=7, L=8, dd/dq only
    (best of several runs, us/sample; the forward alone: 2.4 at K=64, 3.8 at K=128):

        method                                   K=64   K=128
        vmap over L cotangents of one vjp        27.2    48.9   <- used here
        L autograd.grad passes, retain_graph     28.5    47.0   (the same within noise)
        vmap over the batch of jacrev            35.9    59.9
        vmap over m tangents of one jvp          43.2    64.7
        vmap over the batch of jacfwd            43.6    77.2

    Reverse mode wins: L=8 outputs against m=7 (or m+3=10) inputs, and each link's reverse
    pass skips the heads after it.  Asking for dd/dp as well costs almost nothing more.  A
    hand-written reverse pass for RNDF (GELU derivatives computed once, all links at once)
    measured 18.9 against 29.1 us/sample at K=64 for dd/dq and dd/dp: an option if the
    Jacobian ever dominates serving.
    """
    check_inputs(q, p, getattr(model, "n_joints", None))
    if not (wrt_q or wrt_p):
        return DistanceJacobian(model(q, p), None, None)

    with _forward_for_vjp(model, q, p, wrt_q, wrt_p) as (d, vjp_fn):
        n_batch, n_links = d.shape
        # one one-hot cotangent per link: (L, B, L), row l selects output l
        eye = torch.eye(n_links, dtype=d.dtype, device=d.device)
        cotangents = eye.unsqueeze(1).expand(n_links, n_batch, n_links)
        per_cotangent = torch.func.vmap(vjp_fn)(cotangents)  # tuple of (L, B, m) and/or (L, B, 3)
        grads = [g.transpose(0, 1).contiguous() for g in per_cotangent]  # (L, B, .) -> (B, L, .)
    dd_dq = grads[0] if wrt_q else None
    dd_dp = grads[-1] if wrt_p else None
    return DistanceJacobian(d, dd_dq, dd_dp)


class MinDistanceGradient(NamedTuple):
    """d: (B, L) every link's distance; link: (B,) int64, the link whose derivatives follow
    (the closest: the first of the row's smallest distances, unless given); dd_dq: (B, m)
    or None and dd_dp: (B, 3) or None, of that link. ``d_min``: (B,), d at that link."""

    d: Tensor
    link: Tensor
    dd_dq: Tensor | None
    dd_dp: Tensor | None

    @property
    def d_min(self) -> Tensor:
        return self.d.gather(1, self.link[:, None])[:, 0]


def check_links(link: Tensor, n_samples: int, n_links: int, device: torch.device) -> None:
    """Raise ValueError unless ``link`` is an int64 (n_samples,) tensor on ``device`` of links
    in [0, n_links)."""
    if not isinstance(link, Tensor) or link.dtype != torch.int64 or tuple(link.shape) != (n_samples,):
        raise ValueError(f"link must be an int64 tensor of shape ({n_samples},), got "
                         f"{getattr(link, 'dtype', type(link).__name__)} {tuple(getattr(link, 'shape', ()))}")
    if link.device != device:
        raise ValueError(f"link is on {link.device}, the samples on {device}")
    if n_samples and (int(link.min()) < 0 or int(link.max()) >= n_links):
        raise ValueError(f"link must hold links in [0, {n_links}), got {int(link.min())} to "
                         f"{int(link.max())}")


def min_distance_and_gradient(
    model: nn.Module,
    q: Tensor,
    p: Tensor,
    *,
    wrt_q: bool = True,
    wrt_p: bool = False,
    link: Tensor | None = None,
) -> MinDistanceGradient:
    """Every link's distance and the derivatives of one link per sample, for any network
    here: the closest link's (the first of the smallest distances, as ``torch.min`` picks
    it), or ``link`` (B,) int64 where given.

    q: (B, m), p: (B, 3) -> MinDistanceGradient(d (B, L), link (B,), dd_dq (B, m) if wrt_q
    else None, dd_dp (B, 3) if wrt_p else None). One forward pass and one reverse pass
    whose cotangent is one-hot at each sample's link (``distance_and_jacobian`` does L), so
    that its derivatives are that link's row of the full Jacobian; grad modes as there.
    """
    check_inputs(q, p, getattr(model, "n_joints", None))
    if link is not None:
        check_links(link, q.shape[0], getattr(model, "n_links", 1 << 62), q.device)
    if not (wrt_q or wrt_p):
        d = model(q, p)
        return MinDistanceGradient(d, d.min(dim=1).indices if link is None else link, None, None)
    with _forward_for_vjp(model, q, p, wrt_q, wrt_p) as (d, vjp_fn):
        if link is None:
            link = d.detach().min(dim=1).indices  # (B,): the first link on ties
        cotangent = F.one_hot(link, d.shape[1]).to(d.dtype)  # (B, L): 1 at each sample's link
        grads = vjp_fn(cotangent)  # (B, m) and/or (B, 3)
    return MinDistanceGradient(d, link, grads[0] if wrt_q else None, grads[-1] if wrt_p else None)


@contextlib.contextmanager
def _forward_for_vjp(
    model: Callable[[Tensor, Tensor], Tensor], q: Tensor, p: Tensor, wrt_q: bool, wrt_p: bool
) -> Iterator[tuple[Tensor, Callable[..., tuple[Tensor, ...]]]]:
    """d = model(q, p) (B, L) and its vjp function over the inputs asked for ((q, p), q or p),
    usable inside the block. Inference tensors cannot take part in autograd: the block steps
    out of inference mode, copies such inputs, and keeps the caller's grad mode (torch.func
    computes its derivatives anyway)."""
    grad_enabled = torch.is_grad_enabled()
    with torch.inference_mode(False), torch.set_grad_enabled(grad_enabled):
        if q.is_inference():
            q = q.clone()
        if p.is_inference():
            p = p.clone()
        if wrt_q and wrt_p:
            yield _vjp(model, q, p)
        elif wrt_q:
            yield _vjp(lambda q_: model(q_, p), q)
        else:
            yield _vjp(lambda p_: model(q, p_), p)


def _vjp(fn: Callable[..., Tensor], *primals: Tensor) -> tuple[Tensor, Callable[..., tuple[Tensor, ...]]]:
    """torch.func.vjp without auxiliary outputs: (fn(*primals), its vjp function)."""
    result = torch.func.vjp(fn, *primals)
    return result[0], result[1]
