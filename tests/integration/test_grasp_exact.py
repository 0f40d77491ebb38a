"""rndf-grasp end to end on the exact backend: IK starts reach their palm poses, a power
grasp of a sphere on the table is planned, judged collision-free by exact geometry and held
in PyBullet; an object out of reach is refused naming it."""

from __future__ import annotations

import numpy as np
import pytest

from rndf_grasp import OutOfReach, PlannerConfig, plan_grasp, scene_from_dict
from rndf_grasp.hand import PALM, object_offset
from rndf_grasp.ik import approach_targets, lift_configuration, solve_palm_ik

pytestmark = pytest.mark.slow

SCENE = {
    "units": "m",
    "object": {"shape": "sphere", "radius": 0.04, "position": [0.6, 0.05, 0.041], "mass": 0.1},
    "obstacles": [{"shape": "box", "size": [0.05, 0.05, 0.12], "position": [0.6, -0.2, 0.06]}],
    "table": {"height": 0.0, "center": [0.65, 0.0], "size": [0.7, 1.0]},
}


@pytest.fixture(scope="module")
def exact():
    from rndf_grasp.exact import ExactBackend

    return ExactBackend()


def test_ik_reaches_the_palm_targets(exact):
    targets = approach_targets(np.array([0.6, 0.05, 0.05]), object_offset("power", 0.04))
    palm = list(exact.link_names).index(PALM)
    q, residual = solve_palm_ik(exact, targets[:2], np.r_[np.zeros(7), np.full(16, 0.2)], palm_index=palm)
    assert residual.max() < 0.003
    poses, _ = exact.kinematics_batch(q)
    for t, target in enumerate(targets[:2]):
        np.testing.assert_allclose(poses[t, palm, :3, 3], target.position, atol=0.003)
        assert np.trace(poses[t, palm, :3, :3].T @ target.rotation) > 3 - 0.01  # within ~5 degrees
    lifted = lift_configuration(exact, q[0], palm_index=palm)
    rise = exact.kinematics(lifted)[0][palm, :3, 3] - poses[0, palm, :3, 3]
    assert abs(rise[2] - 0.1) < 0.003 and np.linalg.norm(rise[:2]) < 0.03


def test_power_grasp_of_a_sphere(exact):
    from rndf_grasp.judge import ExactJudge
    from rndf_grasp.physics import physics_check

    scene = scene_from_dict(SCENE)
    # two restarts: with one (from the mirrored diagonal start) the lift test's closing
    # throws the sphere off the table, a failure mode docs/grasp/README.md describes; with
    # two, held
    result = plan_grasp(exact, scene, "power", PlannerConfig(restarts=2, max_iterations=60))
    assert result.feasible and result.calls > 0
    verdict = ExactJudge(exact).judge(scene, "power", result.q)
    assert verdict.collision_free, verdict.summary()
    assert verdict.penetration <= 0.005 and verdict.contacts_within > 0.1, verdict.summary()
    palm = list(exact.link_names).index(PALM)
    q_lift = lift_configuration(exact, result.q, palm_index=palm)
    held = physics_check(scene, "power", result.q, q_lift, exact.joint_names, exact.upper)
    assert held.held and held.lift > 0.08, held


def test_an_object_out_of_reach_is_refused(exact):
    far = scene_from_dict(
        {**SCENE, "object": {**SCENE["object"], "position": [1.6, 0.0, 0.05]}, "table": None}
    )
    with pytest.raises(
        OutOfReach, match=r"^object: its centre \[1\.6, 0\.0, 0\.05\] m is .* beyond its reach"
    ):
        plan_grasp(exact, far, "power")


def test_exact_closest_distances_and_finite_difference_jacobians(exact):
    rng = np.random.default_rng(0)
    q = np.r_[0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0, np.full(16, 0.3)]
    poses = exact.kinematics(q)[0]
    cloud = (poses[:, :3, 3][None] + rng.normal(0, 0.06, (20, len(poses), 3))).reshape(-1, 3)  # (20 L, 3)
    (result,) = exact.closest(q, [cloud])
    full = exact.link_distances(poses, cloud)  # (N, L)
    np.testing.assert_allclose(result.d, full.min(axis=0), atol=1e-12)
    targets = cloud[result.index]  # (L, 3): each link's closest point, held fixed
    step = 1e-5
    for j in (1, 3, 9, 20):  # arm joints and hand joints
        dq = np.zeros_like(q)
        dq[j] = step
        plus = exact.link_distances(exact.kinematics(q + dq)[0], targets).diagonal()
        minus = exact.link_distances(exact.kinematics(q - dq)[0], targets).diagonal()
        central = (plus - minus) / (2 * step)
        # forward differences with a 1e-4 rad step on a faceted mesh: within 1 cm/rad of central ones
        np.testing.assert_allclose(result.jacobian[:, j], central, atol=1e-2)
        assert result.jacobian[:, j] @ central > 0.999 * np.linalg.norm(central) * np.linalg.norm(
            result.jacobian[:, j]
        )


def test_the_table_is_a_half_space_for_the_link_origins(exact):
    """Every link origin above the table top at q = 0 must stay above it (a constraint row each,
    its gradient the kinematics' dz/dq): an arm bent down through the top is infeasible even
    where no table point lies near its links."""
    from rndf_grasp.planner import PlanningProblem, _Evaluation

    config = PlannerConfig()
    problem = PlanningProblem.build(scene_from_dict(SCENE), "power", exact.link_names, config)
    evaluation = _Evaluation(exact, problem, config)
    q = np.clip(np.zeros(len(exact.joint_names)), exact.lower, exact.upper)  # the hand's limits
    rest, _ = exact.kinematics(q)
    assert list(evaluation.above_table) == list(np.flatnonzero(rest[:, 2, 3] > 1e-6))
    assert 0 not in evaluation.above_table  # the base sits on the table's plane
    q[1], q[3] = 1.5, -1.5  # shoulder and elbow bent forward and down: the wrist under the top
    poses, _ = exact.kinematics(q)
    rows = len(evaluation.above_table)
    evaluation.at(q)
    heights = evaluation.g[-rows:] * evaluation.scale
    np.testing.assert_allclose(heights, poses[evaluation.above_table, 2, 3] - SCENE["table"]["height"])
    assert heights.min() < -0.05 and not evaluation.feasible
    evaluation.gradients(q)
    h = 1e-6
    fd = np.stack([(exact.kinematics(q + h * e)[0][evaluation.above_table, 2, 3]
                    - exact.kinematics(q - h * e)[0][evaluation.above_table, 2, 3]) / (2 * h)
                   for e in np.eye(len(q))], axis=1)  # (rows, m)
    np.testing.assert_allclose(evaluation.G[-rows:] * evaluation.scale, fd, atol=1e-6)
