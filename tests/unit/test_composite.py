"""The composite model (rndf.composite): its kinematics against the exact system URDF, its
Jacobians against finite differences of its own forward (the arm joints' columns of hand links
included), the closest link's gradient against the full Jacobian, and what loading refuses."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from composite_fixtures import HAND_BOX, finite_differences, robot_info, write_checkpoint, write_composite

from rndf.checkpoint import CheckpointError
from rndf.composite import CompositeDescription, load_composite
from rndf.composite_glue import composite_glue
from rndf.robot import RobotDescription


@pytest.fixture(scope="module")
def composite_path(tmp_path_factory) -> Path:
    return write_composite(tmp_path_factory.mktemp("composite"))


@pytest.fixture(scope="module")
def composite64(composite_path):
    return load_composite(composite_path, dtype=torch.float64)


def configurations(composite, n: int, seed: int = 0) -> torch.Tensor:
    limits = np.array(composite.robot.joint_limits)
    rng = np.random.default_rng(seed)
    return torch.as_tensor(rng.uniform(limits[:, 0], limits[:, 1], size=(n, composite.n_joints)))


def points_near_links(composite, q: torch.Tensor, seed: int = 1) -> torch.Tensor:
    """One point per configuration, 2-5 cm from a random link's origin (hand links included)."""
    rng = np.random.default_rng(seed)
    poses = composite.link_poses(q)  # (B, L, 4, 4)
    links = rng.integers(0, composite.n_links, size=q.shape[0])
    offset = torch.as_tensor(rng.uniform(-0.05, 0.05, size=(q.shape[0], 3)))
    return poses[torch.arange(q.shape[0]), links, :3, 3] + offset


def test_names_order_and_kinematics_match_the_system_urdf(composite64):
    system = RobotDescription.load("iiwa-allegro")
    assert composite64.robot.joint_names == system.joint_names  # 7 arm joints, then joint_0.0..15.0
    assert composite64.robot.link_names == system.link_names  # 8 arm links, then the hand's 21
    assert (composite64.n_joints, composite64.n_links) == (23, 29)
    q = configurations(composite64, 6)
    error = (composite64.link_poses(q) - system.forward_kinematics(q)).abs().max()
    assert float(error) < 1e-6  # the URDF origins are written to 12 significant digits


def test_jacobians_match_finite_differences_of_the_forward(composite64):
    q = configurations(composite64, 8)
    p = points_near_links(composite64, q)
    d, dd_dq, dd_dp = composite64.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    assert torch.allclose(d, composite64.distance(q, p), rtol=0, atol=1e-12)
    fd_q, fd_p = finite_differences(composite64, q, p)
    assert float((dd_dq - fd_q).norm() / fd_q.norm()) < 1e-4
    assert float((dd_dp - fd_p).norm() / fd_p.norm()) < 1e-4
    hand_on_arm = fd_q[:, 8:, :7]  # the arm joints' effect on hand links, through the mount
    assert float(hand_on_arm.norm()) > 0
    assert float((dd_dq[:, 8:, :7] - hand_on_arm).norm() / hand_on_arm.norm()) < 1e-4
    # a hand link's distance does not depend on another chain's joints
    index_links, thumb_joints = slice(9, 14), slice(19, 23)
    assert float(dd_dq[:, index_links, thumb_joints].abs().max()) == 0.0


def test_closest_link_gradient_is_the_full_jacobians_row(composite64):
    q = configurations(composite64, 16, seed=3)
    p = points_near_links(composite64, q, seed=4)
    d, dd_dq, dd_dp = composite64.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    closest = composite64.min_distance_and_gradient(q, p, wrt_q=True, wrt_p=True)
    rows = torch.arange(q.shape[0])
    assert torch.equal(closest.link, d.argmin(dim=1))
    assert torch.allclose(closest.dd_dq, dd_dq[rows, closest.link], atol=1e-12)
    assert torch.allclose(closest.dd_dp, dd_dp[rows, closest.link], atol=1e-12)
    given = torch.full((q.shape[0],), 20, dtype=torch.int64)  # a middle-finger link for every row
    chosen = composite64.min_distance_and_gradient(q, p, wrt_q=True, link=given)
    assert torch.allclose(chosen.dd_dq, dd_dq[rows, 20], atol=1e-12)


