"""The exact references: per-sample distances over all links in a Python loop, python-fcl and
coal, each against every link's convex hull (GJK) and its mesh (BVH)."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from rndf_training.bench.samples import accuracy
from rndf_training.bench.settings import Settings
from rndf_training.bench.timing import measure

__all__ = ["bench_exact"]

logger = logging.getLogger(__name__)


def _link_geometry(robot) -> list[dict[str, Any]]:
    import trimesh

    links = []
    for mesh in robot.meshes:
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        hull = tm.convex_hull
        links.append(
            {
                "V": np.ascontiguousarray(mesh.vertices, np.float64),
                "F": np.ascontiguousarray(mesh.faces, np.int64),
                "HV": np.ascontiguousarray(hull.vertices, np.float64),
                "HF": np.ascontiguousarray(hull.faces, np.int64),
            }
        )
    return links


def _fcl_queries(links: list[dict]) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    """python-fcl: per link, a BVH of the mesh and the convex hull (GJK). A point is a
    sphere of radius 1e-9 m moved into each link's frame; signed distance is enabled (the
    hull gives negative penetration inside, the BVH never does)."""
    import fcl

    request = fcl.DistanceRequest(enable_nearest_points=False, enable_signed_distance=True)
    point = fcl.CollisionObject(fcl.Sphere(1e-9), fcl.Transform())
    out = {}
    for kind in ("hull", "mesh"):
        objects = []
        for g in links:
            if kind == "mesh":
                model = fcl.BVHModel()
                model.beginModel(len(g["V"]), len(g["F"]))
                model.addSubModel(g["V"], g["F"])
                model.endModel()
            else:
                faces = np.hstack([np.full((len(g["HF"]), 1), 3), g["HF"]]).ravel()
                model = fcl.Convex(g["HV"], len(g["HF"]), faces)
            objects.append(fcl.CollisionObject(model, fcl.Transform()))

        def query(p_link: np.ndarray, objects=objects) -> np.ndarray:  # (n, L, 3) -> (n, L)
            d = np.empty(p_link.shape[:2])
            for i in range(p_link.shape[0]):
                for j, obj in enumerate(objects):
                    point.setTranslation(p_link[i, j])
                    d[i, j] = fcl.distance(point, obj, request, fcl.DistanceResult())
            return d

        out[kind] = query
    return out


def _coal_queries(links: list[dict]) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    import coal

    request, result = coal.DistanceRequest(), coal.DistanceResult()
    sphere, identity, pose = coal.Sphere(1e-9), coal.Transform3s(), coal.Transform3s()
    out = {}
    for kind in ("hull", "mesh"):
        shapes = []
        for g in links:
            if kind == "mesh":
                model = coal.BVHModelOBBRSS()
                model.beginModel(len(g["F"]), len(g["V"]))
                model.addVertices(g["V"])
                model.addTriangles(g["F"])
                model.endModel()
            else:
                verts = coal.StdVec_Vec3s()
                verts.extend(list(g["HV"]))
                tris = coal.StdVec_Triangle()
                tris.extend([coal.Triangle(int(a), int(b), int(c)) for a, b, c in g["HF"]])
                model = coal.Convex(verts, tris)
            shapes.append(model)

        def query(p_link: np.ndarray, shapes=shapes) -> np.ndarray:
            d = np.empty(p_link.shape[:2])
            for i in range(p_link.shape[0]):
                for j, shape in enumerate(shapes):
                    pose.setTranslation(p_link[i, j])
                    result.clear()
                    d[i, j] = coal.distance(sphere, pose, shape, identity, request, result)
            return d

        out[kind] = query
    return out


def bench_exact(settings: Settings, samples: dict[str, Any], record: Callable[[str], None]) -> dict:
    """Per-sample exact distances over all links in a Python loop (python-fcl, coal)."""
    import torch

    from rndf.robot import RobotDescription

    manifest = samples["dataset"].manifest["robot"]
    try:
        robot = RobotDescription.load(manifest["spec"], geometry=manifest.get("geometry"))
    except Exception as exc:  # a URDF path without its package map, moved files, ...
        return {"skipped": f"cannot load the data set's robot {manifest.get('spec')!r}: {exc}", "methods": []}
    if robot.urdf_sha256 != manifest.get("urdf_sha256"):
        logger.warning("the robot loaded for the exact methods differs from the data set's URDF")
    links = _link_geometry(robot)
    n = min(settings.exact_samples, samples["q"].shape[0])
    q = samples["q"][:n].astype(np.float64)
    p = samples["p"][:n].astype(np.float64)

    def link_frame_points() -> np.ndarray:  # (n, L, 3): p in every link's frame, from FK
        T = robot.forward_kinematics(torch.from_numpy(q)).numpy()  # (n, L, 4, 4)
        offset = p[:, None, :] - T[..., :3, 3]
        return np.einsum("nlji,nlj->nli", T[..., :3, :3], offset)

    t = measure(link_frame_points, min_time=0.0, min_reps=3)
    fk_us = t["median_s"] / n * 1e6
    p_link = link_frame_points()
    backends: dict[str, Callable] = {}
    notes = []
    try:
        backends.update({f"python-fcl {k}": v for k, v in _fcl_queries(links).items()})
    except ImportError:
        notes.append("python-fcl is not installed (pip install 'rndf[bench]')")
    try:
        backends.update({f"coal {k}": v for k, v in _coal_queries(links).items()})
    except ImportError:
        notes.append("coal is not installed (pip install coal)")
    label = {"hull": "convex hull, GJK", "mesh": "mesh, BVH"}
    methods = []
    for key, query in backends.items():
        library, kind = key.rsplit(" ", 1)
        started = time.perf_counter()
        d = query(p_link)
        seconds = time.perf_counter() - started
        row = {
            "method": f"{library} ({label[kind]})",
            "library": library,
            "geometry": kind,
            "samples": n,
            "links": len(links),
            "loop_us_per_sample": seconds / n * 1e6,
            "fk_us_per_sample": fk_us,
            "us_per_sample": seconds / n * 1e6 + fk_us,
            **accuracy(d, samples["sdf"][:n]),
        }
        if kind == "mesh":
            row["rmse_unsigned_m"] = float(np.sqrt(np.mean((np.abs(d) - np.abs(samples["sdf"][:n])) ** 2)))
        methods.append(row)
        record(
            f"{row['method']}: {row['us_per_sample']:.1f} us/sample, "
            f"RMSE {row['rmse_m'] * 1e3:.2f} mm, {row['sign_errors']} sign errors"
        )
    return {"methods": methods, "notes": notes, "fk_us_per_sample": fk_us}
