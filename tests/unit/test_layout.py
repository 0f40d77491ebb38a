"""rndf.layout, the one description of the networks, against what is built from it: the torch
modules (rndf.networks), the fast path's stacked heads (rndf.fast), the C kernel's buffers and
its compiled-in layout (rndf.native); each check shown to fail when one side changes, and a
change of widths in the layout alone followed by every path."""

from __future__ import annotations

import ctypes
import math
import types

import pytest
import torch
from random_rndf import L, M, inputs, relative, rndf

import rndf.layout as layout_module
import rndf.native as native
import rndf.networks as networks
from rndf.fast import EagerEvaluator, FastRNDF, fast_evaluator
from rndf.layout import (
    KERNEL_TOPOLOGY,
    LayoutMismatch,
    MultiHeadLayout,
    NeuralJSDFLayout,
    RNDFLayout,
)
from rndf.native import NativeForward, NativeUnavailable
from rndf.networks import RNDF, MultiHeadMLP, NeuralJSDF, count_parameters, distance_and_jacobian

try:
    native.load_library()
    HAVE_NATIVE = True
except NativeUnavailable:  # no C compiler here: the torch path is what runs
    HAVE_NATIVE = False
needs_native = pytest.mark.skipif(not HAVE_NATIVE, reason="the native kernel cannot be built here")


def widths(layers) -> list[tuple[int, int, str | None]]:
    return [(d.n_in, d.n_out, d.activation) for d in layers]


# --------------------------------------------------------------------------- the description


def test_rndf_layout_is_the_documented_network():
    """The layout written out by hand (issue 30): m=7 gives 30 encoding values; backbone
    30 -> 64 -> 32 -> 16 -> 32 -> 34 with GELU; residual 64 -> 32 -> 64 (+ input); fc_in
    64 -> 64, its feature passed on; tail 64 -> 32 -> 16 -> 8 -> 1, the last linear."""
    lay = RNDFLayout(M, L, 64)
    assert lay.n_enc == 30
    gelu = "gelu"
    assert widths(lay.backbone) == [(30, 64, gelu), (64, 32, gelu), (32, 16, gelu), (16, 32, gelu),
                                    (32, 34, gelu)]
    assert widths(lay.residual) == [(64, 32, gelu), (32, 64, gelu)]
    assert [d.adds_input for d in lay.residual] == [False, True]
    assert widths([lay.fc_in]) == [(64, 64, gelu)] and lay.fc_in.passes_feature and lay.passed_width == 64
    assert widths(lay.tail) == [(64, 32, gelu), (32, 16, gelu), (16, 8, gelu), (8, 1, None)]
    assert [d.part for d in lay.layers] == ["backbone"] * 5 + ["res1", "res2", "fc_in"] + ["tail"] * 4
    assert [d.name for d in lay.tail] == [f"heads.{{head}}.rest.{i}" for i in (0, 2, 4, 6)]
    assert lay.topology() == KERNEL_TOPOLOGY
    assert lay.parameter_count() == 95_098 and RNDFLayout(M, L, 128).parameter_count() == 243_466
    assert MultiHeadLayout(M, L).parameter_count() == 166_122
    assert NeuralJSDFLayout(M, L).parameter_count() == 199_658


def test_sizes_the_layout_cannot_take():
    with pytest.raises(ValueError, match="multiple of 4"):
        RNDFLayout(M, L, 62)
    with pytest.raises(ValueError, match="must exceed the position encoding size"):
        RNDFLayout(M, L, 28)
    for head_widths in ((), (64,), (64, 0)):
        with pytest.raises(ValueError, match="head_widths must be positive widths"):
            RNDFLayout(M, L, 64, head_widths=head_widths)


# --------------------------------------------------------------------------- the modules


