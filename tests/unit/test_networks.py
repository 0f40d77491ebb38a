"""Unit tests for rndf.networks: sizes, shapes, errors, dtypes, Jacobians, feature passing."""

from __future__ import annotations

import ast
import dataclasses
import json
import pathlib

import pytest
import torch
import torch.nn.functional as F

import rndf.networks as networks
from rndf.networks import (
    RNDF,
    MultiHeadMLP,
    NetworkConfig,
    NeuralJSDF,
    build_network,
    count_parameters,
    distance_and_jacobian,
    encoding_size,
    position_encoding,
)

ARCHS = ("rndf", "multihead", "njsdf")


def make_inputs(batch: int, n_joints: int, dtype=torch.float32, seed: int = 0):
    """q: (B, m) in [-3, 3] rad, p: (B, 3) in [-1, 1] m."""
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(batch, n_joints, generator=g, dtype=dtype) * 2 - 1) * 3.0
    p = torch.rand(batch, 3, generator=g, dtype=dtype) * 2 - 1
    return q, p


def build(arch: str = "rndf", n_joints: int = 7, n_links: int = 8, k: int = 64, seed: int = 0):
    torch.manual_seed(seed)
    return build_network(NetworkConfig(arch, n_joints, n_links, k)).eval()


# --------------------------------------------------------------------------- sizes


@pytest.mark.parametrize(
    ("arch", "k", "expected"),
    [
        ("rndf", 64, 95_098),
        ("rndf", 128, 243_466),
        ("njsdf", 64, 199_658),
        ("multihead", 64, 166_122),
    ],
)
def test_iiwa_parameter_counts(arch, k, expected):
    net = build(arch, 7, 8, k)
    n = count_parameters(net)
    print(f"iiwa {arch} k={k}: {n:,} parameters")
    assert n == expected


