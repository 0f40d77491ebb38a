"""rndf.fast against the eager networks (the reference): values within 1e-5 m, Jacobians
within 1e-4 of their norm, float64 tight, every batch size and chunk boundary; CUDA when
present."""

from __future__ import annotations

import pytest
import torch
from random_rndf import L, M, inputs, relative, rndf

from rndf.fast import EagerEvaluator, FastRNDF, default_fast_chunks, fast_evaluator
from rndf.networks import RNDF, NetworkConfig, build_network, distance_and_jacobian

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


def reference(net: RNDF, q: torch.Tensor, p: torch.Tensor):
    with torch.no_grad():
        return distance_and_jacobian(net, q, p, wrt_q=True, wrt_p=True)


# native=None: values by the C kernel where it builds (rndf.native); False: the torch path
both_value_paths = pytest.mark.parametrize("native", [None, False], ids=["native", "torch"])


@both_value_paths
@pytest.mark.parametrize("k, gain", [(32, 1.0), (64, 2.0), (128, 1.5)])
def test_values_and_jacobians_match_the_eager_model(k, gain, native):
    net = rndf(k, gain)
    fast = FastRNDF(net, native=native)
    q, p = inputs(300)
    want = reference(net, q, p)
    assert want.d.std() > (0.05 if gain > 1 else 0.0)  # the trained-like weights give varied outputs
    torch.testing.assert_close(fast.distance(q, p), want.d, atol=1e-5, rtol=0)
    got = fast.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    torch.testing.assert_close(got.d, want.d, atol=1e-5, rtol=0)
    assert relative(got.dd_dq, want.dd_dq) < 1e-4
    assert relative(got.dd_dp, want.dd_dp) < 1e-4
    assert got.dd_dq.shape == (300, L, M) and got.dd_dp.shape == (300, L, 3)


def test_float64_is_tight():
    net = rndf(64, 2.0, dtype=torch.float64)
    fast = FastRNDF(net)
    assert fast.dtype == torch.float64
    q, p = inputs(64, dtype=torch.float64)
    want = reference(net, q, p)
    torch.testing.assert_close(fast.distance(q, p), want.d, atol=1e-12, rtol=0)
    got = fast.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    assert relative(got.dd_dq, want.dd_dq) < 1e-11
    assert relative(got.dd_dp, want.dd_dp) < 1e-11


@both_value_paths
@pytest.mark.parametrize("n", [0, 1, 2, 15, 16, 17, 48, 53])
def test_every_batch_size_and_chunk_boundary(n, native):
    net = rndf(32, 2.0)
    fast = FastRNDF(net, chunk_samples=16, jacobian_chunk_samples=8, native=native)
    q, p = inputs(n)
    d = fast.distance(q, p)
    assert d.shape == (n, L) and d.dtype == torch.float32
    got = fast.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    assert got.dd_dq.shape == (n, L, M) and got.dd_dp.shape == (n, L, 3)
    if n:
        want = reference(net, q, p)
        torch.testing.assert_close(d, want.d, atol=1e-5, rtol=0)
        torch.testing.assert_close(got.d, want.d, atol=1e-5, rtol=0)
        assert relative(got.dd_dq, want.dd_dq) < 1e-4 and relative(got.dd_dp, want.dd_dp) < 1e-4


def test_only_the_derivatives_asked_for():
    net = rndf(32, 2.0)
    fast = FastRNDF(net)
    q, p = inputs(10)
    want = reference(net, q, p)
    only_q = fast.distance_and_jacobian(q, p)  # default: dd/dq only
    assert only_q.dd_dp is None and relative(only_q.dd_dq, want.dd_dq) < 1e-4
    only_p = fast.distance_and_jacobian(q, p, wrt_q=False, wrt_p=True)
    assert only_p.dd_dq is None and relative(only_p.dd_dp, want.dd_dp) < 1e-4
    neither = fast.distance_and_jacobian(q, p, wrt_q=False, wrt_p=False)
    assert neither.dd_dq is None and neither.dd_dp is None
    torch.testing.assert_close(neither.d, want.d, atol=1e-5, rtol=0)
    torch.testing.assert_close(fast(q, p), want.d, atol=1e-5, rtol=0)


def test_other_robot_sizes():
    net = rndf(24, 2.0, n_joints=4, n_links=3)  # k must exceed 3 * (4 + 3) = 21
    fast = FastRNDF(net, chunk_samples=5, jacobian_chunk_samples=3)
    q, p = inputs(11, n_joints=4)
    want = reference(net, q, p)
    got = fast.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    torch.testing.assert_close(got.d, want.d, atol=1e-5, rtol=0)
    assert got.dd_dq.shape == (11, 3, 4)
    assert relative(got.dd_dq, want.dd_dq) < 1e-4 and relative(got.dd_dp, want.dd_dp) < 1e-4


def test_dropout_is_ignored_and_weights_are_a_snapshot():
    torch.manual_seed(0)
    net = build_network(NetworkConfig("rndf", M, L, k=32, dropout=0.2)).eval()
    fast = FastRNDF(net)
    q, p = inputs(20)
    with torch.no_grad():
        want = net(q, p)
        torch.testing.assert_close(fast.distance(q, p), want, atol=1e-5, rtol=0)
        for parameter in net.parameters():
            parameter.add_(1.0)
    torch.testing.assert_close(fast.distance(q, p), want, atol=1e-5, rtol=0)  # built before the change