@pytest.mark.parametrize(("build", "lay"), [
    (lambda: RNDF(M, L, 64), RNDFLayout(M, L, 64)),
    (lambda: RNDF(4, 3, 32), RNDFLayout(4, 3, 32)),
    (lambda: MultiHeadMLP(M, L), MultiHeadLayout(M, L)),
    (lambda: NeuralJSDF(5, 6), NeuralJSDFLayout(5, 6)),
], ids=["rndf-k64", "rndf-k32", "multihead", "njsdf"])
def test_modules_are_the_layout(build, lay):
    net = build()
    shapes = {name: tuple(t.shape) for name, t in net.state_dict().items()}
    assert list(shapes.items()) == list(lay.parameter_shapes().items())  # names, order and shapes
    assert net.layout == lay and count_parameters(net) == lay.parameter_count()


def test_rndf_modules_apply_the_layouts_activations():
    """Each tail's Sequential holds the layout's activation after every layer but the last."""
    net = RNDF(M, L, 64)
    rest = net.heads[0].rest
    assert [type(m).__name__ for m in rest] == ["Linear", "GELU"] * 3 + ["Linear"]


def test_modules_that_stray_from_the_layout_are_refused(monkeypatch):
    net = RNDF(M, L, 64)
    net.layout = net.layout.with_head_widths((48, 32, 16, 8))  # the layout changed, not the modules
    with pytest.raises(LayoutMismatch, match=r"fc_in.weight is \(64, 64\), the layout says \(48, 64\)"):
        net._check_layout()
    # modules built otherwise than the layout says: the tails one layer short
    build = networks.sequential
    monkeypatch.setattr(networks, "sequential", lambda layers: build(layers[:-1]))
    with pytest.raises(LayoutMismatch, match=r"heads.0.rest.6.weight missing"):
        RNDF(M, L, 64)
    with pytest.raises(LayoutMismatch, match=r"trunk.6.weight missing"):
        MultiHeadMLP(M, L)


def test_another_activation_in_the_layout_reaches_the_modules_not_the_fast_path(monkeypatch):
    """The modules follow the layout's activation; FastRNDF and the kernel compute GELU only,
    so they refuse such a layout, and fast_evaluator falls back to the eager network."""
    monkeypatch.setattr(layout_module, "RNDF_ACTIVATION", "relu")
    net = RNDF(M, L, 32).eval()
    assert "relu" in net.layout.topology() and net.layout.topology() != KERNEL_TOPOLOGY
    enc = networks.position_encoding(*inputs(20))
    with torch.no_grad():
        x = enc
        for layer in net.backbone.layers:
            x = torch.relu(layer(x))
        assert torch.equal(net.backbone(enc), torch.cat([x, enc], 1))
    with pytest.raises(LayoutMismatch, match="FastRNDF computes the RNDF topology"):
        FastRNDF(net)
    with pytest.raises(NativeUnavailable, match="the native kernel computes the RNDF topology"):
        NativeForward(net)
    assert isinstance(fast_evaluator(net), EagerEvaluator)


# --------------------------------------------------------------------------- the stacked heads


@pytest.mark.parametrize("k", [32, 64])
def test_stacked_heads_are_the_layouts_layers(k):
    net = rndf(k, 2.0)
    lay, sd = net.layout, net.state_dict()
    fast = FastRNDF(net, native=False)
    assert [tuple(w.shape) for w, _ in fast._bb] == [(d.n_in, d.n_out) for d in lay.backbone]
    assert [tuple(w.shape) for w, _ in fast._heads] == [(L, d.n_in, d.n_out) for d in lay.head_layers]
    assert [tuple(b.shape) for _, b in fast._heads] == [(L, 1, d.n_out) for d in lay.head_layers]
    for (w, b), d in zip(fast._heads, lay.head_layers, strict=True):
        for head, prefix in enumerate(d.prefixes(L)):
            assert torch.equal(w[head], sd[f"{prefix}.weight"].T)
            assert torch.equal(b[head, 0], sd[f"{prefix}.bias"])


def test_stacked_heads_refuse_a_network_off_its_layout():
    net = rndf(64, 2.0)
    net.layout = RNDFLayout(M, L, 64, head_widths=(64, 32, 16))  # one tail layer fewer than the modules
    with pytest.raises(LayoutMismatch, match=r"heads.0.rest.6.weight not in the layout"):
        FastRNDF(net, native=False)


