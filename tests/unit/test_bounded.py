"""rndf.bounded: a model held to its trained box, the box bound and the far field beyond it,
on the bundled iiwa checkpoint (its recorded box and spheres) in float64."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from composite_fixtures import finite_differences

from rndf.bounded import BoundedNetwork, far_field_of
from rndf.bundled import bundled_model_dir
from rndf.checkpoint import load_checkpoint
from rndf.composite_glue import composite_glue
from rndf.far_field import BAND_M
from rndf.fast import EagerEvaluator
from rndf_server import compute


@pytest.fixture(scope="module")
def checkpoint():
    return load_checkpoint(bundled_model_dir() / "iiwa-rndf-k64.safetensors", dtype=torch.float64)


@pytest.fixture(scope="module")
def bounded(checkpoint):
    far_field = far_field_of(checkpoint, dtype=torch.float64)
    assert far_field is not None
    return BoundedNetwork(EagerEvaluator(checkpoint.network), checkpoint.domain, far_field)


def _rows(checkpoint, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """q (n, 7) within the limits; p (n, 3): a third inside the box, a third in the band beyond
    it, a third beyond the band (up to a metre); and a (n,) each point's distance to the box."""
    g = torch.Generator().manual_seed(seed)
    lower, upper = torch.tensor(checkpoint.robot.joint_limits, dtype=torch.float64).T
    q = lower + torch.rand(n, 7, generator=g, dtype=torch.float64) * (upper - lower)
    box_lower, box_upper = (torch.tensor(x, dtype=torch.float64) for x in (checkpoint.domain.lower,
                                                                            checkpoint.domain.upper))
    inside = box_lower + torch.rand(n, 3, generator=g, dtype=torch.float64) * (box_upper - box_lower)
    axis = torch.randint(0, 3, (n,), generator=g)
    side = torch.randint(0, 2, (n,), generator=g).bool()
    reach = torch.cat([torch.rand(n // 3, generator=g, dtype=torch.float64) * 0.0,
                       0.005 + torch.rand(n // 3, generator=g, dtype=torch.float64) * (BAND_M - 0.01),
                       BAND_M + 0.01 + torch.rand(n - 2 * (n // 3), generator=g, dtype=torch.float64)])
    p = inside.clone()
    rows = torch.arange(n)
    face = torch.where(side, box_upper[axis], box_lower[axis])
    p[rows, axis] = torch.where(reach > 0, face + torch.where(side, reach, -reach), inside[rows, axis])
    c, _ = checkpoint.domain.project(p)
    return q, p, (p - c).norm(dim=1)


def test_beyond_the_band_the_answer_is_the_spheres_and_inside_the_network(checkpoint, bounded):
    q, p, a = _rows(checkpoint, 60, seed=1)
    d = bounded.distance(q, p)
    inside, beyond = a == 0, a >= BAND_M
    assert int(inside.sum()) >= 15 and int(beyond.sum()) >= 15 and int(((a > 0) & (a < BAND_M)).sum()) >= 15
    assert torch.equal(d[inside], checkpoint.network(q[inside], p[inside]).detach())
    assert torch.equal(d[beyond], bounded.far_field.distance(q[beyond], p[beyond]))


def test_derivatives_match_finite_differences_in_every_region(checkpoint, bounded):
    q, p, _ = _rows(checkpoint, 45, seed=2)
    d, dd_dq, dd_dp = bounded.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    assert torch.allclose(d, bounded.distance(q, p), rtol=0, atol=1e-12)
    fd_q, fd_p = finite_differences(bounded, q, p)
    assert float((dd_dq - fd_q).norm() / fd_q.norm()) < 1e-4
    assert float((dd_dp - fd_p).norm() / fd_p.norm()) < 1e-4


@pytest.mark.parametrize("given", [False, True])
def test_one_link_per_row_is_that_column_of_the_full_answer(checkpoint, bounded, given):
    """The fused pass (every link's distance, one reverse pass at the closest link, again for
    rows whose closest link beyond the box is another than at its projection) and a given
    link per row: the full answer's column, in every region."""
    q, p, _ = _rows(checkpoint, 90, seed=3)
    full = bounded.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    link = torch.randint(0, 8, (90,), generator=torch.Generator().manual_seed(4)) if given else None
    got = bounded.min_distance_and_gradient(q, p, wrt_q=True, wrt_p=True, link=link)
    want_link = full.d.min(dim=1).indices if link is None else link
    rows = torch.arange(90)
    assert torch.equal(got.link, want_link)
    torch.testing.assert_close(got.d, full.d, rtol=0, atol=1e-12)
    torch.testing.assert_close(got.dd_dq, full.dd_dq[rows, want_link], rtol=0, atol=1e-10)
    torch.testing.assert_close(got.dd_dp, full.dd_dp[rows, want_link], rtol=0, atol=1e-10)
    values = bounded.min_distance_and_gradient(q, p, wrt_q=False, wrt_p=False, link=link)
    assert torch.equal(values.link, want_link) and values.dd_dq is None


def test_the_server_serves_the_far_field_of_a_plain_model(checkpoint):
    """compute.Evaluator with the checkpoint's box and spheres: the same answers as the
    bounded network, every pass kind, and the beyond-box samples counted once a pass."""
    ck = load_checkpoint(bundled_model_dir() / "iiwa-rndf-k64.safetensors")  # float32, as served
    q, p, a = (t.float() for t in _rows(checkpoint, 30, seed=5))
    counted: list[int] = []
    served = compute.Evaluator(ck.network, domain=ck.domain, far_field=far_field_of(ck),
                               on_beyond_box=counted.append)
    reference = BoundedNetwork(served.impl, ck.domain, far_field_of(ck))
    full = served(compute.Kind(True, True), q, p)
    want = reference.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    for got_t, want_t in zip(full, want, strict=True):
        assert torch.equal(got_t, want_t)
    closest = served(compute.Kind(True, False, closest_only=True), q, p)
    assert torch.equal(closest.link, want.d.min(dim=1).indices)
    assert counted == [int((a > 0).sum())] * 2


@pytest.mark.parametrize("far_field", [False, True])
def test_the_server_serves_the_far_field_of_a_plain_model_only_when_asked(tmp_path, far_field):
    """rndf-server --far-field: a plain model served alone answers beyond its box as
    rndf.bounded does with its spheres; without it (the default) by the box bound alone,
    through the real client on a loopback port."""
    import shutil

    from rndf_client import DistanceClient
    from rndf_server.app import run_server
    from rndf_server.config import ServerConfig

    shutil.copy(bundled_model_dir() / "iiwa-rndf-k64.safetensors", tmp_path)
    ck = load_checkpoint(tmp_path / "iiwa-rndf-k64.safetensors")
    q = torch.zeros(3, 7)
    # beyond the box: in the band, and past it
    p = torch.tensor([[0.0, 0.0, 1.46], [0.0, 0.0, 2.5], [1.3, 0.0, 0.4]])
    reference = BoundedNetwork(EagerEvaluator(ck.network), ck.domain, far_field_of(ck) if far_field else None)
    want = reference.distance(q, p).numpy()
    config = ServerConfig(address="127.0.0.1:0", model_dir=tmp_path, torch_threads=1, far_field=far_field)
    with run_server(config) as server, DistanceClient(server.address) as client:
        got = client.distance(q.numpy(), p.numpy(), mode="paired").d
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=2e-5)
    box_only = BoundedNetwork(EagerEvaluator(ck.network), ck.domain).distance(q, p).numpy()
    assert far_field == bool(np.abs(got - box_only).max() > 0.01)  # the spheres' answer is another


# --- float32 on the CPU: the compiled regions and bound (rndf.composite_glue) -------------------


@pytest.fixture(scope="module")
def bounded32():
    checkpoint = load_checkpoint(bundled_model_dir() / "iiwa-rndf-k64.safetensors")
    return checkpoint, BoundedNetwork(EagerEvaluator(checkpoint.network), checkpoint.domain,
                                      far_field_of(checkpoint))


def _both(bounded, q, p, **kwargs):
    """The answer by the compiled passes and by the torch code, for the same rows."""
    bounded.compiled = True
    try:
        got = bounded.distance_and_jacobian(q, p, **kwargs)
        bounded.compiled = False
        want = bounded.distance_and_jacobian(q, p, **kwargs)
    finally:
        bounded.compiled = True
    return got, want


@pytest.mark.skipif(composite_glue() is None, reason="no C compiler for the compiled bound")
@pytest.mark.parametrize("far_field", [True, False])
@pytest.mark.parametrize("derivatives", [(True, True), (True, False), (False, True), (False, False)])
def test_the_compiled_bound_gives_the_torch_answer(bounded32, far_field, derivatives):
    """Two thirds of the rows within the band of the box (the compiled passes serve), every
    region present; with the far field and with the box bound alone; each derivative asked or
    not. The same arithmetic in the same order: equal to within float32 rounding."""
    checkpoint, with_spheres = bounded32
    bounded = with_spheres if far_field else BoundedNetwork(with_spheres.impl, checkpoint.domain)
    q, p, a = (t.float() for t in _rows(checkpoint, 90, seed=5))
    wrt_q, wrt_p = derivatives
    assert bounded._compiled_answer(q, p, wrt_q, wrt_p) is not None  # the compiled passes serve these rows
    got, want = _both(bounded, q, p, wrt_q=wrt_q, wrt_p=wrt_p)
    torch.testing.assert_close(got.d, want.d, rtol=0, atol=2e-7)
    for g, w, asked in ((got.dd_dq, want.dd_dq, wrt_q), (got.dd_dp, want.dd_dp, wrt_p)):
        assert (g is None) == (w is None) == (not asked)
        if asked:
            torch.testing.assert_close(g, w, rtol=0, atol=2e-6)
    assert bool((got.d[a > 0] > 0).all() or not far_field)  # beyond the box: never inside


@pytest.mark.skipif(composite_glue() is None, reason="no C compiler for the compiled bound")
def test_the_compiled_bound_hands_mostly_far_rows_to_the_torch_code_and_keeps_nan(bounded32):
    checkpoint, bounded = bounded32
    q, p, a = (t.float() for t in _rows(checkpoint, 90, seed=6))
    far = a >= BAND_M
    q_far, p_far = torch.cat([q[far], q[:3]]), torch.cat([p[far], p[:3]])  # mostly beyond the band
    assert bounded._compiled_answer(q_far, p_far, True, False) is None
    got, want = _both(bounded, q_far, p_far, wrt_q=True)
    torch.testing.assert_close(got.d, want.d, rtol=0, atol=2e-7)
    p_nan = p.clone()
    p_nan[4, 1] = float("nan")  # a NaN point is not turned into an answer
    got, _ = _both(bounded, q, p_nan, wrt_q=True, wrt_p=True)
    assert bool(got.d[4].isnan().all()) and bool(got.d[torch.arange(90) != 4].isfinite().all())


@pytest.mark.skipif(composite_glue() is None, reason="no C compiler for the compiled bound")
def test_the_closest_link_pass_agrees_with_the_compiled_full_answer(bounded32):
    checkpoint, bounded = bounded32
    q, p, _ = (t.float() for t in _rows(checkpoint, 90, seed=7))
    full = bounded.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    got = bounded.min_distance_and_gradient(q, p, wrt_q=True, wrt_p=True)
    rows = torch.arange(90)
    assert torch.equal(got.link, full.d.min(dim=1).indices)
    torch.testing.assert_close(got.d, full.d, rtol=0, atol=2e-7)
    torch.testing.assert_close(got.dd_dq, full.dd_dq[rows, got.link], rtol=0, atol=2e-6)
