"""rndf.domain: the answer outside the trained box against exact distances and finite
differences; points inside pass through; bad boxes are refused."""

from __future__ import annotations

import pytest
import torch
from random_rndf import inputs, rndf

from rndf.domain import Domain
from rndf.networks import distance_and_jacobian

BOX = Domain((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))


def sphere_sdf(p: torch.Tensor, centre=(0.1, -0.05, 0.2), radius=0.2) -> torch.Tensor:
    """(K, 3) -> (K, 1): an exact SDF of a "link" inside BOX."""
    return ((p - torch.tensor(centre, dtype=p.dtype)).norm(dim=1) - radius)[:, None]


def far_points(n: int, seed: int = 0) -> torch.Tensor:
    """(n, 3) float64 points in +-2 m, most outside BOX."""
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * 2.0


def test_outside_the_box_the_answer_bounds_the_exact_distance_from_below():
    p = far_points(5000)
    c, outside = BOX.project(p)
    assert outside.float().mean() > 0.8 and not outside.all()
    d, _, _ = BOX.extend(p, c, outside, sphere_sdf(c))
    exact = sphere_sdf(p)
    assert (d <= exact + 1e-12).all()                        # never farther than the truth
    assert (d > 0)[outside].all()                            # no false collision outside
    a = (p - c).norm(dim=1, keepdim=True)
    assert (exact <= a + sphere_sdf(c) + 1e-12).all()        # the upper bound of the docstring
    assert torch.equal(d[~outside], sphere_sdf(p)[~outside])  # inside the box: untouched
    # and no more than a factor sqrt(2) below it: sqrt(a^2 + b^2) >= (a + b) / sqrt(2) >= d / sqrt(2)
    assert (d[outside] >= exact[outside] / 2 ** 0.5 - 1e-12).all()
    # along a face's normal through the link's nearest point the truth is a + b, the bound's worst
    on_axis = torch.tensor([[0.1, -0.05, 1.5]], dtype=torch.float64)
    c1, out1 = BOX.project(on_axis)
    bound = BOX.extend(on_axis, c1, out1, sphere_sdf(c1))[0].item()
    assert bound == pytest.approx((1.0 ** 2 + 0.1 ** 2) ** 0.5)  # a = 1.0, b = 0.1; the truth 1.1


def test_points_inside_the_box_are_the_networks_answer_itself():
    p = torch.rand(100, 3, dtype=torch.float64) - 0.5
    c, outside = BOX.project(p)
    assert not outside.any() and torch.equal(c, p)
    d = sphere_sdf(p)
    got = BOX.extend(p, c, outside, d)
    assert got[0] is d and got[1] is None and got[2] is None


def test_continuous_at_the_faces_and_negative_distances_at_c():
    p = torch.tensor([[0.5, 0.1, 0.0], [0.5 + 1e-9, 0.1, 0.0], [0.5 + 0.3, 0.1, 0.0]], dtype=torch.float64)
    c, outside = BOX.project(p)
    assert outside.tolist() == [False, True, True]
    b = torch.tensor([[0.2, -0.1], [0.2, -0.1], [0.2, -0.1]], dtype=torch.float64)  # 2 "links"
    d, _, _ = BOX.extend(p, c, outside, b)
    assert d[1].tolist() == pytest.approx(b[0].tolist(), abs=1e-8)
    assert d[2, 0].item() == pytest.approx((0.3 ** 2 + 0.2 ** 2) ** 0.5)
    assert d[2, 1].item() == pytest.approx(0.3 - 0.1)  # b < 0: a + b