def rndf_count(m: int, n_links: int, k: int) -> int:
    """RNDF parameters from the layer list in docs/design.md ("The networks"), counted independently."""
    e = encoding_size(m)

    def lin(a, b):
        return a * b + b

    backbone = lin(e, k) + lin(k, k // 2) + lin(k // 2, k // 4) + lin(k // 4, k // 2)
    backbone += lin(k // 2, k - e)
    head = lin(k, k // 2) + lin(k // 2, k) + lin(k, 64) + lin(64, 32) + lin(32, 16)
    head += lin(16, 8) + lin(8, 1)
    return backbone + n_links * head


@pytest.mark.parametrize(("m", "n_links", "k"), [(1, 1, 16), (4, 5, 32), (7, 8, 96), (16, 3, 64)])
def test_rndf_generic_count(m, n_links, k):
    assert count_parameters(build("rndf", m, n_links, k)) == rndf_count(m, n_links, k)


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize(("m", "n_links", "k"), [(1, 1, 16), (4, 5, 32), (16, 3, 64)])
def test_generic_shapes(arch, m, n_links, k):
    net = build(arch, m, n_links, k)
    q, p = make_inputs(5, m)
    d = net(q, p)
    assert d.shape == (5, n_links)
    assert d.dtype == torch.float32
    assert torch.isfinite(d).all()
    assert net.n_joints == m and net.n_links == n_links


@pytest.mark.parametrize("arch", ARCHS)
def test_empty_batch(arch):
    net = build(arch)
    q, p = make_inputs(0, 7)
    assert net(q, p).shape == (0, 8)
    res = distance_and_jacobian(net, q, p, wrt_p=True)
    assert res.d.shape == (0, 8) and res.dd_dq.shape == (0, 8, 7) and res.dd_dp.shape == (0, 8, 3)


def test_position_encoding_layout():
    q = torch.tensor([[0.1, -0.2]])
    p = torch.tensor([[0.3, 0.4, -0.5]])
    enc = position_encoding(q, p)  # (1, 15)
    x = torch.cat([q, p], dim=-1)  # (1, 5)
    assert enc.shape == (1, encoding_size(2)) == (1, 15)
    torch.testing.assert_close(enc, torch.cat([x, x.sin(), x.cos()], dim=-1))


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("q_shape", "p_shape", "match"),
    [
        ((4, 6), (4, 3), r"q must have shape \(B, 7\)"),
        ((7,), (4, 3), r"q must have shape \(B, 7\)"),
        ((4, 7, 1), (4, 3), r"q must have shape \(B, 7\)"),
        ((4, 7), (4, 2), r"p must have shape \(B, 3\)"),
        ((4, 7), (3,), r"p must have shape \(B, 3\)"),
        ((4, 7), (5, 3), "same batch size"),
    ],
)
@pytest.mark.parametrize("arch", ARCHS)
def test_forward_shape_errors(arch, q_shape, p_shape, match):
    net = build(arch)
    with pytest.raises(ValueError, match=match):
        net(torch.zeros(q_shape), torch.zeros(p_shape))
    with pytest.raises(ValueError, match=match):
        distance_and_jacobian(net, torch.zeros(q_shape), torch.zeros(p_shape))


def test_forward_type_errors():
    net = build()
    q, p = make_inputs(2, 7)
    with pytest.raises(ValueError, match=r"q must be a torch\.Tensor"):
        net(q.numpy(), p)
    with pytest.raises(ValueError, match="p must be a floating-point tensor"):
        net(q, p.to(torch.int64))
    with pytest.raises(ValueError, match="same dtype"):
        net(q, p.double())
    with pytest.raises(ValueError, match=r"network's parameters are torch\.float32"):
        net(q.double(), p.double())


# --------------------------------------------------------------------------- dtypes


@pytest.mark.parametrize("arch", ARCHS)
def test_float64(arch):
    net = build(arch)
    q, p = make_inputs(3, 7)
    d32 = net(q, p)
    net64 = net.double()
    d64 = net64(q.double(), p.double())
    assert d64.dtype == torch.float64
    torch.testing.assert_close(d64.float(), d32, atol=1e-5, rtol=1e-5)
    res = distance_and_jacobian(net64, q.double(), p.double(), wrt_p=True)
    assert res.dd_dq.dtype == res.dd_dp.dtype == torch.float64


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("arch", ARCHS)
def test_cuda(arch):
    net = build(arch)
    q, p = make_inputs(16, 7)
    d_cpu = net(q, p)
    net = net.cuda()
    res = distance_and_jacobian(net, q.cuda(), p.cuda(), wrt_p=True)
    assert res.d.device.type == "cuda" and res.dd_dq.device.type == "cuda"
    torch.testing.assert_close(res.d.cpu(), d_cpu, atol=1e-4, rtol=1e-4)


# --------------------------------------------------------------------------- Jacobians


def central_differences(net, q, p, h=1e-6):
    """dd/dq (B, L, m) and dd/dp (B, L, 3) by central differences, in one batched call."""
    x = torch.cat([q, p], dim=-1)  # (B, n), n = m + 3
    n_batch, n = x.shape
    steps = h * torch.eye(n, dtype=x.dtype)  # (n, n)
    xs = torch.cat([x[:, None, :] + steps, x[:, None, :] - steps], dim=1)  # (B, 2n, n)
    xs = xs.reshape(-1, n)  # (B * 2n, n)
    d = net(xs[:, : n - 3], xs[:, n - 3 :]).reshape(n_batch, 2, n, -1)  # (B, 2, n, L)
    jac = ((d[:, 0] - d[:, 1]) / (2 * h)).transpose(1, 2)  # (B, n, L) -> (B, L, n)
    return jac[..., : n - 3], jac[..., n - 3 :]


@pytest.mark.parametrize("arch", ARCHS)
@pytest.mark.parametrize(("m", "n_links", "k"), [(7, 8, 64), (3, 4, 32)])
def test_jacobian_matches_finite_differences(arch, m, n_links, k):
    net = build(arch, m, n_links, k).double()
    q, p = make_inputs(6, m, dtype=torch.float64, seed=1)
    res = distance_and_jacobian(net, q, p, wrt_q=True, wrt_p=True)
    fd_q, fd_p = central_differences(net, q, p)
    assert res.dd_dq.shape == (6, n_links, m) and res.dd_dp.shape == (6, n_links, 3)
    torch.testing.assert_close(res.d, net(q, p), atol=0, rtol=0)
    torch.testing.assert_close(res.dd_dq, fd_q, atol=1e-7, rtol=1e-6)
    torch.testing.assert_close(res.dd_dp, fd_p, atol=1e-7, rtol=1e-6)


@pytest.mark.parametrize("arch", ARCHS)
def test_jacobian_matches_autograd(arch):
    net = build(arch)
    q, p = make_inputs(32, 7, seed=2)
    qg, pg = q.clone().requires_grad_(True), p.clone().requires_grad_(True)
    d = net(qg, pg)
    rows = [
        torch.autograd.grad(d[:, link].sum(), (qg, pg), retain_graph=True)
        for link in range(d.shape[1])
    ]
    ref_q = torch.stack([r[0] for r in rows], dim=1)  # L x (B, m) -> (B, L, m)
    ref_p = torch.stack([r[1] for r in rows], dim=1)  # L x (B, 3) -> (B, L, 3)

    res = distance_and_jacobian(net, q, p, wrt_q=True, wrt_p=True)
    torch.testing.assert_close(res.d, d.detach())
    torch.testing.assert_close(res.dd_dq, ref_q, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(res.dd_dp, ref_p, atol=1e-6, rtol=1e-5)

    only_q = distance_and_jacobian(net, q, p)
    assert only_q.dd_dp is None
    torch.testing.assert_close(only_q.dd_dq, ref_q, atol=1e-6, rtol=1e-5)
    only_p = distance_and_jacobian(net, q, p, wrt_q=False, wrt_p=True)
    assert only_p.dd_dq is None
    torch.testing.assert_close(only_p.dd_dp, ref_p, atol=1e-6, rtol=1e-5)
    neither = distance_and_jacobian(net, q, p, wrt_q=False)
    assert neither.dd_dq is None and neither.dd_dp is None
    torch.testing.assert_close(neither.d, d.detach())


def test_jacobian_under_no_grad_and_inference_mode():
    net = build()
    q, p = make_inputs(8, 7, seed=3)
    ref = distance_and_jacobian(net, q, p, wrt_p=True)
    with torch.no_grad():
        res = distance_and_jacobian(net, q, p, wrt_p=True)
    assert not res.d.requires_grad and not res.dd_dq.requires_grad
    torch.testing.assert_close(res.dd_dq, ref.dd_dq)
    with torch.inference_mode():
        qi, pi = q.clone(), p.clone()  # inference tensors
        res = distance_and_jacobian(net, qi, pi, wrt_p=True)
        assert torch.is_inference_mode_enabled()
    torch.testing.assert_close(res.dd_dq, ref.dd_dq)
    torch.testing.assert_close(res.dd_dp, ref.dd_dp)
    assert not q.requires_grad and not p.requires_grad  # the caller's tensors are untouched


def test_jacobian_differentiable_in_grad_mode():
    """Under grad mode the Jacobian can feed a loss that trains the parameters."""
    net = build("rndf", 3, 4, 32)
    q, p = make_inputs(4, 3)
    res = distance_and_jacobian(net, q, p, wrt_p=True)
    (res.dd_dp.norm(dim=-1) - 1).square().mean().backward()  # eikonal-style loss
    grad = net.heads[0].fc_in.weight.grad
    assert grad is not None and grad.abs().sum() > 0


# --------------------------------------------------------------------------- feature passing


def reference_rndf(net: RNDF, q, p):
    """RNDF written out flat, from docs/design.md ("The networks"), with the passing as a running sum:
    h_k = sum_{j <= k} GELU(fc_in_j(res_j(f))), d_k = rest_k(h_k)."""
    enc = position_encoding(q, p)
    x = enc
    for layer in net.backbone.layers:
        x = F.gelu(layer(x))
    f = torch.cat([x, enc], dim=-1)  # (B, K)
    h = torch.zeros(q.shape[0], 64)
    out = []
    for head in net.heads:
        r = F.gelu(f + head.res.fc_2(F.gelu(head.res.fc_1(f))))
        h = h + F.gelu(head.fc_in(r))
        out.append(head.rest(h))
    return torch.cat(out, dim=-1)  # (B, L)


def test_rndf_matches_flat_reference():
    net = build()
    q, p = make_inputs(16, 7)
    torch.testing.assert_close(net(q, p), reference_rndf(net, q, p))


@pytest.mark.parametrize("k_head", [0, 3, 7])
def test_feature_passing_reaches_later_heads_only(k_head):
    net = build()
    q, p = make_inputs(16, 7)
    before = net(q, p)
    with torch.no_grad():
        net.heads[k_head].fc_in.weight.add_(0.1 * torch.randn_like(net.heads[k_head].fc_in.weight))
    after = net(q, p)
    changed = (after - before).abs().amax(dim=0) > 1e-6  # (L,)
    assert torch.equal(after[:, :k_head], before[:, :k_head])
    assert changed[k_head:].all()


def test_head_tail_reaches_its_own_link_only():
    """Layers after the tap point (fc_in) are not passed on."""
    net = build()
    q, p = make_inputs(16, 7)
    before = net(q, p)
    with torch.no_grad():
        net.heads[2].rest[0].weight.add_(0.1)
    after = net(q, p)
    changed = (after - before).abs().amax(dim=0) > 1e-6
    assert changed.tolist() == [i == 2 for i in range(8)]


def test_multihead_has_no_feature_passing():
    net = build("multihead")
    q, p = make_inputs(16, 7)
    before = net(q, p)
    with torch.no_grad():
        net.heads[3][0].weight.add_(0.1)
    after = net(q, p)
    changed = (after - before).abs().amax(dim=0) > 1e-6
    assert changed.tolist() == [i == 3 for i in range(8)]


# --------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "config",
    [
        NetworkConfig(),
        NetworkConfig("rndf", 4, 5, 32, 0.2),
        NetworkConfig("rndf", 4, 5, 24, 0.0, (24, 16, 8)),
        NetworkConfig("multihead"),
        NetworkConfig("njsdf", 16, 17),
    ],
)
def test_config_round_trip(config):
    data = json.loads(json.dumps(config.to_dict()))
    assert NetworkConfig.from_dict(data) == config
    assert build_network(config).config == config


def test_config_defaults_and_classes():
    assert NetworkConfig() == NetworkConfig("rndf", 7, 8, 64, 0.0)
    assert NetworkConfig.from_dict({"arch": "njsdf"}) == NetworkConfig("njsdf")
    assert isinstance(build_network(NetworkConfig("rndf")), RNDF)
    assert isinstance(build_network(NetworkConfig("multihead")), MultiHeadMLP)
    assert isinstance(build_network(NetworkConfig("njsdf")), NeuralJSDF)
    with pytest.raises(TypeError, match="NetworkConfig"):
        build_network({"arch": "rndf"})
    with pytest.raises(dataclasses.FrozenInstanceError):
        NetworkConfig().k = 128


def test_head_widths_are_recorded_and_checked():
    narrow = NetworkConfig("rndf", 4, 5, 24, head_widths=[24, 16, 8])  # a JSON list
    assert narrow.head_widths == (24, 16, 8) and narrow.to_dict()["head_widths"] == [24, 16, 8]
    assert narrow.describe() == "rndf K=24 (heads 24-16-8)" and NetworkConfig().describe() == "rndf K=64"
    network = build_network(narrow)
    assert network.layout.passed_width == 24 and [d.n_out for d in network.layout.tail] == [16, 8, 1]
    assert count_parameters(network) == network.layout.parameter_count() < count_parameters(
        build_network(NetworkConfig("rndf", 4, 5, 24)))
    # a checkpoint's config from before the field: the paper's heads
    old = {"arch": "rndf", "n_joints": 7, "n_links": 8, "k": 64, "dropout": 0.0}
    assert NetworkConfig.from_dict(old).head_widths == (64, 32, 16, 8)
    for bad in ([64], [64, 0], "64,32", [64, 32.0]):
        with pytest.raises(ValueError, match="head_widths"):
            NetworkConfig(head_widths=bad)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"arch": "rndf", "width": 3}, r"unknown network config key\(s\) \['width'\]"),
        ({"arch": "transformer"}, "arch must be one of"),
        ({"n_joints": -1}, "n_joints must be an int >= 0"),
        ({"n_links": True}, "n_links must be an int >= 1"),
        ({"n_links": 0}, "n_links must be an int >= 1"),
        ({"k": "64"}, "k must be an int >= 1"),
        ({"k": 64.0}, "k must be an int >= 1"),
        ({"k": 62}, "multiple of 4"),
        ({"k": 28}, "must exceed the position encoding size"),
        ({"dropout": 1.0}, r"dropout must be in \[0, 1\)"),
        ({"dropout": "0.1"}, "dropout must be a float"),
        ({"arch": "multihead", "n_joints": 19}, "fixed width 64"),
        ([("arch", "rndf")], "must be a mapping"),
    ],
)
def test_config_rejects(data, match):
    with pytest.raises(ValueError, match=match):
        NetworkConfig.from_dict(data)


