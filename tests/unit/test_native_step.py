"""rndf_training.native_step (the C kernel's training gradients) against autograd: the
RMSE loss and every parameter's gradient, for every block boundary, layout and thread
count, and a few optimiser steps that follow autograd's."""

from __future__ import annotations

import pytest
import torch
from kernel_builds import NARROWER_BUILDS
from random_rndf import L, M, inputs, rndf

import rndf.native as native
from rndf.native import NativeUnavailable

try:
    native.load_library()
    HAVE_NATIVE = True
except NativeUnavailable:
    HAVE_NATIVE = False
pytestmark = pytest.mark.skipif(not HAVE_NATIVE, reason="the native kernel cannot be built here")


def targets(n: int, n_links: int = L, seed: int = 2) -> torch.Tensor:
    return torch.rand(n, n_links, generator=torch.Generator().manual_seed(seed)) * 0.4 - 0.1


def autograd_loss(net, q, p, y, w=None):
    """The trainer's loss, in float64: RMSE over all samples and links (weighted by w (B, L)
    where given: sqrt(sum w e^2 / sum w)), and its gradients."""
    net64 = _copy(net).double()
    sq_err = (net64(q.double(), p.double()) - y.double()) ** 2
    loss = torch.sqrt(torch.mean(sq_err) if w is None else (w.double() * sq_err).sum() / w.double().sum())
    grads = torch.autograd.grad(loss, list(net64.parameters()))
    return loss.item(), dict(zip([name for name, _ in net64.named_parameters()], grads, strict=True))


def _copy(net):
    import copy

    return copy.deepcopy(net)


def check_gradients(net, want: dict) -> None:
    """All gradients together within 1e-5 of autograd's (norms over every parameter), and
    each tensor within 1e-3 of its own: a head whose output nearly equals its target gets
    a gradient from a cancelled difference d - y, which float32 rounds (autograd in float32
    is 1.3e-4 off on such a head's tail, alone in a batch of 1)."""
    names = [name for name, _ in net.named_parameters()]
    got = {name: param.grad.double() for name, param in net.named_parameters()}
    total = torch.cat([(got[n] - want[n]).flatten() for n in names]).norm()
    assert (total / torch.cat([want[n].flatten() for n in names]).norm()).item() <= 1e-5
    for n in names:
        assert ((got[n] - want[n]).norm() / want[n].norm().clamp_min(1e-30)).item() <= 1e-3, n


@pytest.mark.parametrize("k, n_joints, n_links, heads", [(64, M, L, None), (32, M, L, None),
                                                        (128, M, L, None),
                                                        (64, 16, 21, None), (24, 4, 5, (24, 16, 8)),
                                                        (24, 0, 1, (24, 16, 8))])
@pytest.mark.parametrize("n", [1, 31, 32, 33, 100])
def test_gradients_match_autograd(k, n_joints, n_links, heads, n):
    from rndf_training.native_step import NativeLoss

    net = rndf(k, 2.0, n_joints=n_joints, n_links=n_links, head_widths=heads).train()
    q, p = inputs(n, n_joints)
    y = targets(n, n_links)
    want_loss, want = autograd_loss(net, q, p, y)
    loss = NativeLoss(net)(q, p, y)
    assert loss.item() == pytest.approx(want_loss, rel=1e-5)
    check_gradients(net, want)


@pytest.mark.parametrize("build", list(NARROWER_BUILDS))
@pytest.mark.parametrize("n", [1, 30, 31, 61])  # block boundaries of 30 rows
def test_narrower_builds_give_autograds_gradients(build, n, kernel_build):
    """What CPUs without AVX-512 train with (AVX2: blocks of 30 rows)."""
    from rndf_training.native_step import NativeLoss

    net = rndf(64, 2.0).train()
    q, p = inputs(n)
    y = targets(n)
    w = torch.rand(n, L, generator=torch.Generator().manual_seed(5)) + 0.5
    want_loss, want = autograd_loss(net, q, p, y, w)
    loss = NativeLoss(net, threads=2, library=kernel_build(build))(q, p, y, w)
    assert loss.item() == pytest.approx(want_loss, rel=1e-5)
    check_gradients(net, want)


