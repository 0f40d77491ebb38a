"""rndf.native (the C kernel for RNDF values) against the eager network: within 1e-5 m for
every block boundary, K, joint count and input layout; the build's failure modes; and
FastRNDF's use of it."""

from __future__ import annotations

import pytest
import torch
from kernel_builds import NARROWER_BUILDS
from random_rndf import L, M, inputs, relative, rndf

import rndf.native as native
from rndf.fast import FastRNDF
from rndf.native import NativeForward, NativeUnavailable
from rndf.networks import MultiHeadMLP

try:
    native.load_library()
    HAVE_NATIVE = True
except NativeUnavailable:  # no C compiler here: the torch path is what runs
    HAVE_NATIVE = False
needs_native = pytest.mark.skipif(not HAVE_NATIVE, reason="the native kernel cannot be built here")
HAVE_AMX = HAVE_NATIVE and native._amx_available(native.load_library())
needs_amx = pytest.mark.skipif(not HAVE_AMX, reason="no AMX-BF16 here (or the kernel is not built for it)")


def eager(net, q, p):
    with torch.no_grad():
        return net(q, p)


def error(got: torch.Tensor, want: torch.Tensor) -> float:
    """max |got - want| in m, relative where |want| > 1 m: random networks reach tens of
    metres, where float32 itself rounds at 1e-6 .. 1e-5 (trained ones: below 2 m)."""
    return ((got - want).abs() / want.abs().clamp_min(1.0)).max().item() if got.numel() else 0.0


@needs_native
@pytest.mark.parametrize("k, gain", [(64, 2.0), (128, 1.5), (96, 2.0)])
@pytest.mark.parametrize("n", [1, 7, 63, 64, 65, 200, 1000])
def test_values_match_the_eager_network(k, gain, n):
    net = rndf(k, gain)
    q, p = inputs(n)
    want = eager(net, q, p)
    got = NativeForward(net)(q, p)
    assert got.shape == (n, L)
    assert want.abs().max() > 0.05  # the network is not near-constant: the check can fail
    assert error(got, want) <= 1e-5


@needs_native
@pytest.mark.parametrize("model", ["iiwa-rndf-k64", "iiwa-rndf-k128"])
def test_bundled_models_within_1e_5_m(model):
    import importlib.resources

    from rndf.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(str(importlib.resources.files("rndf") / "models" / f"{model}.safetensors"))
    assert checkpoint.domain is not None  # the server answers beyond it by rndf.domain's bound
    q, p = served_inputs(checkpoint, 4000)
    net = checkpoint.network
    assert (NativeForward(net)(q, p) - eager(net, q, p)).abs().max().item() <= 1e-5


def served_inputs(checkpoint, n: int):
    """q within the checkpoint's joint limits, p within its trained box (rndf.domain): the
    inputs the network answers when served. Beyond them a trained network's outputs grow
    without bound (K=64 2.0.0: tens of metres), and float32 rounding with them."""
    lower, upper = torch.tensor(checkpoint.robot.joint_limits, dtype=torch.float32).T
    box_lower, box_upper = torch.tensor(checkpoint.domain.lower), torch.tensor(checkpoint.domain.upper)
    u, v = inputs(n)  # +-3 rad, +-1 m
    return lower + (u / 6 + 0.5) * (upper - lower), box_lower + (v / 2 + 0.5) * (box_upper - box_lower)


BUILDS = ["native", *NARROWER_BUILDS]


@needs_native
@pytest.mark.parametrize("build", list(NARROWER_BUILDS))
@pytest.mark.parametrize("model", ["iiwa-rndf-k64", "iiwa-rndf-k128"])
def test_narrower_vector_builds_within_bounds(build, model, kernel_build):
    import importlib.resources

    from rndf.checkpoint import load_checkpoint
    from rndf.networks import distance_and_jacobian

    checkpoint = load_checkpoint(str(importlib.resources.files("rndf") / "models" / f"{model}.safetensors"))
    net = checkpoint.network
    q, p = served_inputs(checkpoint, 500)
    library = kernel_build(build)
    assert library.rndf_vector_width() == NARROWER_BUILDS[build][1]
    kernel = NativeForward(net, library=library)
    assert (kernel(q, p) - eager(net, q, p)).abs().max().item() <= 1e-5
    d, dd_dq = torch.empty(500, L), torch.empty(500, L, M)
    kernel.jacobian(q, p, d, dd_dq, None)
    want = distance_and_jacobian(net, q, p)
    assert relative(dd_dq, want.dd_dq) <= 1e-4