def test_inputs_are_checked():
    fast = FastRNDF(rndf(32))
    q, p = inputs(4)
    with pytest.raises(ValueError, match=r"q must have shape \(B, 7\)"):
        fast.distance(q[:, :6], p)
    with pytest.raises(ValueError, match="same batch size"):
        fast.distance_and_jacobian(q, p[:3])
    with pytest.raises(ValueError, match="but the evaluator is"):
        fast.distance(q.double(), p.double())
    with pytest.raises(TypeError, match="needs an RNDF"):
        FastRNDF(build_network(NetworkConfig("multihead", M, L)))


@pytest.mark.parametrize("arch", ["multihead", "njsdf"])
def test_baselines_fall_back_to_the_eager_network(arch):
    torch.manual_seed(0)
    net = build_network(NetworkConfig(arch, M, L)).eval()
    evaluator = fast_evaluator(net, chunk_samples=7, jacobian_chunk_samples=5)
    assert isinstance(evaluator, EagerEvaluator)
    q, p = inputs(19)
    want = reference(net, q, p)
    torch.testing.assert_close(evaluator.distance(q, p), want.d)
    got = evaluator.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    torch.testing.assert_close(got.dd_dq, want.dd_dq)
    torch.testing.assert_close(got.dd_dp, want.dd_dp)
    assert evaluator.distance(q[:0], p[:0]).shape == (0, L)
    assert isinstance(fast_evaluator(rndf(32)), FastRNDF)


def test_default_chunks():
    cpu_values, cpu_jacobian = default_fast_chunks("cpu", threads=1, k=32)
    gpu_values, gpu_jacobian = default_fast_chunks("cuda")
    assert 0 < cpu_values < gpu_values and 0 < cpu_jacobian < gpu_jacobian
    assert default_fast_chunks("cpu", threads=2, k=32) == (2 * cpu_values, 2 * cpu_jacobian)
    assert default_fast_chunks("cpu", threads=1, k=128)[1] < default_fast_chunks("cpu", threads=1, k=64)[1]
    inline = FastRNDF(rndf(32), workers=1)  # one chunk at a time, shared by torch's threads
    assert (inline.chunk_samples, inline.jacobian_chunk_samples) == default_fast_chunks("cpu", k=32)
    pooled = FastRNDF(rndf(32), workers=2)  # one worker thread per chunk
    assert (pooled.chunk_samples, pooled.jacobian_chunk_samples) == (cpu_values, cpu_jacobian)
    fixed = FastRNDF(rndf(32), chunk_samples=100, jacobian_chunk_samples=10)
    assert (fixed.chunk_samples, fixed.jacobian_chunk_samples) == (100, 10)
    assert FastRNDF(rndf(32)).workers == torch.get_num_threads()
    with pytest.raises(ValueError, match="workers"):
        FastRNDF(rndf(32), workers=-1)


@both_value_paths
@pytest.mark.parametrize("workers", [1, 2, 3])
@pytest.mark.parametrize("n", [0, 1, 100, 129, 300, 1000])
def test_workers_give_the_same_answers(workers, n, native):
    threads = torch.get_num_threads()
    net = rndf(32, 2.0)
    fast = FastRNDF(net, workers=workers, chunk_samples=200, jacobian_chunk_samples=150, native=native)
    assert torch.get_num_threads() == threads  # the pool leaves the caller's setting alone
    q, p = inputs(n)
    inline = FastRNDF(net, workers=1, chunk_samples=n + 1, jacobian_chunk_samples=n + 1, native=native)
    # the C kernel's rows do not depend on their neighbours; torch's products round by the
    # batch's shape (MKL on an AVX2 EPYC: 1.4e-6 between chunks of 129 and 200 rows)
    atol = 1e-6 if native is None else 3e-6
    torch.testing.assert_close(fast.distance(q, p), inline.distance(q, p), atol=atol, rtol=0)
    got, want = (e.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True) for e in (fast, inline))
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, atol=atol, rtol=0)
    if workers > 1 and n >= 2 * 128:
        assert len(fast._ranges(n, fast.chunk_samples)) >= 2  # the batch is spread over workers


def test_worker_errors_reach_the_caller(monkeypatch):
    fast = FastRNDF(rndf(32), workers=2, native=False)

    def broken(q, p):
        raise RuntimeError("boom")

    monkeypatch.setattr(fast, "_values", broken)
    q, p = inputs(1000)
    with pytest.raises(RuntimeError, match="boom"):
        fast.distance(q, p)


@cuda
def test_cuda_matches_the_eager_model_on_cpu():
    net = rndf(64, 2.0)
    q, p = inputs(5000)
    want = reference(net, q, p)
    fast = FastRNDF(net.to("cuda"))
    assert fast.device.type == "cuda"
    qc, pc = q.cuda(), p.cuda()
    torch.testing.assert_close(fast.distance(qc, pc).cpu(), want.d, atol=1e-5, rtol=0)
    got = fast.distance_and_jacobian(qc, pc, wrt_q=True, wrt_p=True)
    torch.testing.assert_close(got.d.cpu(), want.d, atol=1e-5, rtol=0)
    assert relative(got.dd_dq.cpu(), want.dd_dq) < 1e-4 and relative(got.dd_dp.cpu(), want.dd_dp) < 1e-4