# --------------------------------------------------------------------------- the kernel


@needs_native
@pytest.mark.parametrize("k", [32, 64])
def test_kernel_buffers_are_the_layouts_layers(k):
    net = rndf(k, 2.0)
    lay, sd = net.layout, net.state_dict()
    kernel = NativeForward(net, amx=False)
    assert [layer.dense for layer in kernel.layers] == list(lay.layers)

    def pad(n: int) -> int:
        return -(-n // 16) * 16

    for layer in kernel.layers:
        d, copies = layer.dense, (L if layer.dense.per_head else 1)
        assert tuple(layer.w.shape) == (copies, d.n_in, pad(d.n_out))
        assert tuple(layer.wt.shape) == (copies, d.n_out, pad(d.n_in))
        assert tuple(layer.b.shape) == (copies, pad(d.n_out))
        for copy, prefix in enumerate(layer.prefixes):
            assert torch.equal(layer.w[copy, :, : d.n_out], sd[f"{prefix}.weight"].T)
            assert torch.equal(layer.b[copy, : d.n_out], sd[f"{prefix}.bias"])
            assert not layer.w[copy, :, d.n_out :].any()  # padding zero
        entry = getattr(kernel._net, d.part)
        entry = entry if d.index is None else entry[d.index]
        assert (entry.n_in, entry.n_out) == (d.n_in, d.n_out)
        assert (entry.n_pad, entry.n_in_pad) == (pad(d.n_out), pad(d.n_in))
    struct = kernel._net
    assert (struct.n_backbone, struct.n_tail, struct.k) == (len(lay.backbone), len(lay.tail), k)


def test_the_kernel_built_here_is_accepted():
    """A kernel refused for its layout must fail here, not skip the kernel's tests as a
    machine without a compiler does."""
    try:
        native.load_library()
    except NativeUnavailable as e:
        if "compiled for another layout" in str(e) or "does not report" in str(e):
            pytest.fail(f"the kernel built from rndf/csrc does not match rndf.native and rndf.layout: {e}")
        pytest.skip(f"the native kernel cannot be built here: {e}")


@needs_native
def test_the_kernel_reports_what_rndf_native_expects():
    reported, topology = native.reported_build(native.load_library())
    assert reported == native.expected_build()
    assert reported["max_width"] == 1024 and reported["sizeof rndf_net"] == ctypes.sizeof(native._Net)
    assert topology == KERNEL_TOPOLOGY


class _NetWithoutAmx(ctypes.Structure):  # rndf.native's struct rndf_net less its last field
    _fields_ = [f for f in native._Net._fields_ if f[0] != "amx"]


@needs_native
@pytest.mark.parametrize(("patch", "match"), [
    (("_MAX_WIDTH", 2048), "max_width: 1024 in the kernel, 2048 in rndf.native"),
    (("_MAX_LAYERS", 9), "max_layers: 8 in the kernel, 9 in rndf.native"),
    (("_ABI_VERSION", 9), "abi_version: 11 in the kernel, 9 in rndf.native"),
    (("_PAD", 32), "pad: 16 in the kernel, 32 in rndf.native"),
    (("KERNEL_TOPOLOGY", KERNEL_TOPOLOGY.replace("res2=+input,gelu", "res2=gelu")), "topology"),
    (("RNDF_PARTS", ("backbone", "res1", "res2", "fc_in", "mid", "tail")), "struct rndf_net holds the parts"),
], ids=["max-width", "max-layers", "abi", "pad", "topology", "parts"])
def test_a_kernel_compiled_for_another_layout_is_refused(monkeypatch, patch, match):
    library = native.load_library()
    native.check_build(library)  # as built: accepted
    monkeypatch.setattr(native, *patch)
    with pytest.raises(NativeUnavailable, match=match):
        native.check_build(library)


@needs_native
def test_a_kernel_whose_structs_differ_or_that_reports_nothing_is_refused(monkeypatch):
    library = native.load_library()
    monkeypatch.setitem(native._STRUCTS, "rndf_net", _NetWithoutAmx)
    with pytest.raises(NativeUnavailable, match=r"sizeof rndf_net: \d+ in the kernel, \d+ in rndf.native.*"
                                                r"rndf_net.amx: \d+ in the kernel, absent in rndf.native"):
        native.check_build(library)
    with pytest.raises(NativeUnavailable, match="does not report what it was compiled for"):
        native.check_build(types.SimpleNamespace())  # a build from before the report


@needs_native
def test_a_refused_kernel_leaves_the_fast_path_on_torch(monkeypatch):
    monkeypatch.setattr(native, "_library", None)
    monkeypatch.setattr(native, "_MAX_WIDTH", 2048)
    with pytest.raises(NativeUnavailable, match="compiled for another layout"):
        native.load_library()
    net = rndf(64, 2.0)
    fast = FastRNDF(net)
    assert fast.values_kernel == "torch"  # as without a compiler
    q, p = inputs(50)
    with torch.no_grad():
        torch.testing.assert_close(fast.distance(q, p), net(q, p), atol=1e-5, rtol=0)
    with pytest.raises(NativeUnavailable, match="max_width"):
        FastRNDF(net, native=True)


# --------------------------------------------------------------------------- one edit


@pytest.mark.parametrize("head_widths", [(40, 20, 10), (96, 48, 24, 12, 6)], ids=["narrower", "wider-deeper"])
@pytest.mark.parametrize("k", [32, 64])
def test_new_head_widths_are_one_edit_of_the_layout(monkeypatch, head_widths, k):
    """RNDF_HEAD_WIDTHS changed (the passed feature's size and the tail): the modules, the
    stacked heads, the kernel and its training gradients all follow, and agree."""
    monkeypatch.setattr(layout_module, "RNDF_HEAD_WIDTHS", head_widths)
    net = rndf(k, 2.0)
    lay = net.layout
    assert lay.passed_width == head_widths[0] and len(lay.tail) == len(head_widths)
    assert count_parameters(net) == lay.parameter_count()
    assert lay.parameter_count() != RNDFLayout(M, L, k, (64, 32, 16, 8)).parameter_count()
    q, p = inputs(97)
    with torch.no_grad():
        want = distance_and_jacobian(net, q, p, wrt_q=True, wrt_p=True)
    assert want.d.std() > 0.05  # outputs vary: the comparisons can fail
    paths = [False, True] if HAVE_NATIVE else [False]
    for use_native in paths:
        fast = FastRNDF(net, native=use_native)
        assert fast.values_kernel == ("native" if use_native else "torch")
        torch.testing.assert_close(fast.distance(q, p), want.d, atol=1e-5, rtol=0)
        got = fast.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
        torch.testing.assert_close(got.d, want.d, atol=1e-5, rtol=0)
        assert relative(got.dd_dq, want.dd_dq) < 1e-4 and relative(got.dd_dp, want.dd_dp) < 1e-4
    if HAVE_NATIVE:
        check_training_gradients(net.train(), q, p)


def check_training_gradients(net: RNDF, q: torch.Tensor, p: torch.Tensor) -> None:
    """rndf_training.native_step's RMSE gradients against autograd's in float64."""
    import copy

    from rndf_training.native_step import NativeLoss

    y = torch.rand(q.shape[0], net.n_links, generator=torch.Generator().manual_seed(2)) * 0.4 - 0.1
    net64 = copy.deepcopy(net).double()
    loss64 = torch.sqrt(torch.mean((net64(q.double(), p.double()) - y.double()) ** 2))
    want = torch.autograd.grad(loss64, list(net64.parameters()))
    loss = NativeLoss(net)(q, p, y)
    assert loss.item() == pytest.approx(loss64.item(), rel=1e-5)
    got = torch.cat([param.grad.double().flatten() for param in net.parameters()])
    expected = torch.cat([g.flatten() for g in want])
    assert ((got - expected).norm() / expected.norm()).item() <= 1e-5
    assert math.isfinite(loss.item())