@needs_native
@pytest.mark.parametrize("build", BUILDS)
def test_gelu_is_as_exact_as_torchs(build, kernel_build):
    import ctypes

    library = kernel_build(build)
    x = torch.cat([torch.linspace(-30, 30, 160_000),
                   torch.tensor([-1e30, -1e10, -0.0, 0.0, 1e-30, -1e-30, 1e10, 1e30] * 2)])
    y, y_d, dy = torch.empty_like(x), torch.empty_like(x), torch.empty_like(x)
    library.rndf_gelu(*(ctypes.c_void_p(t.data_ptr()) for t in (x, y, y_d, dy)), ctypes.c_long(x.numel()))
    x64 = x.double().requires_grad_()
    exact = torch.nn.functional.gelu(x64)
    (exact_d,) = torch.autograd.grad(exact.sum(), x64)
    exact = exact.detach()
    # torch's own float32 GELU: 1.0e-6 from exact on an AVX-512 Xeon (at x = 2.98), 3.7e-7 on
    # an AVX2 EPYC; the bounds are the Xeon's, where they were set
    torchs = 1.0e-6
    tables = library.rndf_vector_width() == 16  # AVX-512 builds: GELU from polynomial tables
    for ours in (y, y_d):  # values path, derivatives' path
        error = (ours.double() - exact).abs().max().item()  # absolute: what the next layer sees
        # the tables: 2.4e-7; the formulas: 8.3e-7 with FMAs (AVX2), 1.03e-6 at x = 5.25
        # where the build multiplies and adds unfused (-mno-avx512f on the Xeon: one more rounding)
        assert error <= (0.3 * torchs if tables else 1.1 * torchs)
        assert ours[-16:].tolist() == pytest.approx(exact[-16:].tolist(), rel=1e-6, abs=1e-30)
    assert (y - y_d).abs().max().item() <= 1e-6
    assert (dy.double() - exact_d).abs().max().item() <= 1e-6


@needs_native
@pytest.mark.parametrize("build", BUILDS)
def test_encoding_sin_cos_within_two_ulps(build, kernel_build):
    import ctypes

    library = kernel_build(build)
    rows, m = 1001, 7  # a block's rows: the last vector of x values is part-filled
    x = torch.cat([torch.linspace(-8200, 8200, rows * (m + 3) - 12),
                   torch.tensor([0.0, -0.0, 1e-30, 8192.0, -8192.5, 1e5, -3e7, 1e30,
                                 float("inf"), float("-inf"), float("nan"), 3.1415927])])
    x = x[torch.randperm(x.numel(), generator=torch.Generator().manual_seed(0))].reshape(rows, m + 3)
    q, p = x[:, :m].contiguous(), x[:, m:].contiguous()
    enc = torch.empty(rows, 3 * (m + 3))
    library.rndf_encode(*(ctypes.c_void_p(t.data_ptr()) for t in (q, p)), ctypes.c_int(m), ctypes.c_int(rows),
                        ctypes.c_void_p(enc.data_ptr()))
    want = torch.cat([x, torch.sin(x.double()), torch.cos(x.double())], 1)  # exact, rounded once
    got = enc.double()
    assert torch.equal(got[:, : m + 3].nan_to_num(7.0), want[:, : m + 3].nan_to_num(7.0))
    finite = x.isfinite().repeat(1, 2)
    assert got[:, m + 3:][~finite].isnan().all()  # sin and cos of inf and nan
    # 8e-8 here with the AVX-512 reduction and polynomials (torch's float32 sin, cos: 3.5e-8)
    assert (got[:, m + 3:] - want[:, m + 3:]).abs()[finite].max().item() <= 1.2e-7  # 2 ulps of 1


