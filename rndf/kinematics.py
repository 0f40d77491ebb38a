"""Batched forward kinematics of a URDF's joint tree in torch: link poses and geometric Jacobians.

Every pass of a composite model needs link poses for each of its samples (the mount link for
the hand's frames, every link for the far field's bounding spheres), thousands of rows at a
time, on the CPU or CUDA. pytorch-kinematics walks its general tree with per-joint transforms
and costs tens of milliseconds per thousand rows; this walks the tree once per pass with one
constant product per joint:

- a revolute (or continuous) joint with unit axis a (in the joint's frame) rotates by
  R(a, q) = A Rz(q) A^T, A a fixed rotation taking z to a, so a link's pose
  T_child = T_parent O R(a, q) is (T_parent O A) Rz(q) A^T: the A^T joins the next joint's
  constant, and the joint itself turns two columns of the pose by q (elementwise);
- a prismatic joint translates along a: (T_parent O A) Tz(q) A^T, a shift of the last column;
- a fixed joint is its origin, folded into the next constant.

So each link keeps a *turned* pose P (its true pose is P A^T) and each joint's frame (P before
the joint's motion, z its axis) gives the geometric Jacobian: a point x attached at or below
the joint moves by w_j x (x - o_j) per radian (revolute) or w_j per metre (prismatic).

    tree = KinematicTree.from_urdf(urdf_text, joint_names, ["link_a", "link_b"])
    tree = tree.to(dtype=torch.float32, device="cuda")
    fk = tree.forward(q)                         # q (k, m)
    fk.poses                                     # (k, L, 4, 4) the links' poses, root frame
    tree.point_jacobian(fk, x, link)             # (k, 3, m) dx/dq of points x (k, 3) on links (k,)

The reference in the tests is ``rndf.robot.RobotDescription.forward_kinematics``
(pytorch-kinematics).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from rndf.meshes import origin_matrix

__all__ = ["KinematicTree", "Kinematics", "Walk"]

_MOVING = ("revolute", "continuous", "prismatic")
# KinematicTree.walk(): the joints' constants (J, 4, 4), parents, q columns and prismatic flags;
# the links' joints and constants (L, 4, 4)
Walk = tuple[Tensor, tuple[int, ...], tuple[int, ...], tuple[bool, ...], tuple[int, ...], Tensor]


@dataclass(frozen=True)
class _Joint:
    """One moving joint of the walk: the constant before it, its kind and its q column."""

    parent: int  # index of the turned pose it follows: -1 the root, else a joint's index
    constant: Tensor  # (4, 4): from the parent's turned pose to this joint's frame (z its axis)
    prismatic: bool
    column: int  # its column of q
    coefficients: tuple[tuple[float, ...], ...]  # the constant's rows 0-2 as floats (``_times``)


@dataclass(frozen=True)
class _Link:
    """A requested link: the joint whose turned pose it follows (-1: the root) and the
    constant after it."""

    after: int
    constant: Tensor  # (4, 4)
    identity: bool  # constant is the identity (skip the product)
    coefficients: tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class Kinematics:
    """One pass's forward kinematics of k samples, rows last (what elementwise consumers such
    as ``rndf.far_field`` want: every axis-of-3 slice is a contiguous row of k values):
    ``columns`` (L, 4, 3, k), each link's pose as its rotation's x, y, z columns and its
    translation, in the root's frame; ``joint_axes`` and ``joint_origins`` (m, 3, k), each
    moving joint's axis w and origin o (in q's column order). ``poses`` (k, L, 4, 4),
    ``axes`` and ``origins`` (k, m, 3) are the same in the rows-first layout."""

    columns: Tensor
    joint_axes: Tensor
    joint_origins: Tensor

    @property
    def poses(self) -> Tensor:
        """(k, L, 4, 4) link frame -> root frame."""
        links, k = self.columns.shape[0], self.columns.shape[3]
        poses = self.columns.new_zeros((k, links, 4, 4))
        poses[:, :, :3] = self.columns.permute(3, 0, 2, 1)  # [k, l, i, j] = columns[l, j, i, k]
        poses[:, :, 3, 3] = 1.0
        return poses

    @property
    def axes(self) -> Tensor:
        return self.joint_axes.permute(2, 0, 1)  # (k, m, 3)

    @property
    def origins(self) -> Tensor:
        return self.joint_origins.permute(2, 0, 1)  # (k, m, 3)


class KinematicTree:
    """The links ``link_names`` of a URDF's joint tree as functions of q (columns
    ``joint_names``: every moving joint on the way from the root to those links, and only
    those or others of the tree)."""

    def __init__(self, joints: list[_Joint], links: list[_Link], ancestors: Tensor, prismatic: Tensor,
                 joint_names: tuple[str, ...], link_names: tuple[str, ...], root: str) -> None:
        self._joints = joints  # in walk order: every joint's parent comes before it
        self._links = links
        self.ancestors = ancestors  # (L, m) bool: joint j moves link l
        self.prismatic = prismatic  # (m,) bool: the joint is prismatic (else revolute)
        self.joint_names = joint_names
        self.link_names = link_names
        self.root = root

    def walk(self) -> Walk:
        """The whole walk as the compiled passes read it (``rndf.composite_glue``), float64 CPU:
        the joints' constants (J, 4, 4), each joint's parent (-1: the root), q column and whether
        it is prismatic; each link's joint (-1: the root) and constant after it (L, 4, 4)."""
        constants = (torch.stack([j.constant for j in self._joints]) if self._joints
                     else torch.zeros((0, 4, 4), dtype=torch.float64))
        links = (torch.stack([link.constant for link in self._links]) if self._links
                 else torch.zeros((0, 4, 4), dtype=torch.float64))
        return (constants.detach().to("cpu", torch.float64), tuple(j.parent for j in self._joints),
                tuple(j.column for j in self._joints), tuple(j.prismatic for j in self._joints),
                tuple(link.after for link in self._links), links.detach().to("cpu", torch.float64))

    def serial_walk(self) -> tuple[Tensor, tuple[int, ...], tuple[bool, ...], Tensor] | None:
        """The walk to this tree's one link where it is a chain of joints, each after the one
        before (an arm to its mount link): the joints' constants (J, 4, 4), their q columns and
        whether each is prismatic, and the link's constant after the last (4, 4), float64 CPU
        (``rndf.composite_glue``'s walk). None for several links or a branching walk."""
        if len(self._links) != 1 or any(j.parent != i - 1 for i, j in enumerate(self._joints)):
            return None
        link = self._links[0]
        if link.after != len(self._joints) - 1:
            return None
        constants = (torch.stack([j.constant for j in self._joints]) if self._joints
                     else torch.zeros((0, 4, 4), dtype=torch.float64))
        return (constants.detach().to("cpu", torch.float64), tuple(j.column for j in self._joints),
                tuple(j.prismatic for j in self._joints), link.constant.detach().to("cpu", torch.float64))

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @classmethod
    def from_urdf(cls, urdf_text: str, joint_names: Sequence[str] | None = None,
                  link_names: Sequence[str] | None = None) -> KinematicTree:
        """The tree of a URDF's text. ``joint_names``: q's columns (default: the moving joints
        on the way to the links, root to leaf, in the URDF's order); ``link_names``: the links
        whose poses ``forward`` returns (default: every link)."""
        root_element = ET.fromstring(urdf_text)
        links_in_file = [link.attrib["name"] for link in root_element.findall("link")]
        by_child: dict[str, ET.Element] = {}
        for joint in root_element.findall("joint"):
            child, parent = joint.find("child"), joint.find("parent")
            if child is None or parent is None:
                raise ValueError(f"joint {joint.attrib.get('name')!r} has no parent or child link")
            by_child[child.attrib["link"]] = joint
        roots = [name for name in links_in_file if name not in by_child]
        if len(roots) != 1:
            raise ValueError(f"the URDF must have one root link, found {roots}")
        wanted = tuple(links_in_file if link_names is None else link_names)
        for name in wanted:
            if name not in links_in_file:
                raise ValueError(f"link {name!r} is not a link of the URDF (links: {links_in_file})")

        def path(link: str) -> list[ET.Element]:  # the joints from the root down to link
            joints = []
            while link in by_child:
                joints.append(by_child[link])
                link = by_child[link].find("parent").attrib["link"]  # type: ignore[union-attr]
            return joints[::-1]

        paths = {name: path(name) for name in wanted}
        moving_in_order: list[str] = []
        for joint in root_element.findall("joint"):
            name = joint.attrib["name"]
            if joint.attrib.get("type") in _MOVING and any(joint in p for p in paths.values()):
                moving_in_order.append(name)
        names = tuple(moving_in_order if joint_names is None else joint_names)
        column = {name: i for i, name in enumerate(names)}
        if len(column) != len(names):
            raise ValueError(f"joint names repeat: {list(names)}")

        joints: list[_Joint] = []
        walked: dict[str, tuple[int, Tensor]] = {}  # link -> (its joint index or -1, pending constant)
        links: list[_Link] = []
        ancestors = torch.zeros((len(wanted), len(names)), dtype=torch.bool)
        prismatic = torch.zeros(len(names), dtype=torch.bool)

        def walk(link: str) -> tuple[int, Tensor]:
            """The turned pose link follows (a joint index, -1 the root) and the constant from
            it to the link's true frame."""
            if link in walked:
                return walked[link]
            if link not in by_child:
                walked[link] = (-1, torch.eye(4, dtype=torch.float64))
                return walked[link]
            joint = by_child[link]
            parent_index, pending = walk(joint.find("parent").attrib["link"])  # type: ignore[union-attr]
            origin = joint.find("origin")
            attributes = origin.attrib if origin is not None else {}
            xyz = [float(v) for v in attributes.get("xyz", "0 0 0").split()]
            rpy = [float(v) for v in attributes.get("rpy", "0 0 0").split()]
            constant = pending @ torch.as_tensor(origin_matrix(xyz, rpy), dtype=torch.float64)
            kind, name = joint.attrib.get("type", ""), joint.attrib["name"]
            if kind == "fixed":
                walked[link] = (parent_index, constant)
            elif kind in _MOVING:
                if name not in column:
                    raise ValueError(f"joint {name!r} moves link {link!r} but is not one of q's "
                                     f"columns {list(names)}")
                axis_element = joint.find("axis")
                axis = torch.tensor([float(v) for v in (axis_element.attrib.get("xyz", "1 0 0")
                                                         if axis_element is not None else "1 0 0").split()],
                                    dtype=torch.float64)
                if axis.shape != (3,) or not bool(torch.isfinite(axis).all()) or float(axis.norm()) == 0:
                    raise ValueError(f"joint {name!r} has a bad axis {axis.tolist()}")
                align = torch.eye(4, dtype=torch.float64)
                align[:3, :3] = _z_to(axis / axis.norm())
                joint_constant = constant @ align
                joints.append(_Joint(parent_index, joint_constant, kind == "prismatic", column[name],
                                     _coefficients(joint_constant)))
                prismatic[column[name]] = kind == "prismatic"
                walked[link] = (len(joints) - 1, align.T.contiguous())
            else:
                raise ValueError(f"joint {name!r} is {kind!r}: the kinematics take revolute, continuous, "
                                 "prismatic and fixed joints")
            return walked[link]

        for index, name in enumerate(wanted):
            after, constant = walk(name)
            identity = bool(torch.equal(constant, torch.eye(4, dtype=torch.float64)))
            links.append(_Link(after, constant, identity, _coefficients(constant)))
            for joint in paths[name]:
                if joint.attrib.get("type") in _MOVING:
                    ancestors[index, column[joint.attrib["name"]]] = True
        return cls(joints, links, ancestors, prismatic, names, wanted, roots[0])

    def to(self, *, dtype: torch.dtype, device: torch.device | str) -> KinematicTree:
        joints = [_Joint(j.parent, j.constant.to(dtype=dtype, device=device), j.prismatic, j.column,
                         j.coefficients) for j in self._joints]
        links = [_Link(link.after, link.constant.to(dtype=dtype, device=device), link.identity,
                       link.coefficients) for link in self._links]
        return KinematicTree(joints, links, self.ancestors.to(device), self.prismatic.to(device),
                             self.joint_names, self.link_names, self.root)

    def forward(self, q: Tensor) -> Kinematics:
        """q (k, m) -> the links' poses and the joints' axes and origins (``Kinematics``)."""
        if q.ndim != 2 or q.shape[1] != self.n_joints:
            raise ValueError(f"q must be (k, {self.n_joints}) (joints {list(self.joint_names)}), "
                             f"got {tuple(q.shape)}")
        if self._joints and (q.dtype != self._joints[0].constant.dtype
                             or q.device != self._joints[0].constant.device):
            raise ValueError(f"q is {q.dtype} on {q.device}, the kinematics "
                             f"{self._joints[0].constant.dtype} on {self._joints[0].constant.device}: "
                             "use .to(dtype=..., device=...)")
        k = q.shape[0]
        rows = q.T  # (m, k): a joint's values as one row
        ones = q.new_ones((1, k))
        zeros = q.new_zeros((1, k))
        # a pose as its four columns, (3, k) each (rows last): the rotation's x, y, z and the translation
        identity = (torch.cat([ones, zeros, zeros]), torch.cat([zeros, ones, zeros]),
                    torch.cat([zeros, zeros, ones]), q.new_zeros((3, k)))
        turned: list[tuple[Tensor, ...]] = []  # per joint: its pose after its motion, axis still z
        frames: list[tuple[Tensor, ...] | None] = [None] * self.n_joints  # per q column: before the motion
        for joint in self._joints:
            base = identity if joint.parent < 0 else turned[joint.parent]
            frame = _times(base, joint.coefficients)  # z the joint's axis, origin on it
            frames[joint.column] = frame
            value = rows[joint.column, None]  # (1, k)
            x, y, z, t = frame
            if joint.prismatic:
                turned.append((x, y, z, t + value * z))
            else:
                c, s = torch.cos(value), torch.sin(value)
                turned.append((c * x + s * y, c * y - s * x, z, t))
        columns: list[Tensor] = []
        for link in self._links:
            base = identity if link.after < 0 else turned[link.after]
            columns.extend(base if link.identity else _times(base, link.coefficients))
        stacked = (torch.stack(columns).view(len(self._links), 4, 3, k) if columns
                   else q.new_zeros((0, 4, 3, k)))
        filled = [identity if f is None else f for f in frames]  # None: a column moving none of the links
        axes = torch.stack([f[2] for f in filled]) if filled else q.new_zeros((0, 3, k))
        origins = torch.stack([f[3] for f in filled]) if filled else q.new_zeros((0, 3, k))
        return Kinematics(stacked, axes, origins)

    def point_jacobian(self, fk: Kinematics, points: Tensor, link: Tensor | int) -> Tensor:
        """dx/dq (k, 3, m) of points x (k, 3), root frame, rigidly attached to ``link`` (an index
        into ``link_names``, or (k,) one per row): w_j x (x - o_j) for the revolute joints that
        move the link, w_j for the prismatic ones, 0 for the others."""
        mask = self.ancestors[link]  # (m,) for one link, (k, m) for one per row
        if mask.ndim == 1:
            mask = mask.expand(points.shape[0], -1)
        velocity = torch.linalg.cross(fk.axes, points[:, None, :] - fk.origins, dim=2)  # (k, m, 3)
        if bool(self.prismatic.any()):
            velocity = torch.where(self.prismatic[None, :, None], fk.axes, velocity)
        jacobian: Tensor = (velocity * mask[:, :, None].to(points.dtype)).transpose(1, 2)
        return jacobian

    def geometric_jacobian(self, fk: Kinematics, point: Tensor, link: int) -> Tensor:
        """(k, 6, m): the linear velocity of ``point`` (k, 3) attached to ``link`` (rows 0-2),
        then the link's angular velocity (rows 3-5), per unit of each joint."""
        mask = self.ancestors[link].to(point.dtype)  # (m,)
        angular = fk.axes * (mask * (~self.prismatic).to(point.dtype))[None, :, None]  # (k, m, 3)
        return torch.cat([self.point_jacobian(fk, point, link), angular.transpose(1, 2)], dim=1)