def test_a_configuration_shared_by_every_point_is_computed_once_with_the_same_answer(composite64):
    q = configurations(composite64, 1)
    p = points_near_links(composite64, q.expand(32, -1).contiguous(), seed=5)
    shared = q.expand(32, -1)  # row stride 0, as a cloud's samples arrive
    a = composite64.distance_and_jacobian(shared, p, wrt_q=True, wrt_p=True)
    b = composite64.distance_and_jacobian(shared.contiguous(), p, wrt_q=True, wrt_p=True)
    for x, y in zip(a, b, strict=True):
        assert torch.allclose(x, y, rtol=0, atol=1e-12)


@pytest.mark.skipif(composite_glue() is None, reason="no C compiler for the compiled composite glue")
@pytest.mark.parametrize(("wrt_q", "wrt_p"), [(True, True), (True, False), (False, True)])
@pytest.mark.parametrize("layout", ["rows", "shared", "columns"])
def test_the_compiled_glue_gives_the_torch_assembly(composite_path, wrt_q, wrt_p, layout):
    """float32 on the CPU: the compiled passes (rndf.composite_glue: the hand's frames, the
    assembly) and the torch kinematics and assembly give one answer, every element of it (zeros
    where a link does not move with a joint included)."""
    composite = load_composite(composite_path)  # float32
    q = configurations(composite, 1 if layout == "shared" else 64, seed=7).float()
    # one configuration broadcast to every row (a cloud), or q column-major (a transposed array)
    q = {"rows": q, "shared": q.expand(64, -1), "columns": q.T.contiguous().T}[layout]
    p = points_near_links(composite, q.contiguous(), seed=8).float()
    p[:8] += 0.4  # some beyond the hand's boxes: the far field and the band
    compiled = composite.distance_and_jacobian(q, p, wrt_q=wrt_q, wrt_p=wrt_p)
    composite.glue = False
    plain = composite.distance_and_jacobian(q, p, wrt_q=wrt_q, wrt_p=wrt_p)
    for a, b in zip(compiled, plain, strict=True):
        assert (a is None) == (b is None)
        if a is not None:
            assert a.shape == b.shape
            # float32 rounding: the compiled frames are walked in double, torch's in float32 (1e-7 m
            # apart), and three-term sums run in another order (torch may fuse them)
            assert float((a - b).abs().max()) <= 1e-5 * float(b.abs().max())
    if wrt_q:
        assert float(compiled.dd_dq[:, 9:14, 19:23].abs().max()) == 0.0  # index links, thumb joints
        assert float(compiled.dd_dq[:, :8, 7:].abs().max()) == 0.0  # arm links, hand joints
        assert float(compiled.dd_dq[:, 8:, :7].abs().max()) > 0  # hand links move with the arm