@pytest.mark.parametrize("n, threads", [(1, 1), (33, 1), (100, 1), (1000, 3)])
def test_weighted_gradients_match_autograd(n, threads):
    """--close-weight's loss: the kernel's cotangent w (d - y) and sum(w) scaling."""
    from rndf_training.native_step import NativeLoss
    from rndf_training.train import loss_weights

    net = rndf(64, 2.0).train()
    q, p = inputs(n)
    y = targets(n)  # -0.1 .. 0.3 m: close and far outputs both
    w = loss_weights(y, 4.0)
    assert set(w.unique().tolist()) <= {1.0, 4.0}
    want_loss, want = autograd_loss(net, q, p, y, w)
    loss = NativeLoss(net, threads=threads)(q, p, y, w)
    assert loss.item() == pytest.approx(want_loss, rel=1e-5)
    check_gradients(net, want)


def test_weights_equal_repeated_samples():
    """An integer weight on every output of a row is the row repeated that many times."""
    from rndf_training.native_step import NativeLoss

    net = rndf(32, 2.0).train()
    q, p = inputs(40)
    y = targets(40)
    repeats = torch.arange(40) % 3 + 1
    w = repeats[:, None].float().expand(-1, L).contiguous()
    weighted = NativeLoss(net)(q, p, y, w).item()
    weighted_grads = [param.grad.clone() for param in net.parameters()]
    repeated = NativeLoss(net)(q.repeat_interleave(repeats, 0), p.repeat_interleave(repeats, 0),
                               y.repeat_interleave(repeats, 0)).item()
    assert weighted == pytest.approx(repeated, rel=1e-5)
    for a, param in zip(weighted_grads, net.parameters(), strict=True):
        assert (a - param.grad).norm().item() <= 1e-5 * max(param.grad.norm().item(), 1e-12)


@pytest.mark.parametrize("threads", [2, 3, 8])
def test_threads_give_the_same_gradients(threads):
    from rndf_training.native_step import NativeLoss

    net = rndf(64, 2.0).train()
    q, p = inputs(1000)
    y = targets(1000)
    _, want = autograd_loss(net, q, p, y)
    NativeLoss(net, threads=threads)(q, p, y)
    check_gradients(net, want)


def test_training_steps_follow_autograd():
    """Adam on the kernel's gradients ends where Adam on autograd's does."""
    from rndf_training.native_step import NativeLoss

    nets = [rndf(32, 2.0, seed=3).train() for _ in range(2)]
    optimizers = [torch.optim.Adam(net.parameters(), lr=1e-3) for net in nets]
    native_loss = NativeLoss(nets[0])
    for step in range(20):
        q, p = inputs(256, seed=10 + step)
        y = targets(256, seed=30 + step)
        native_loss(q, p, y)
        optimizers[0].step()
        optimizers[1].zero_grad()
        torch.sqrt(torch.mean((nets[1](q, p) - y) ** 2)).backward()
        optimizers[1].step()
    for a, b in zip(nets[0].parameters(), nets[1].parameters(), strict=True):
        assert (a - b).abs().max().item() <= 1e-4 * max(1.0, b.abs().max().item())


def test_bad_batches_are_refused():
    from rndf_training.native_step import NativeLoss

    step = NativeLoss(rndf(32))
    q, p = inputs(10)
    with pytest.raises(ValueError, match="at least one sample"):
        step(q[:0], p[:0], targets(0))
    with pytest.raises(ValueError, match="y must be"):
        step(q, p, targets(9))
    with pytest.raises(ValueError, match="float32"):
        step(q.double(), p.double(), targets(10))
    with pytest.raises(ValueError, match="weights must be"):
        step(q, p, targets(10), torch.ones(9, L))
    with pytest.raises(ValueError, match="positive sum"):
        step(q, p, targets(10), torch.zeros(10, L))


