"""The closest link's derivatives alone (``min_distance_and_gradient``: one reverse pass
seeded at each sample's closest link) against the full per-link Jacobian and against finite
differences, on every evaluator (the C kernel, its narrower builds, the torch fast path, the
eager network), at every chunk boundary, on ties and where the reverse pass skips heads."""

from __future__ import annotations

import pytest
import torch
from kernel_builds import NARROWER_BUILDS
from random_rndf import L, M, inputs, relative, rndf

import rndf.native as native
from rndf.fast import EagerEvaluator, FastRNDF
from rndf.native import NativeForward, NativeUnavailable
from rndf.networks import RNDF, distance_and_jacobian, min_distance_and_gradient

try:
    native.load_library()
    HAVE_NATIVE = True
except NativeUnavailable:  # no C compiler here: the torch path is what runs
    HAVE_NATIVE = False
needs_native = pytest.mark.skipif(not HAVE_NATIVE, reason="the native kernel cannot be built here")

# chunks that split every batch below (the kernel's blocks are its own: 32 rows)
CHUNKS = {"chunk_samples": 16, "jacobian_chunk_samples": 8}
EVALUATORS = {
    "native": lambda net: FastRNDF(net, native=True, **CHUNKS),
    "torch": lambda net: FastRNDF(net, native=False, workers=1, **CHUNKS),
    "torch-workers": lambda net: FastRNDF(net, native=False, workers=2, **CHUNKS),
    "eager": lambda net: EagerEvaluator(net, **CHUNKS),
}


def evaluator(name: str, net: RNDF) -> FastRNDF | EagerEvaluator:
    if name == "native" and not HAVE_NATIVE:
        pytest.skip("the native kernel cannot be built here")
    return EVALUATORS[name](net)


def full(net: RNDF, q: torch.Tensor, p: torch.Tensor):
    """The full per-link path: d (B, L), dd_dq (B, L, m), dd_dp (B, L, 3), by autograd."""
    with torch.no_grad():
        return distance_and_jacobian(net, q, p, wrt_q=True, wrt_p=True)


def at(jacobian: torch.Tensor, link: torch.Tensor) -> torch.Tensor:
    """Each sample's row of a (B, L, n) Jacobian at link (B,): (B, n)."""
    return jacobian[torch.arange(jacobian.shape[0]), link]


@pytest.mark.parametrize("name", list(EVALUATORS))
@pytest.mark.parametrize("n", [1, 8, 31, 32, 33, 100])
def test_the_closest_links_derivatives_are_its_row_of_the_full_jacobian(name, n):
    net = rndf(32, 2.0)
    q, p = inputs(n)
    want = full(net, q, p)
    got = evaluator(name, net).min_distance_and_gradient(q, p, wrt_q=True, wrt_p=True)
    assert got.d.shape == (n, L) and got.link.shape == (n,) and got.link.dtype == torch.int64
    assert got.dd_dq.shape == (n, M) and got.dd_dp.shape == (n, 3)
    torch.testing.assert_close(got.d, want.d, atol=1e-5, rtol=0)
    # the first of the smallest of its own distances, as torch.min (and DistanceWork) picks it
    assert torch.equal(got.link, got.d.min(dim=1).indices)
    assert torch.equal(got.link, want.d.min(dim=1).indices)  # no near-ties in these inputs
    assert relative(got.dd_dq, at(want.dd_dq, got.link)) < 1e-4
    assert relative(got.dd_dp, at(want.dd_dp, got.link)) < 1e-4
    torch.testing.assert_close(got.d_min, want.d.min(dim=1).values, atol=1e-5, rtol=0)
    if n == 100:  # the closest links vary: the test meets heads skipped and heads not
        assert len(set(got.link.tolist())) >= 4