def _spheres_distance(composite, q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """(B, L): the distance from p (B, 3) to every link's sphere union, from the system's link
    poses and the checkpoints' link_bounds (the far field's answer, computed independently)."""
    poses = composite.link_poses(q)  # (B, L, 4, 4)
    out = []
    for part in composite.parts:
        names = part.checkpoint.robot.link_names
        for index, name in enumerate(names):
            spheres = part.checkpoint.link_bounds.links[name]
            pose = poses[:, part.link_slice.start + index]
            rotated = torch.as_tensor(spheres.centers) @ pose[:, :3, :3].transpose(1, 2)  # (B, S, 3)
            centers = rotated + pose[:, None, :3, 3]
            gaps = (p[:, None, :] - centers).norm(dim=2) - torch.as_tensor(spheres.radii)
            out.append(gaps.min(dim=1).values)
    return torch.stack(out, dim=1)


def _to_box(part, p_part: torch.Tensor) -> torch.Tensor:
    lower, upper = (torch.tensor(x, dtype=p_part.dtype) for x in (part.domain.lower, part.domain.upper))
    return (p_part - torch.maximum(torch.minimum(p_part, upper), lower)).norm(dim=1)


def test_points_far_beyond_a_parts_box_get_the_spheres_bound(composite64):
    """A point 1 m above the hand is beyond every chain's box and its band: each hand link's
    answer is the distance to the link's bounding spheres (rndf.far_field), not the network."""
    q = configurations(composite64, 4, seed=6)
    hand = composite64.link_poses(q)[:, 8, :3, 3]
    p = hand + torch.tensor([0.0, 0.0, 1.0], dtype=q.dtype)
    d = composite64.distance(q, p)
    want = _spheres_distance(composite64, q, p)
    _, frames, _ = composite64._chain_frames(q, False)
    for chain, frame in zip(composite64.chains, frames, strict=True):
        assert bool((_to_box(chain, composite64._into(frame, p)) > 0.3).all())
        assert torch.allclose(d[:, chain.link_slice], want[:, chain.link_slice], rtol=0, atol=1e-9)
    assert bool((d[:, 8:] > 0.5).all())


def test_without_link_bounds_a_far_point_gets_the_box_bound(tmp_path):
    """Checkpoints that record no spheres: sqrt(a^2 + b^2) in the chain's frame, a the distance
    to the box and b the network at the point's projection on it (a + b where b < 0)."""
    composite = load_composite(write_composite(tmp_path, with_link_bounds=False), dtype=torch.float64)
    q = configurations(composite, 4, seed=6)
    hand = composite.link_poses(q)[:, 8, :3, 3]
    p = hand + torch.tensor([0.0, 0.0, 1.0], dtype=q.dtype)
    d = composite.distance(q, p)
    _, frames, _ = composite._chain_frames(q, False)
    for chain, frame in zip(composite.chains, frames, strict=True):
        assert chain.far_field is None
        p_chain = composite._into(frame, p)
        lower, upper = (torch.tensor(x, dtype=q.dtype) for x in (chain.domain.lower, chain.domain.upper))
        c = torch.maximum(torch.minimum(p_chain, upper), lower)
        b = chain.impl.distance(q[:, chain.joint_index], c)  # (B, L_c)
        a = _to_box(chain, p_chain)[:, None]
        expected = torch.where(b >= 0, torch.sqrt(a**2 + b**2), a + b)
        assert torch.allclose(d[:, chain.link_slice], expected, rtol=1e-12, atol=1e-12)


def test_jacobians_match_finite_differences_inside_in_the_band_and_beyond(composite64):
    """Points around the hand out to 0.3 m: for every chain some rows inside its box, some in
    the band beyond it (the box bound blending into the spheres'), some beyond the band; the
    same for the arm's box with points around the flange reaching beyond it."""
    q = configurations(composite64, 48, seed=11)
    rng = np.random.default_rng(12)
    hand = composite64.link_poses(q)[:, 8, :3, 3]
    p = hand + torch.as_tensor(rng.uniform(-0.3, 0.3, size=(48, 3)))
    p[:8] = torch.as_tensor(rng.uniform(-1.3, 1.3, size=(8, 3))) + torch.tensor([0.0, 0.0, 0.5])
    _, frames, _ = composite64._chain_frames(q, False)
    regions = {"inside": 0, "band": 0, "beyond": 0}
    for chain, frame in zip(composite64.chains, frames, strict=True):
        a = _to_box(chain, composite64._into(frame, p))
        regions["inside"] += int((a == 0).sum())
        regions["band"] += int(((a > 0) & (a < 0.05)).sum())
        regions["beyond"] += int((a >= 0.05).sum())
    assert min(regions.values()) >= 5, regions
    d, dd_dq, dd_dp = composite64.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    assert torch.allclose(d, composite64.distance(q, p), rtol=0, atol=1e-12)
    fd_q, fd_p = finite_differences(composite64, q, p)
    assert float((dd_dq - fd_q).norm() / fd_q.norm()) < 1e-4
    assert float((dd_dp - fd_p).norm() / fd_p.norm()) < 1e-4
    closest = composite64.min_distance_and_gradient(q, p, wrt_q=True, wrt_p=True)
    rows = torch.arange(q.shape[0])
    assert torch.allclose(closest.dd_dq, dd_dq[rows, closest.link], atol=1e-10)
    assert torch.allclose(closest.dd_dp, dd_dp[rows, closest.link], atol=1e-10)


def test_the_system_box_holds_every_link(composite64):
    q = configurations(composite64, 64, seed=7)
    origins = composite64.link_poses(q)[..., :3, 3].reshape(-1, 3)
    box = composite64.domain
    assert bool((origins >= torch.tensor(box.lower, dtype=q.dtype)).all())
    assert bool((origins <= torch.tensor(box.upper, dtype=q.dtype)).all())


def test_the_description_round_trips(composite_path):
    description = CompositeDescription.read(composite_path)
    again = CompositeDescription.from_dict(json.loads(json.dumps(description.to_dict())))
    assert again.to_dict() == description.to_dict()
    assert [c.name for c in description.chains] == ["palm", "index", "middle", "ring", "thumb"]
    # the index, middle and ring fingers are one checkpoint at three mounts
    assert len({c.checkpoint for c in description.chains}) == 3


def _edited(composite_path: Path, tmp_path: Path, edit) -> Path:
    for item in composite_path.parent.iterdir():
        target = tmp_path / item.name
        if item.is_dir():
            target.mkdir(exist_ok=True)
            for inner in item.iterdir():
                (target / inner.name).write_bytes(inner.read_bytes())
        else:
            target.write_bytes(item.read_bytes())
    data = json.loads(composite_path.read_text())
    edit(data, tmp_path)
    path = tmp_path / composite_path.name
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d, root: (root / "chains" / "allegro-thumb.safetensors").unlink(),
     "chain 'thumb': checkpoint 'chains/allegro-thumb.safetensors' not found"),
    (lambda d, root: d["chains"][1].update(checkpoint="chains/allegro-thumb.safetensors"),
     "chain 'index': checkpoint 'chains/allegro-thumb.safetensors' is of robot 'allegro-thumb'"),
    (lambda d, root: d["chains"][2].update(model_joints=["joint_4.0", "joint_5.0", "joint_6.0", "joint_7.0"]),
     "chain 'middle': checkpoint 'chains/allegro-finger.safetensors' has joints"),
    (lambda d, root: d["chains"][0].update(links=["lbr_iiwa_link_7"]),
     "chain 'palm': names ['lbr_iiwa_link_7'] are the arm's"),
    (lambda d, root: d["arm"].update(mount_link="no_such_link"), "mount link 'no_such_link'"),
    (lambda d, root: d.update(colour="red"), "unknown keys ['colour']"),
    (lambda d, root: d["hand_mount"].update(xyz=[0, 0, float("nan")]), "hand_mount.xyz must be three finite"),
    (lambda d, root: (root / "chains" / "allegro-palm.safetensors").write_bytes(b"not a checkpoint"),
     "chain 'palm': checkpoint 'chains/allegro-palm.safetensors' is refused"),
])
def test_a_bad_composite_is_refused_naming_the_chain_and_the_fault(composite_path, tmp_path, edit, message):
    path = _edited(composite_path, tmp_path, edit)
    with pytest.raises(CheckpointError) as raised:
        load_composite(path)
    assert message in str(raised.value)


