"""Server compute against the network called directly: paired, cloud, derivatives,
min over links, collision minima, at chunk and pass sizes that split every query."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rndf.networks import NetworkConfig, build_network, distance_and_jacobian
from rndf_server import compute

B, N, M, L = 5, 11, 7, 8


@pytest.fixture(scope="module")
def network():
    torch.manual_seed(0)
    net = build_network(NetworkConfig("rndf", M, L, k=32)).eval()
    with torch.no_grad():  # larger weights: distances that vary, closest links that change
        for name, parameter in net.named_parameters():
            if name.endswith("weight"):
                parameter.mul_(1.5)
    return net


@pytest.fixture(scope="module")
def inputs():
    g = torch.Generator().manual_seed(1)
    q = (torch.rand(B, M, generator=g) * 2 - 1) * 2.5  # (B, m)
    points = torch.rand(N, 3, generator=g) * 2 - 1  # (N, 3)
    return q, points


def reference(net, q, p):
    """d (K, L), dd_dq (K, L, m), dd_dp (K, L, 3) for paired rows, as numpy."""
    with torch.no_grad():
        r = distance_and_jacobian(net, q, p, wrt_q=True, wrt_p=True)
    return r.d.numpy(), r.dd_dq.numpy(), r.dd_dp.numpy()


# chunk 7 and pass 13 do not divide B * N = 55: every boundary case is met
EVALUATOR_ARGS = {"chunk_samples": 7, "jacobian_chunk_samples": 5}


@pytest.mark.parametrize("compute_path", compute.COMPUTE_PATHS)
@pytest.mark.parametrize("cloud", [False, True])
@pytest.mark.parametrize("min_over_links", [False, True])
@pytest.mark.parametrize("max_samples", [13, 1 << 16])  # in pieces, or one pass taken over whole
def test_distance_work_matches_the_network(network, inputs, cloud, min_over_links, compute_path, max_samples):
    q, points = inputs
    if not cloud:
        points = points[:B]
    evaluator = compute.Evaluator(network, **EVALUATOR_ARGS, compute_path=compute_path)
    assert evaluator.compute_path == compute_path
    work = compute.DistanceWork(
        q, points, n_links=L, cloud=cloud, jacobian=True, point_gradient=True, min_over_links=min_over_links
    )
    result = compute.run(work, evaluator, max_samples=max_samples)
    qq, pp = (q.repeat_interleave(N, 0), points.repeat(B, 1)) if cloud else (q, points)
    d, dd_dq, dd_dp = reference(network, qq, pp)
    lead = (B, N) if cloud else (B,)
    if min_over_links:
        link = d.argmin(1)
        rows = np.arange(len(d))
        d, dd_dq, dd_dp = d[rows, link], dd_dq[rows, link], dd_dp[rows, link]
        np.testing.assert_array_equal(result.closest_link, link.reshape(lead))
        assert result.closest_link.dtype == np.int32
    else:
        assert result.closest_link is None
    np.testing.assert_allclose(result.distance, d.reshape(*lead, *d.shape[1:]), atol=1e-6)
    np.testing.assert_allclose(result.jacobian, dd_dq.reshape(*lead, *dd_dq.shape[1:]), atol=1e-5)
    np.testing.assert_allclose(result.point_gradient, dd_dp.reshape(*lead, *dd_dp.shape[1:]), atol=1e-5)
    assert result.distance.dtype == np.float32


def test_values_only_work_skips_derivatives(network, inputs):
    q, points = inputs
    result = compute.run(
        compute.DistanceWork(q, points, n_links=L, cloud=True),
        compute.Evaluator(network, **EVALUATOR_ARGS),
        max_samples=13,
    )
    assert result.jacobian is None and result.point_gradient is None
    assert result.distance.shape == (B, N, L)


@pytest.mark.parametrize("margin", [0.0, 0.3])
def test_collision_minima_match_brute_force(network, inputs, margin):
    q, points = inputs
    work = compute.CollisionWork(q, points, safety_margin=margin, n_links=L, link_collided=True)
    result = compute.run(work, compute.Evaluator(network, **EVALUATOR_ARGS), max_samples=13)
    with torch.no_grad():
        d = network(q.repeat_interleave(N, 0), points.repeat(B, 1)).reshape(B, N, L).numpy()
    flat = d.reshape(B, N * L).argmin(1)  # first (point, link) in row-major order
    np.testing.assert_allclose(result.min_distance, d.min(axis=(1, 2)), atol=1e-6)
    np.testing.assert_array_equal(result.closest_point, flat // L)
    np.testing.assert_array_equal(result.closest_link, flat % L)
    np.testing.assert_array_equal(result.collided, d.min(axis=(1, 2)) < margin)
    np.testing.assert_array_equal(result.link_collided, d.min(axis=1) < margin)
    assert len(set(result.closest_link.tolist())) > 1  # the test network is not degenerate


def test_collision_without_points_collides_nowhere(network, inputs):
    q, _ = inputs
    work = compute.CollisionWork(q, torch.zeros(0, 3), safety_margin=0.1, n_links=L, link_collided=True)
    assert work.n_samples == 0
    result = work.result()
    assert np.isinf(result.min_distance).all() and (result.min_distance > 0).all()
    assert (result.closest_link == -1).all() and (result.closest_point == -1).all()
    assert not result.collided.any() and not result.link_collided.any()
    assert result.link_collided.shape == (B, L)


def test_empty_distance_queries_have_their_shapes(network, inputs):
    q, points = inputs
    result = compute.DistanceWork(q[:0], points, n_links=L, cloud=True, jacobian=True).result()
    assert result.distance.shape == (0, N, L) and result.jacobian.shape == (0, N, L, M)
    result = compute.DistanceWork(q, points[:0], n_links=L, cloud=True, min_over_links=True).result()
    assert result.distance.shape == (B, 0) and result.closest_link.shape == (B, 0)


def test_cloud_inputs_expand_only_the_requested_range(inputs):
    q, points = inputs
    work = compute.DistanceWork(q, points, n_links=L, cloud=True)
    q_rows, p_rows = work.inputs(N - 2, N + 3)  # the last 2 points of config 0, first 3 of config 1
    torch.testing.assert_close(q_rows, torch.stack([q[0], q[0], q[1], q[1], q[1]]))
    torch.testing.assert_close(p_rows, points[[N - 2, N - 1, 0, 1, 2]])


def test_paired_points_must_match_configurations(inputs):
    q, points = inputs
    with pytest.raises(ValueError, match="paired points"):
        compute.DistanceWork(q, points, n_links=L, cloud=False)


def test_fast_path_is_the_default_for_rndf_and_baselines_fall_back_to_eager():
    torch.manual_seed(0)
    rndf = build_network(NetworkConfig("rndf", M, L, k=32)).eval()
    assert compute.Evaluator(rndf).compute_path == "fast"
    assert compute.Evaluator(rndf).workers == torch.get_num_threads()
    assert compute.Evaluator(rndf, workers=1).workers == 1
    baseline = build_network(NetworkConfig("njsdf", M, L)).eval()
    evaluator = compute.Evaluator(baseline)
    assert evaluator.compute_path == "eager"
    q, p = torch.rand(3, M), torch.rand(3, 3)
    out = evaluator(compute.Kind(True, False), q, p)
    with torch.no_grad():
        torch.testing.assert_close(out.d, baseline(q, p))
    assert out.dd_dq.shape == (3, L, M) and out.dd_dp is None
    with pytest.raises(ValueError, match="compute_path"):
        compute.Evaluator(baseline, compute_path="onnx")


@pytest.mark.parametrize(
    "start, stop", [(0, 1), (0, N), (1, N - 1), (N - 2, N + 3), (0, B * N), (N + 1, 3 * N - 1)]
)
def test_grid_inputs_match_index_arithmetic(inputs, start, stop):
    """Cloud and collision samples [start, stop) are (q[s // N], points[s % N])."""
    q, points = inputs
    index = torch.arange(start, stop)
    q_rows, p_rows = compute.grid_inputs(q, points, start, stop)
    assert torch.equal(q_rows, q[index // N]) and torch.equal(p_rows, points[index % N])


def test_callers_of_a_pooled_fast_path_run_torch_on_one_thread():
    """The thread that calls an evaluator with its own CPU workers should not start an
    OpenMP team of its own (its spinning threads would take the workers' cores)."""
    torch.manual_seed(0)
    rndf = build_network(NetworkConfig("rndf", M, L, k=32)).eval()
    assert compute.Evaluator(rndf, workers=2).caller_intra_op_threads == 1
    assert compute.Evaluator(rndf, workers=1).caller_intra_op_threads == torch.get_num_threads()
    assert compute.Evaluator(rndf, compute_path="eager").caller_intra_op_threads == torch.get_num_threads()


@pytest.mark.parametrize("compute_path", compute.COMPUTE_PATHS)
def test_points_outside_the_domain_get_the_bound_from_their_projection(network, compute_path):
    """With a checkpoint's domain, a point outside the box is answered from the network at
    its projection (rndf.domain's bound, derivatives included), one inside as before, in
    every pass of a query that mixes both."""
    from rndf.domain import Domain

    box = Domain((-0.5, -0.5, -0.2), (0.5, 0.5, 0.8))
    g = torch.Generator().manual_seed(4)
    q = (torch.rand(40, M, generator=g) * 2 - 1) * 2.5
    p = (torch.rand(40, 3, generator=g) * 2 - 1) * 0.7  # some of them outside
    c, outside = box.project(p)
    assert 5 < int(outside.sum()) < 35
    guarded = compute.Evaluator(network, **EVALUATOR_ARGS, compute_path=compute_path, domain=box)
    plain = compute.Evaluator(network, **EVALUATOR_ARGS, compute_path=compute_path)
    kind = compute.Kind(wrt_q=True, wrt_p=True)
    got, at_c = guarded(kind, q, p), plain(kind, q, c)
    want = box.extend(p, c, outside, at_c.d, at_c.dd_dq, at_c.dd_dp)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    unguarded = plain(kind, q, p)  # inside the box: the network's own answer, bit for bit
    torch.testing.assert_close(got.d[~outside], unguarded.d[~outside], rtol=0, atol=0)
    assert not torch.equal(got.d[outside], unguarded.d[outside])
    beyond = (got.d - (p - c).norm(dim=1, keepdim=True))[outside]  # (R, L)
    assert (beyond[at_c.d[outside] >= 0] >= -1e-6).all()  # where d(c) >= 0: at least the box's distance
    values_only = guarded(compute.Kind(), q, p)
    torch.testing.assert_close(values_only.d, got.d, rtol=1e-6, atol=1e-6)
    result = compute.run(compute.DistanceWork(q, p, n_links=L, cloud=False, jacobian=True,
                                              point_gradient=True, min_over_links=False),
                         guarded, max_samples=13)
    np.testing.assert_allclose(result.distance, got.d.numpy(), rtol=0, atol=1e-6)  # other pass sizes


def test_min_over_links_with_derivatives_is_a_closest_only_kind(network, inputs):
    """min_over_links with derivatives asks for the closest link's alone (its own kind, so
    that the batcher passes such works together); without derivatives, or without the
    minimum, the kinds are as before."""
    q, points = inputs

    def kind(**options):
        return compute.DistanceWork(q, points, n_links=L, cloud=True, **options).kind

    assert kind(jacobian=True, min_over_links=True) == compute.Kind(True, False, closest_only=True)
    assert kind(point_gradient=True, min_over_links=True) == compute.Kind(False, True, closest_only=True)
    assert kind(jacobian=True, point_gradient=True) == compute.Kind(True, True)
    assert kind(min_over_links=True) == compute.Kind()
    assert compute.Kind(True, True, closest_only=True) != compute.Kind(True, True)
    evaluator = compute.Evaluator(network, **EVALUATOR_ARGS)
    out = evaluator(compute.Kind(True, True, closest_only=True), q, points[:B])
    assert isinstance(out, compute.ClosestOutputs)
    assert out.d.shape == (B, L) and out.link.shape == (B,) and out.dd_dq.shape == (B, M)
    assert out.dd_dp.shape == (B, 3)
    piece = out.rows(1, 3)  # what the batcher hands each work of a merged pass
    assert all(t.shape[0] == 2 for t in piece) and torch.equal(piece.link, out.link[1:3])


def _full_then_min(evaluator, q, p):
    """The full per-link path as DistanceWork took it before closest_only: every link's
    derivatives (bounded beyond the box), then the first minimum's row."""
    full = evaluator(compute.Kind(True, True), q, p)
    d, link = full.d.min(dim=1)
    rows = torch.arange(len(d))
    return d, link, full.dd_dq[rows, link], full.dd_dp[rows, link]


@pytest.mark.parametrize("compute_path", compute.COMPUTE_PATHS)
def test_closest_only_beyond_the_box_matches_the_full_path(network, compute_path):
    """Points beyond a checkpoint's box, near it and a hundred kilometres away: the closest
    link is the first minimum of the bounded distances (far away they all round to the
    same, and link 0 wins), its derivatives the bound's, as the full per-link path gives."""
    import copy

    from rndf.domain import Domain

    network = copy.deepcopy(network)
    with torch.no_grad():  # every distance positive: on the bound sqrt(a^2 + b^2), where far ones tie
        for head in network.heads:
            head.rest[-1].bias += 10.0
    box = Domain((-0.5, -0.5, -0.2), (0.5, 0.5, 0.8))
    g = torch.Generator().manual_seed(5)
    q = (torch.rand(60, M, generator=g) * 2 - 1) * 2.5
    p = (torch.rand(60, 3, generator=g) * 2 - 1) * 0.7  # some of them outside
    p[:6] = torch.tensor([[1e5, 0.0, 0.0], [0.0, -1e5, 0.3], [3e4, 2e4, -5e4]] * 2)  # far beyond
    c, outside = box.project(p)
    assert 10 < int(outside.sum()) < 50
    guarded = compute.Evaluator(network, **EVALUATOR_ARGS, compute_path=compute_path, domain=box)
    plain = compute.Evaluator(network, **EVALUATOR_ARGS, compute_path=compute_path)
    raw_link = plain(compute.Kind(True, True, closest_only=True), q, c).link
    want_d, want_link, want_q, want_p = _full_then_min(guarded, q, p)
    assert (want_link[:6] == 0).all() and (raw_link[:6] != 0).any()  # the ties far away move the link
    got = guarded(compute.Kind(True, True, closest_only=True), q, p)
    assert torch.equal(got.link, want_link)
    torch.testing.assert_close(got.d.gather(1, got.link[:, None])[:, 0], want_d, rtol=0, atol=0)
    torch.testing.assert_close(got.dd_dq, want_q, rtol=1e-4, atol=2e-5)
    torch.testing.assert_close(got.dd_dp, want_p, rtol=1e-4, atol=2e-5)
    work = compute.DistanceWork(q, p, n_links=L, cloud=False, jacobian=True, point_gradient=True,
                                min_over_links=True)
    result = compute.run(work, guarded, max_samples=13)
    np.testing.assert_array_equal(result.closest_link, want_link.numpy())
    np.testing.assert_allclose(result.distance, want_d.numpy(), rtol=1e-6, atol=1e-6)  # other pass sizes
    np.testing.assert_allclose(result.jacobian, want_q.numpy(), rtol=1e-4, atol=2e-5)


@pytest.mark.parametrize("compute_path", compute.COMPUTE_PATHS)
def test_closest_only_matches_the_full_path_within_the_box(network, inputs, compute_path):
    q, points = inputs
    qq, pp = q.repeat_interleave(N, 0), points.repeat(B, 1)  # (B * N, m), (B * N, 3)
    evaluator = compute.Evaluator(network, **EVALUATOR_ARGS, compute_path=compute_path)
    want_d, want_link, want_q, want_p = _full_then_min(evaluator, qq, pp)
    got = evaluator(compute.Kind(True, True, closest_only=True), qq, pp)
    assert torch.equal(got.link, want_link) and len(set(want_link.tolist())) >= 2
    torch.testing.assert_close(got.d.gather(1, got.link[:, None])[:, 0], want_d, rtol=0, atol=1e-6)
    torch.testing.assert_close(got.dd_dq, want_q, rtol=1e-4, atol=2e-5)
    torch.testing.assert_close(got.dd_dp, want_p, rtol=1e-4, atol=2e-5)


@pytest.mark.parametrize("where", ["d", "dd_dq", "dd_dp"])
def test_a_non_finite_closest_output_fails_the_pass(network, inputs, monkeypatch, where):
    from rndf_server.errors import NonFiniteOutput

    q, points = inputs
    counted = []
    evaluator = compute.Evaluator(network, **EVALUATOR_ARGS, on_nonfinite=counted.append)
    closest = evaluator.impl.min_distance_and_gradient

    def corrupt(*args, **kwargs):
        out = closest(*args, **kwargs)
        getattr(out, where)[1] = float("nan")
        return out

    monkeypatch.setattr(evaluator.impl, "min_distance_and_gradient", corrupt)
    with pytest.raises(NonFiniteOutput):
        evaluator(compute.Kind(True, True, closest_only=True), q, points[:B])
    assert counted == [1]


@pytest.mark.parametrize(
    ("values", "finite"),
    [
        ([0.5, -1.0, 3.0], True),
        ([0.5, float("nan"), 3.0], False),
        ([0.5, float("inf"), 3.0], False),
        ([float("-inf"), 1.0, 3.0], False),
        ([float("inf"), float("-inf"), 3.0], False),
        ([3e38, 3e38, 0.0], False),  # finite terms whose float32 sum overflows: refused, as by torch's
    ],
)
def test_all_finite_on_the_cpu_follows_the_float32_sum(values, finite, recwarn):
    d = torch.tensor(values, dtype=torch.float32).reshape(3, 1)
    want = bool(torch.isfinite(d.sum(dtype=torch.float32)))
    assert want == finite
    assert compute._all_finite(compute.Outputs(d, None, None)) is finite
    dd_dq = torch.zeros(3, 1, 2)
    dd_dq[1, 0, 1] = float(values[1])
    with_jacobian = compute.Outputs(torch.zeros(3, 1), dd_dq, None)
    assert compute._all_finite(with_jacobian) is bool(np.isfinite(values[1]))
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]  # no numpy warnings


def test_count_of_a_mask():
    mask = torch.tensor([True, False, True, True])
    assert compute._count(mask) == 3 and compute._count(mask[:0]) == 0