def test_direct_constructor_validates():
    with pytest.raises(ValueError, match="must exceed"):
        RNDF(n_joints=7, n_links=8, k=28)


# --------------------------------------------------------------------------- determinism, dropout


@pytest.mark.parametrize("arch", ARCHS)
def test_determinism(arch):
    a, b, c = build(arch, seed=5), build(arch, seed=5), build(arch, seed=6)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert sa.keys() == sb.keys()
    assert all(torch.equal(sa[key], sb[key]) for key in sa)
    assert not all(torch.equal(sa[key], sc[key]) for key in sa)
    q, p = make_inputs(4, 7)
    assert torch.equal(a(q, p), b(q, p))


def test_dropout_only_in_train_mode():
    torch.manual_seed(0)
    net = build_network(NetworkConfig(dropout=0.2))
    q, p = make_inputs(64, 7)
    net.train()
    assert not torch.equal(net(q, p), net(q, p))
    res = distance_and_jacobian(net, q, p)  # still runs: one forward, then L reverse passes
    assert res.dd_dq.shape == (64, 8, 7)
    net.eval()
    assert torch.equal(net(q, p), net(q, p))
    assert isinstance(build().backbone.dropout, torch.nn.Identity)  # dropout=0: no random op


# --------------------------------------------------------------------------- layering


def test_networks_module_imports_no_grpc():
    tree = ast.parse(pathlib.Path(networks.__file__).read_text())
    names = [a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names]
    names += [node.module or "" for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)]
    assert not [n for n in names if n.split(".")[0] in {"grpc", "rndf_server", "rndf_client"}]