@needs_native
def test_other_robots_and_layouts():
    net = rndf(64, 2.0, n_joints=16, n_links=21)  # an Allegro-sized network
    q, p = inputs(150, 16)
    assert error(NativeForward(net)(q, p), eager(net, q, p)) <= 1e-5
    # non-contiguous inputs and a preallocated output
    q2, p2 = inputs(100)
    net8 = rndf(64, 2.0)
    q_strided = torch.cat([q2, q2], 1)[:, ::2]
    assert not q_strided.is_contiguous()
    out = torch.full((100, L), float("nan"))
    NativeForward(net8)(q_strided, p2, out)
    assert error(out, eager(net8, q_strided, p2)) <= 1e-5


@needs_native
def test_wrong_inputs_and_outputs_are_refused_not_read():
    kernel = NativeForward(rndf(64, 2.0))
    q, p = inputs(10)
    with pytest.raises(ValueError, match="float32"):
        kernel(q.double(), p.double())
    with pytest.raises(ValueError, match="q must have shape"):
        kernel(q[:, :6], p)
    with pytest.raises(ValueError, match="out must be"):
        kernel(q, p, torch.empty(10, L + 1))
    with pytest.raises(ValueError, match="dd_dq must be"):
        kernel.jacobian(q, p, torch.empty(10, L), torch.empty(10, L, M)[:, :, ::2], None)


@needs_native
@pytest.mark.parametrize("n", [1, 65, 300])
def test_one_configuration_broadcast_to_every_row_is_read_without_a_copy(n):
    """A cloud's rows (q[b].expand(N, -1), row stride 0) go to the kernel as they are and
    give the bits of the copied rows; other layouts are copied first."""
    from rndf.native import kernel_rows

    kernel = NativeForward(rndf(64, 2.0))
    q, p = inputs(n)
    one = q[:1].expand(n, -1)
    assert kernel_rows(one).data_ptr() == one.data_ptr() and kernel_rows(q) is q
    strided = torch.stack([q, q], 2)[:, :, 0]  # q with column stride 2: copied
    assert kernel_rows(strided).is_contiguous()
    rows = one.contiguous()
    assert torch.equal(kernel(one, p, threads=2), kernel(rows, p))
    assert torch.equal(kernel(strided, p), kernel(q, p))
    got = [torch.empty(n, L), torch.empty(n, L, M), torch.empty(n, L, 3)]
    want = [torch.empty(n, L), torch.empty(n, L, M), torch.empty(n, L, 3)]
    kernel.jacobian(one, p, *got, threads=2)
    kernel.jacobian(rows, p, *want)
    assert all(torch.equal(g, w) for g, w in zip(got, want, strict=True))
    fast = FastRNDF(rndf(64, 2.0))
    assert torch.equal(fast.distance(one, p), fast.distance(rows, p))


@needs_amx
@pytest.mark.parametrize("k, gain", [(64, 2.0), (128, 1.5), (96, 2.0)])
@pytest.mark.parametrize("n", [1, 15, 16, 17, 64, 65, 1000])
def test_amx_values_match_the_float32_path_and_the_eager_network(k, gain, n, monkeypatch):
    """bf16 x 6 values on the tile unit (every tile boundary: 16-row tiles, 64-row
    blocks): within 1e-5 of the eager network, and of the FMA path; RNDF_AMX=0 and
    amx=False keep to float32."""
    net = rndf(k, gain)
    q, p = inputs(n)
    with_amx = NativeForward(net)
    assert with_amx.amx and with_amx._amx_parts
    assert not NativeForward(net, amx=False).amx
    monkeypatch.setenv("RNDF_AMX", "0")
    fma = NativeForward(net)
    assert not fma.amx
    got, want = with_amx(q, p, threads=2), eager(net, q, p)
    assert error(got, want) <= 1e-5 and error(got, fma(q, p)) <= 1e-5
    assert torch.equal(with_amx(q, p, threads=1), got)  # rows do not depend on their neighbours
    q2, p2 = inputs(3 * n + 5)
    assert torch.equal(with_amx(q2, p2)[:n], with_amx(q2[:n], p2[:n]))


@needs_amx
def test_amx_parts_follow_refreshed_weights():
    net, other = rndf(64, 2.0), rndf(64, 1.0)
    kernel = NativeForward(net)
    q, p = inputs(50)
    kernel.refresh(other)
    assert error(kernel(q, p), eager(other, q, p)) <= 1e-5