def test_parameters_are_views_into_one_flat_tensor():
    """NativeLoss leaves the network's parameters and gradients views into ``flat`` and
    ``flat.grad``: the network computes what it did, an optimiser over ``parameters()``
    moves it as one over the network's parameters would, and a caller's
    ``zero_grad(set_to_none=True)`` does not unbind the gradients for the next step."""
    from rndf_training.native_step import NativeLoss

    net, reference = rndf(32, 2.0, seed=4).train(), rndf(32, 2.0, seed=4).train()
    q, p = inputs(64)
    y = targets(64)
    before = net(q, p).detach()
    step = NativeLoss(net)
    assert step.parameters()[0].numel() == sum(param.numel() for param in reference.parameters())
    assert torch.equal(net(q, p).detach(), before)
    for param in net.parameters():
        assert param.untyped_storage().data_ptr() == step.flat.untyped_storage().data_ptr()
    optimizers = [torch.optim.Adam(step.parameters(), lr=1e-3, fused=True),
                  torch.optim.Adam(reference.parameters(), lr=1e-3, fused=True)]
    for _ in range(5):
        optimizers[0].zero_grad(set_to_none=True)
        step(q, p, y)
        assert all(param.grad is not None for param in net.parameters())
        NativeLoss(reference)(q, p, y)  # a fresh flat each step: the gradients alone, per parameter
        for optimizer in optimizers:
            optimizer.step()
    for a, b in zip(net.parameters(), reference.parameters(), strict=True):
        assert (a - b).abs().max().item() <= 1e-6


def test_optimizer_states_convert_both_ways():
    """The flat optimiser's state, saved per parameter, is the state of an optimiser over
    the network's parameters (and back), so a run may resume with or without the kernel."""
    from rndf_training.native_step import NativeLoss

    net = rndf(32, 2.0).train()
    step = NativeLoss(net)
    optimizer = torch.optim.Adam(step.parameters(), lr=1e-3, fused=True)
    q, p = inputs(64)
    for _ in range(3):
        step(q, p, targets(64))
        optimizer.step()
    per_parameter = step.per_parameter_optimizer_state(optimizer.state_dict())
    names = [name for name, _ in net.named_parameters()]
    assert sorted(per_parameter["state"]) == list(range(len(names)))
    plain = torch.optim.Adam(net.parameters(), lr=1e-3, fused=True)
    plain.load_state_dict(per_parameter)  # what --native off resumes from
    for index, (name, param) in enumerate(net.named_parameters()):
        state = per_parameter["state"][index]
        assert state["exp_avg"].shape == param.shape, name
        assert state["step"].item() == 3
    step(q, p, targets(64))
    plain.step()  # each parameter counts its own steps (a shared step tensor would count 4 x n)
    assert {state["step"].item() for state in plain.state_dict()["state"].values()} == {4}
    optimizer.step()  # the moments of the same gradients, over one tensor (both step the network)
    back = step.flat_optimizer_state(plain.state_dict())
    for key in ("exp_avg", "exp_avg_sq"):  # fused Adam's vector and scalar paths round apart by an ulp
        torch.testing.assert_close(back["state"][0][key], optimizer.state_dict()["state"][0][key],
                                   rtol=1e-6, atol=1e-12)
    assert step.flat_optimizer_state(torch.optim.Adam(net.parameters()).state_dict())["state"] == {}
    with pytest.raises(ValueError, match="one group of"):
        step.flat_optimizer_state(optimizer.state_dict())
    uneven = step.per_parameter_optimizer_state(optimizer.state_dict())
    uneven["state"][1]["step"] = torch.tensor(7.0)
    with pytest.raises(ValueError, match="'step'"):
        step.flat_optimizer_state(uneven)


def test_a_flattened_network_saves_and_loads(tmp_path):
    """safetensors refuses tensors that overlap in memory; the views into flat do not."""
    from safetensors.torch import load_file, save_file

    from rndf_training.native_step import NativeLoss

    net = rndf(32, 2.0)
    NativeLoss(net)
    save_file({name: t.detach().contiguous() for name, t in net.state_dict().items()}, tmp_path / "n.st")
    loaded = load_file(tmp_path / "n.st")
    for name, t in net.state_dict().items():
        assert torch.equal(loaded[name], t), name