def test_derivatives_match_finite_differences():
    """dd/dq and dd/dp of the extended answer (a random RNDF as the network, float64)
    against central differences, at points outside the box off its edges and corners."""
    net = rndf(32, 2.0).double()
    q, _ = inputs(40, dtype=torch.float64)
    p = far_points(400, seed=3)
    c, _ = BOX.project(p)
    clamped_axes = (c != p).sum(dim=1)
    keep = (clamped_axes >= 1) & ((p.abs() - 0.5).abs() > 1e-3).all(dim=1)  # off the faces
    q, p = q.repeat(10, 1)[keep][:40], p[keep][:40]

    def answer(q, p, wrt=False):
        c, outside = BOX.project(p)
        out = distance_and_jacobian(net, q, c, wrt_q=wrt, wrt_p=wrt)
        with torch.no_grad():
            return BOX.extend(p, c, outside, out.d.detach(), *(None if t is None else t.detach()
                                                                for t in (out.dd_dq, out.dd_dp)))

    _, dd_dq, dd_dp = answer(q, p, wrt=True)
    h = 1e-6
    for j in range(q.shape[1]):
        e = torch.zeros_like(q)
        e[:, j] = h
        fd = (answer(q + e, p)[0] - answer(q - e, p)[0]) / (2 * h)
        torch.testing.assert_close(dd_dq[:, :, j], fd, rtol=1e-5, atol=1e-6)
    for j in range(3):
        e = torch.zeros_like(p)
        e[:, j] = h
        fd = (answer(q, p + e)[0] - answer(q, p - e)[0]) / (2 * h)
        torch.testing.assert_close(dd_dp[:, :, j], fd, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("bad, message", [
    ({"frame": "base", "lower": [0, 0, 0], "upper": [1, 1]}, "upper must be three"),
    ({"frame": "base", "lower": [0, 0, float("nan")], "upper": [1, 1, 1]}, "lower must be three finite"),
    ({"frame": "base", "lower": [0, 2, 0], "upper": [1, 1, 1]}, "below upper"),
    ({"frame": "world", "lower": [0, 0, 0], "upper": [1, 1, 1]}, "frame"),
    ([0, 0, 0, 1, 1, 1], "frame"),
])
def test_bad_boxes_are_refused(bad, message):
    with pytest.raises(ValueError, match=message):
        Domain.from_dict(bad)


def test_from_points_and_round_trip():
    points = torch.tensor([[0.0, -1.0, 2.0], [1.0, 0.5, -0.5], [0.2, 0.0, 0.0]])
    domain = Domain.from_points(points)
    assert domain == Domain((0.0, -1.0, -0.5), (1.0, 0.5, 2.0))
    assert Domain.from_dict(domain.to_dict()) == domain
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        Domain.from_points(points[:0])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_cpu_numpy_path_gives_the_torch_paths_answers(dtype):
    """project and extend take numpy on the CPU (a small pass's dispatch cost); inputs that
    need autograd keep torch's path: both give the same answers within float rounding, and
    numpy's values alone are the bits it gives with derivatives."""
    from rndf.domain import Domain

    domain = Domain((-1.0, -0.5, 0.0), (1.0, 0.5, 2.0))
    g = torch.Generator().manual_seed(0)
    centre = torch.tensor([0.0, 0.0, 1.0], dtype=dtype)
    p = (torch.rand(200, 3, generator=g, dtype=dtype) - 0.5) * 2.4 + centre
    d = torch.randn(200, 8, generator=g, dtype=dtype)  # negative values too (the a + b branch)
    c_np, out_np = domain.project(p)
    c_torch, out_torch = domain.project(p.clone().requires_grad_())
    assert torch.equal(c_np, c_torch.detach()) and torch.equal(out_np, out_torch)
    assert 30 < int(out_np.sum()) < 190  # inside and outside rows both
    dd_dq = torch.randn(200, 8, 7, generator=g, dtype=dtype)
    dd_dp = torch.randn(200, 8, 3, generator=g, dtype=dtype)
    got = domain.extend(p, c_np, out_np, d, dd_dq, dd_dp)
    want = domain.extend(p.clone().requires_grad_(), c_np, out_np, d, dd_dq, dd_dp)
    for x, y in zip(got, want, strict=True):
        assert x.dtype == dtype and torch.allclose(x, y.detach(), rtol=1e-6, atol=1e-6)
    values_np = domain.extend(p, c_np, out_np, d)[0]
    assert torch.equal(values_np, got[0])  # values alone: the same bits as with derivatives
    inside = ~out_np
    assert torch.equal(values_np[inside], d[inside])
    assert domain.extend(p[:0], c_np[:0], out_np[:0], d[:0])[0].shape == (0, 8)