@needs_native
def test_empty_batch():
    assert NativeForward(rndf(64, 2.0))(*inputs(0)).shape == (0, L)
    jac = FastRNDF(rndf(64, 2.0)).distance_and_jacobian(*inputs(0), wrt_q=True, wrt_p=True)
    assert jac.d.shape == (0, L) and jac.dd_dq.shape == (0, L, M) and jac.dd_dp.shape == (0, L, 3)


@needs_native
@pytest.mark.parametrize("k, gain, n_joints, n_links, heads", [
    (64, 2.0, M, L, None), (128, 1.5, M, L, None), (96, 2.0, M, L, None), (64, 2.0, 16, 21, None),
    (24, 2.0, 4, 3, None),
    # a finger, the palm: with the paper's heads, and with the shipped chains' narrow ones
    (64, 2.0, 4, 5, None), (64, 2.0, 0, 1, None), (24, 2.0, 4, 5, (24, 16, 8)), (24, 2.0, 0, 1, (24, 16, 8)),
    (24, 2.0, 4, 5, (16, 16))])
@pytest.mark.parametrize("n", [1, 31, 32, 33, 100])
@pytest.mark.parametrize("amx", [False, pytest.param(True, marks=needs_amx)])  # float32 FMAs, bf16 x 6 tiles
def test_jacobians_match_autograd(k, gain, n_joints, n_links, heads, n, amx):
    from rndf.networks import distance_and_jacobian

    net = rndf(k, gain, n_joints=n_joints, n_links=n_links, head_widths=heads)
    q, p = inputs(n, n_joints)
    with torch.no_grad():
        want = distance_and_jacobian(net, q, p, wrt_q=True, wrt_p=True)
    kernel = NativeForward(net, amx=amx)
    assert kernel.amx == amx and (not amx or any(name == "wtb" for *_, name in kernel._amx_parts))
    d, dq, dp = torch.empty(n, n_links), torch.empty(n, n_links, n_joints), torch.empty(n, n_links, 3)
    kernel.jacobian(q, p, d, dq, dp, threads=2)
    assert error(d, want.d) <= 1e-5
    assert relative(dq, want.dd_dq) <= 1e-4 and relative(dp, want.dd_dp) <= 1e-4
    only_q = torch.full_like(dq, float("nan"))
    kernel.jacobian(q, p, d, only_q, None)  # either derivative may be left out
    assert torch.equal(only_q, dq)


@needs_native
def test_bundled_model_jacobian():
    import importlib.resources

    from rndf.checkpoint import load_checkpoint
    from rndf.networks import distance_and_jacobian

    path = importlib.resources.files("rndf") / "models" / "iiwa-rndf-k64.safetensors"
    checkpoint = load_checkpoint(str(path))
    net = checkpoint.network
    q, p = served_inputs(checkpoint, 2000)
    with torch.no_grad():
        want = distance_and_jacobian(net, q, p, wrt_q=True, wrt_p=True)
    got = FastRNDF(net, native=True).distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    assert (got.d - want.d).abs().max().item() <= 1e-5
    assert relative(got.dd_dq, want.dd_dq) <= 1e-4 and relative(got.dd_dp, want.dd_dp) <= 1e-4


@needs_native
def test_fast_rndf_uses_the_kernel_for_values_and_jacobians():
    net = rndf(64, 2.0)
    q, p = inputs(777)
    fast = FastRNDF(net, workers=2)
    assert fast.values_kernel == "native"
    assert error(fast.distance(q, p), eager(net, q, p)) <= 1e-5
    torch_path = FastRNDF(net, workers=2, native=False)
    assert torch_path.values_kernel == "torch"
    assert error(fast.distance(q, p), torch_path.distance(q, p)) <= 1e-5
    jac = fast.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    want = torch_path.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    assert error(jac.d, eager(net, q, p)) <= 1e-5
    assert relative(jac.dd_dq, want.dd_dq) <= 1e-4 and relative(jac.dd_dp, want.dd_dp) <= 1e-4
    with torch.inference_mode():  # the workers take the caller's inference mode
        assert fast.distance(q, p).shape == (777, L)


def test_float64_and_other_networks_stay_on_torch():
    net = rndf(64, 2.0).double()
    assert FastRNDF(net).values_kernel == "torch"
    with pytest.raises(NativeUnavailable, match="float32"):
        FastRNDF(net, native=True)
    with pytest.raises(NativeUnavailable, match="RNDF"):
        NativeForward(MultiHeadMLP(M, L))