@pytest.mark.parametrize("name", list(EVALUATORS))
def test_either_derivative_alone_and_none(name):
    net = rndf(32, 2.0)
    q, p = inputs(40)
    want = full(net, q, p)
    fast = evaluator(name, net)
    only_q = fast.min_distance_and_gradient(q, p, wrt_q=True, wrt_p=False)
    only_p = fast.min_distance_and_gradient(q, p, wrt_q=False, wrt_p=True)
    values = fast.min_distance_and_gradient(q, p, wrt_q=False, wrt_p=False)
    assert only_q.dd_dp is None and only_p.dd_dq is None and values.dd_dq is None and values.dd_dp is None
    assert relative(only_q.dd_dq, at(want.dd_dq, only_q.link)) < 1e-4
    assert relative(only_p.dd_dp, at(want.dd_dp, only_p.link)) < 1e-4
    for got in (only_q, only_p, values):
        assert torch.equal(got.link, want.d.min(dim=1).indices)
        torch.testing.assert_close(got.d, want.d, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", list(EVALUATORS))
def test_a_given_link_is_taken_instead_of_the_closest(name):
    net = rndf(32, 2.0)
    q, p = inputs(70)
    want = full(net, q, p)
    link = torch.randint(0, L, (70,), generator=torch.Generator().manual_seed(3))
    got = evaluator(name, net).min_distance_and_gradient(q, p, wrt_q=True, wrt_p=True, link=link)
    assert torch.equal(got.link, link)
    assert relative(got.dd_dq, at(want.dd_dq, link)) < 1e-4
    assert relative(got.dd_dp, at(want.dd_dp, link)) < 1e-4


@pytest.mark.parametrize("name", list(EVALUATORS))
@pytest.mark.parametrize("bad", [torch.tensor([0, L]), torch.tensor([-1, 0]), torch.tensor([0.0, 1.0]),
                                 torch.tensor([0, 1, 2])], ids=["beyond", "negative", "float", "rows"])
def test_a_given_link_out_of_range_or_shape_is_refused(name, bad):
    q, p = inputs(2)
    with pytest.raises(ValueError, match="link"):
        evaluator(name, rndf(32)).min_distance_and_gradient(q, p, link=bad)


@pytest.mark.parametrize("name", list(EVALUATORS))
@pytest.mark.parametrize("head", [0, 3, L - 1])
def test_one_closest_link_for_every_row(name, head):
    """Every row closest to one link (its output shifted down by 100 m): the reverse pass
    then skips every head past it (and, for link 0, all but one), and must still agree."""
    net = rndf(32, 2.0)
    with torch.no_grad():
        net.heads[head].rest[-1].bias -= 100.0
    q, p = inputs(50)
    want = full(net, q, p)
    got = evaluator(name, net).min_distance_and_gradient(q, p, wrt_q=True, wrt_p=True)
    assert (got.link == head).all()
    assert relative(got.dd_dq, at(want.dd_dq, got.link)) < 1e-4
    assert relative(got.dd_dp, at(want.dd_dp, got.link)) < 1e-4


@pytest.mark.parametrize("name", list(EVALUATORS))
def test_ties_take_the_first_link(name):
    """Outputs that tie exactly (every head's last layer zero, biases 2, 1, 3, 1, ...): the
    first of the smallest, link 1, as torch.min picks; its derivatives are zero."""
    net = rndf(32, 2.0)
    biases = [2.0, 1.0, 3.0, 1.0, 1.0, 4.0, 1.0, 5.0]
    with torch.no_grad():
        for head, bias in zip(net.heads, biases, strict=True):
            head.rest[-1].weight.zero_()
            head.rest[-1].bias.fill_(bias)
    q, p = inputs(40)
    got = evaluator(name, net).min_distance_and_gradient(q, p, wrt_q=True, wrt_p=True)
    assert (got.link == 1).all()
    assert torch.equal(got.dd_dq, torch.zeros(40, M)) and torch.equal(got.dd_dp, torch.zeros(40, 3))


@pytest.mark.parametrize("name", ["torch", "eager"])
def test_float64_against_finite_differences(name):
    """The closest link's d against central differences in every coordinate of q and p
    (float64: the torch fast path and the eager network), away from changes of the closest
    link."""
    net = rndf(32, 2.0, dtype=torch.float64)
    q, p = inputs(20, dtype=torch.float64)
    got = evaluator(name, net).min_distance_and_gradient(q, p, wrt_q=True, wrt_p=True)
    x = torch.cat([q, p], 1)  # (B, m + 3)
    grad = torch.cat([got.dd_dq, got.dd_dp], 1)
    h = 1e-6
    rows = torch.arange(20)
    with torch.no_grad():
        for i in range(M + 3):
            step = torch.zeros_like(x)
            step[:, i] = h
            up, down = x + step, x - step
            d_up = net(up[:, :M], up[:, M:])[rows, got.link]
            d_down = net(down[:, :M], down[:, M:])[rows, got.link]
            torch.testing.assert_close(grad[:, i], (d_up - d_down) / (2 * h), atol=1e-6, rtol=1e-6)
    # and tight against the float64 autograd Jacobian
    want = full(net, q, p)
    assert relative(got.dd_dq, at(want.dd_dq, got.link)) < 1e-11
    assert relative(got.dd_dp, at(want.dd_dp, got.link)) < 1e-11


def test_the_eager_reference_is_one_vjp_of_the_full_jacobian():
    net = rndf(32, 2.0)
    q, p = inputs(30)
    want = full(net, q, p)
    with torch.inference_mode():  # as the server calls it
        got = min_distance_and_gradient(net, q, p, wrt_q=True, wrt_p=True)
    assert torch.equal(got.d, want.d)
    torch.testing.assert_close(got.dd_dq, at(want.dd_dq, got.link), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(got.dd_dp, at(want.dd_dp, got.link), atol=1e-6, rtol=1e-5)


@needs_native
@pytest.mark.parametrize("build", ["native", *NARROWER_BUILDS])
@pytest.mark.parametrize("k", [32, 64, 128])
def test_every_kernel_build_and_width(build, k, kernel_build):
    net = rndf(k, 1.5)
    q, p = inputs(97)
    want = full(net, q, p)
    kernel = NativeForward(net, library=kernel_build(build))
    d, link = torch.empty(97, L), torch.empty(97, dtype=torch.int64)
    dd_dq, dd_dp = torch.empty(97, M), torch.empty(97, 3)
    kernel.closest_gradient(q, p, d, link, dd_dq, dd_dp, threads=2)
    assert torch.equal(link, d.min(dim=1).indices)
    full_d, full_q, full_p = torch.empty(97, L), torch.empty(97, L, M), torch.empty(97, L, 3)
    kernel.jacobian(q, p, full_d, full_q, full_p, threads=2)
    assert torch.equal(d, full_d)  # the same forward pass
    assert relative(dd_dq, at(full_q, link)) < 1e-5 and relative(dd_dp, at(full_p, link)) < 1e-5
    assert relative(dd_dq, at(want.dd_dq, link)) < 1e-4 and relative(dd_dp, at(want.dd_dp, link)) < 1e-4


@needs_native
def test_the_kernels_outputs_are_checked():
    kernel = NativeForward(rndf(32))
    q, p = inputs(4)
    d, link, dd_dq = torch.empty(4, L), torch.empty(4, dtype=torch.int64), torch.empty(4, M)
    with pytest.raises(ValueError, match="link must be a contiguous int64"):
        kernel.closest_gradient(q, p, d, link.int(), dd_dq, None)
    with pytest.raises(ValueError, match="dd_dq"):
        kernel.closest_gradient(q, p, d, link, torch.empty(4, L, M), None)
    with pytest.raises(ValueError, match=r"links in \[0, 8\)"):
        kernel.closest_gradient(q, p, d, torch.full((4,), L), dd_dq, None, choose=False)
    # the C side refuses a link out of range too (the unchecked call, as FastRNDF makes it)
    with pytest.raises(RuntimeError, match="status -1"):
        kernel.closest_gradient_unchecked(q, p, d, torch.full((4,), L), dd_dq, None, choose=False)


@needs_native
def test_a_cloud_row_broadcast_and_threads_give_the_same_answer():
    """q one configuration broadcast to every row (stride 0, as a cloud's passes give it)
    and any number of threads: the same bits."""
    net = rndf(32, 2.0)
    kernel = NativeForward(net)
    q, p = inputs(300)
    q_one = q[:1].expand(300, -1)
    outputs = []
    for q_in, threads in ((q_one, 1), (q_one, 3), (q_one.contiguous(), 2)):
        d, link = torch.empty(300, L), torch.empty(300, dtype=torch.int64)
        dd_dq, dd_dp = torch.empty(300, M), torch.empty(300, 3)
        kernel.closest_gradient(q_in, p, d, link, dd_dq, dd_dp, threads=threads)
        outputs.append((d, link, dd_dq, dd_dp))
    for other in outputs[1:]:
        for a, b in zip(outputs[0], other, strict=True):
            assert torch.equal(a, b)


def test_the_benchmark_times_every_mode_of_every_path(tmp_path):
    """rndf_training.bench.closest_link on the bundled K=64 model, tiny: a row per path and
    batch, every mode timed in every repeat, the ratios to the values alone; and its CLI's
    table and JSON."""
    import json

    from rndf.bundled import bundled_model_dir
    from rndf_training.bench import closest_link

    model = bundled_model_dir() / closest_link.DEFAULT_MODEL
    rows = closest_link.measure_closest_link(model, [64, 96], repeats=2, min_time_s=0.0)
    assert [(row["path"], row["batch"]) for row in rows] == [
        (path, batch) for path in ("fast", "eager", "compute") for batch in (64, 96)]
    for row in rows:
        assert set(row["us_per_sample"]) == set(closest_link.MODES)
        assert all(len(times) == 2 and min(times) > 0 for times in row["per_repeat_us"].values())
        assert row["ratio_to_values"]["values"] == 1.0
        assert len(row["closest_over_values_per_repeat"]) == 2
    out = tmp_path / "closest.json"
    closest_link.main(["--batches", "32", "--repeats", "1", "--min-time", "0", "--paths", "torch",
                       "--json", str(out)])
    written = json.loads(out.read_text())
    assert [(row["path"], row["kernel"], row["batch"]) for row in written] == [("torch", "torch", 32)]