def test_a_chain_checkpoint_of_another_robot_version_is_refused(composite_path, tmp_path):
    """Same robot name, other URDF (a changed hand): refused by its URDF hash."""
    def edit(data, root):
        info = robot_info("allegro-finger")
        text = info.urdf_text + "<!-- changed -->"
        other = type(info)(**{**info.__dict__, "urdf_text": text,
                              "urdf_sha256": hashlib.sha256(text.encode()).hexdigest()})
        write_checkpoint(root / "chains" / "allegro-finger.safetensors", other, model_id="allegro-finger",
                         domain=HAND_BOX, seed=9)
    path = _edited(composite_path, tmp_path, edit)
    with pytest.raises(CheckpointError, match=r"chain 'index': .* is of robot 'allegro-finger' .* expects"):
        load_composite(path)


@pytest.mark.skipif(composite_glue() is None, reason="no C compiler for the compiled composite glue")
def test_outputs_on_huge_pages_give_the_same_answer(composite_path, monkeypatch):
    """Above rndf.large_arrays' threshold dd/dq and dd/dp are mapped on huge pages: the same
    answer as from torch's allocator (the threshold lowered here so that 64 rows reach it)."""
    import rndf.large_arrays as large_arrays

    composite = load_composite(composite_path)
    q = configurations(composite, 64, seed=9).float()
    p = points_near_links(composite, q, seed=10).float()
    want = composite.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    monkeypatch.setattr(large_arrays, "MMAP_THRESHOLD_BYTES", 1)
    got = composite.distance_and_jacobian(q, p, wrt_q=True, wrt_p=True)
    assert got.dd_dq.untyped_storage().data_ptr() % 4096 == 0  # its own mapping
    for a, b in zip(got, want, strict=True):
        assert torch.equal(a, b)