def test_turned_off_and_missing_compiler_say_why(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "_library", None)
    monkeypatch.setenv("RNDF_NATIVE", "0")
    with pytest.raises(NativeUnavailable, match="RNDF_NATIVE=0"):
        native.load_library()
    assert FastRNDF(rndf(64, 2.0)).values_kernel == "torch"  # falls back without a word
    monkeypatch.delenv("RNDF_NATIVE")
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    with pytest.raises(NativeUnavailable, match="no C compiler"):
        native.load_library()


@needs_native
def test_a_failing_compiler_leaves_no_half_built_file(monkeypatch, tmp_path):
    fake_cc = tmp_path / "cc"
    fake_cc.write_text('#!/bin/sh\n[ "$1" = --version ] && echo fake 1.0 && exit 0\n'
                       "echo broken >&2\nexit 1\n")
    fake_cc.chmod(0o755)
    monkeypatch.setattr(native, "_library", None)
    monkeypatch.setenv("CC", str(fake_cc))
    monkeypatch.setenv("RNDF_NATIVE_CACHE", str(tmp_path / "cache"))
    with pytest.raises(NativeUnavailable, match="broken"):
        native.load_library()
    assert list((tmp_path / "cache").iterdir()) == []


@needs_native
def test_builds_once_into_the_cache(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "_library", None)
    monkeypatch.setenv("RNDF_NATIVE_CACHE", str(tmp_path))
    native.load_library()
    built = list(tmp_path.glob("rndf_forward-*.so"))
    assert len(built) == 1
    mtime = built[0].stat().st_mtime_ns
    monkeypatch.setattr(native, "_library", None)
    native.load_library()
    assert built[0].stat().st_mtime_ns == mtime


@needs_native
@pytest.mark.parametrize("n", [1, 63, 64, 65, 1000, 3001])
def test_threads_give_the_same_bits(n):
    """The kernel's pool threads take blocks from a shared counter: however they share
    them, every row is computed alike."""
    kernel = NativeForward(rndf(64, 2.0))
    q, p = inputs(n)
    alone = kernel(q, p, threads=1)
    d, dq, dp = torch.empty(n, L), torch.empty(n, L, M), torch.empty(n, L, 3)
    kernel.jacobian(q, p, d, dq, dp, threads=1)
    for threads in (2, 3, 8):
        assert torch.equal(kernel(q, p, threads=threads), alone)
        d_t, dq_t, dp_t = torch.empty(n, L), torch.empty(n, L, M), torch.empty(n, L, 3)
        kernel.jacobian(q, p, d_t, dq_t, dp_t, threads=threads)
        assert torch.equal(d_t, d) and torch.equal(dq_t, dq) and torch.equal(dp_t, dp)


@needs_native
def test_calls_from_many_threads_at_once():
    """One call holds the pool; the others run on their own threads: all correct."""
    from concurrent.futures import ThreadPoolExecutor

    net = rndf(64, 2.0)
    kernel = NativeForward(net)
    batches = [inputs(700 + 64 * i, seed=i) for i in range(6)]
    want = [kernel(q, p, threads=1) for q, p in batches]
    with ThreadPoolExecutor(6) as pool:
        for _ in range(5):
            got = list(pool.map(lambda qp: kernel(*qp, threads=2), batches))
            assert all(torch.equal(g, w) for g, w in zip(got, want, strict=True))


@needs_native
def test_pool_works_in_a_forked_child():
    """The pool's threads do not survive fork(): the child starts its own."""
    import multiprocessing
    import os

    if "fork" not in multiprocessing.get_all_start_methods():
        pytest.skip("no fork here")
    kernel = NativeForward(rndf(64, 2.0))
    q, p = inputs(2000)
    want = kernel(q, p, threads=2)  # the parent's pool exists now
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: report, never return into pytest
        ok = False
        try:
            ok = torch.equal(kernel(q, p, threads=2), want)
        finally:
            os.write(write, b"1" if ok else b"0")
            os._exit(0)
    os.close(write)
    answer = os.read(read, 1)
    os.waitpid(pid, 0)
    assert answer == b"1"


@needs_native
def test_threads_must_be_positive():
    kernel = NativeForward(rndf(64, 2.0))
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="threads"):
            kernel(*inputs(4), threads=bad)
