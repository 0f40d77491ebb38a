"""rndf.far_field: the spheres' bound against exact mesh distances (a lower bound, and how
tight), and its derivatives against finite differences."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from composite_fixtures import link_bounds

from rndf.composite_glue import composite_glue
from rndf.far_field import SphereFarField, blend_weight
from rndf.kinematics import KinematicTree
from rndf.robot import RobotDescription
from rndf_training.ground_truth import RobotDistanceField


def _field(preset: str) -> tuple[RobotDescription, SphereFarField]:
    robot = RobotDescription.load(preset)
    tree = KinematicTree.from_urdf(robot.urdf_text, robot.joint_names, robot.link_names)
    return robot, SphereFarField(tree, link_bounds(preset), dtype=torch.float64, device="cpu")


def _samples(robot: RobotDescription, rows: int, radius: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.uniform(robot.joint_limits[:, 0], robot.joint_limits[:, 1], size=(rows, robot.n_joints))
    p = rng.uniform(-radius, radius, size=(rows, 3)) + [0.0, 0.0, radius / 2]
    return q, p


@pytest.mark.parametrize(("preset", "radius"), [("iiwa", 1.5), ("allegro-finger", 0.4)])
def test_the_spheres_bound_is_below_the_exact_distance_and_near_it_far_away(preset, radius):
    robot, field = _field(preset)
    q, p = _samples(robot, 400, radius, seed=0)
    bound = field.distance(torch.as_tensor(q), torch.as_tensor(p)).numpy()  # (N, L)
    exact = RobotDistanceField(robot).signed_distances(q, p[:, None, :])[:, 0, :]  # (N, L)
    assert (bound <= exact + 1e-9).all()
    far = exact > 0.1
    assert far.sum() > 100
    # the overshoot of a link's spheres over its mesh: at most the largest radius
    largest = max(float(s.radii.max()) for s in link_bounds(preset).links.values())
    assert float((exact - bound)[far].max()) < largest


def test_derivatives_match_finite_differences():
    robot, field = _field("allegro-thumb")
    q, p = (torch.as_tensor(x) for x in _samples(robot, 16, 0.4, seed=1))
    out = field.distance_and_derivatives(q, p, wrt_q=True)
    eps = 1e-6
    fd_q = torch.stack([(field.distance(q + eps * e, p) - field.distance(q - eps * e, p)) / (2 * eps)
                        for e in torch.eye(robot.n_joints, dtype=q.dtype)], dim=-1)  # (N, L, m)
    fd_x = torch.stack([(field.distance(q, p + eps * e) - field.distance(q, p - eps * e)) / (2 * eps)
                        for e in torch.eye(3, dtype=q.dtype)], dim=-1)  # (N, L, 3)
    assert torch.allclose(out.dd_dq, fd_q, atol=1e-7)
    assert torch.allclose(out.dd_dx, fd_x, atol=1e-7)


def test_one_configuration_for_every_row_is_walked_once_with_the_same_answer():
    robot, field = _field("iiwa")
    q, p = (torch.as_tensor(x) for x in _samples(robot, 8, 1.5, seed=2))
    shared = q[:1].expand(8, -1)  # stride 0
    a = field.distance_and_derivatives(shared, p, wrt_q=True)
    b = field.distance_and_derivatives(shared.contiguous(), p, wrt_q=True)
    assert torch.allclose(a.d, b.d, atol=1e-15) and torch.allclose(a.dd_dq, b.dd_dq, atol=1e-15)


@pytest.mark.skipif(composite_glue() is None, reason="no C compiler for the compiled far field")
@pytest.mark.parametrize("preset", ["iiwa", "allegro-finger", "allegro-palm"])
@pytest.mark.parametrize("shared", [False, True])
def test_the_compiled_pass_gives_the_torch_answer(preset, shared):
    """float32 on the CPU: rndf.composite_glue's compiled far field against the torch pass (the
    same spheres, walk and derivatives, to float32 rounding; it walks in double)."""
    robot = RobotDescription.load(preset)
    tree = KinematicTree.from_urdf(robot.urdf_text, robot.joint_names, robot.link_names)
    field = SphereFarField(tree, link_bounds(preset), dtype=torch.float32, device="cpu")
    q, p = (torch.as_tensor(x, dtype=torch.float32) for x in _samples(robot, 64, 1.0, seed=3))
    q = q[:1].expand(64, -1) if shared else q
    compiled = field.distance_and_derivatives(q, p, wrt_q=True)
    values = field.distance(q, p)
    field.compiled = False
    plain = field.distance_and_derivatives(q, p, wrt_q=True)
    assert torch.allclose(compiled.d, plain.d, atol=2e-6) and torch.equal(values, compiled.d)
    assert torch.allclose(compiled.dd_dx, plain.dd_dx, atol=2e-6)
    assert compiled.dd_dq.shape == plain.dd_dq.shape == (64, robot.n_links, robot.n_joints)
    assert torch.allclose(compiled.dd_dq, plain.dd_dq, atol=1e-5)


def test_the_blend_weight_is_smooth_and_saturates():
    a = torch.tensor([0.0, 0.025, 0.05, 0.2], dtype=torch.float64)
    w, dw = blend_weight(a, 0.05)
    assert w.tolist() == [0.0, 0.5, 1.0, 1.0]
    assert dw[0] == 0 and dw[2] == 0 and dw[3] == 0 and float(dw[1]) == pytest.approx(30.0)


def test_links_without_spheres_are_refused():
    robot = RobotDescription.load("allegro-finger")
    tree = KinematicTree.from_urdf(robot.urdf_text, robot.joint_names, robot.link_names)
    bounds = link_bounds("allegro-thumb")
    with pytest.raises(ValueError, match="no spheres for links"):
        SphereFarField(tree, bounds, dtype=torch.float64, device="cpu")