def _coefficients(constant: Tensor) -> tuple[tuple[float, ...], ...]:
    """A constant (4, 4) as Python floats, rows 0-2."""
    return tuple(tuple(float(v) for v in row) for row in constant[:3].tolist())


def _times(pose: tuple[Tensor, ...], constant: tuple[tuple[float, ...], ...]) -> tuple[Tensor, ...]:
    """A pose's columns (x, y, z, t; (3, k) each) times a constant transform (rows 0-2 of a 4 x 4,
    as floats): column j of the product is sum_l pose_l C[l][j], plus t for j = 3. Elementwise,
    skipping the zeros and ones of the constant (most URDF origins turn by right angles): a
    (k x 4, 4) x (4, 4) product runs at a fraction of the arithmetic's speed on the CPU."""
    out = []
    for j in range(4):
        total: Tensor | None = pose[3] if j == 3 else None
        for row in range(3):
            coefficient = constant[row][j]
            if coefficient == 0.0:
                continue
            term = (pose[row] if coefficient == 1.0 else -pose[row] if coefficient == -1.0
                    else pose[row] * coefficient)
            total = term if total is None else total + term
        out.append(pose[0] * 0.0 if total is None else total)
    return tuple(out)


def _z_to(axis: Tensor) -> Tensor:
    """(3, 3) a rotation taking the z axis to the unit ``axis`` (3,), float64."""
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    cos = float(axis @ z)
    if cos > 1 - 1e-12:
        return torch.eye(3, dtype=torch.float64)
    if cos < -1 + 1e-12:  # a half turn about x
        return torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    turn = torch.linalg.cross(z, axis)
    turn = turn / turn.norm()
    angle = math.acos(max(-1.0, min(1.0, cos)))
    # Rodrigues: cos I + sin [turn]x + (1 - cos) turn turn^T
    x, y, w = (float(v) for v in turn)
    cross = torch.tensor([[0.0, -w, y], [w, 0.0, -x], [-y, x, 0.0]], dtype=torch.float64)
    return (math.cos(angle) * torch.eye(3, dtype=torch.float64) + math.sin(angle) * cross
            + (1 - math.cos(angle)) * torch.outer(turn, turn))

