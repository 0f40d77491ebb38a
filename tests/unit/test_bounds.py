"""rndf.bounds.fit_spheres: the spheres hold the hull, and a flat part gets a grid of them."""

from __future__ import annotations

import numpy as np

from rndf.bounds import fit_spheres


def _box(size: tuple[float, float, float], turn: float) -> np.ndarray:
    corners = np.array(np.meshgrid(*[(-s / 2, s / 2) for s in size], indexing="ij")).reshape(3, -1).T
    c, s = np.cos(turn), np.sin(turn)
    rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return corners @ rotation.T + [0.01, -0.02, 0.03]


def _hull_samples(vertices: np.ndarray, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    weights = rng.dirichlet(np.ones(len(vertices)) * 0.3, size=n)  # reaches the corners and faces
    return weights @ vertices


def test_a_plate_is_held_by_a_grid_of_smaller_spheres():
    plate = _box((0.10, 0.09, 0.02), turn=0.4)
    spheres = fit_spheres(plate, max_spheres=6)
    one = np.linalg.norm(plate - plate.mean(axis=0), axis=1).max()  # the single sphere's radius
    assert len(spheres.radii) > 1
    assert spheres.radii.max() < 0.6 * one
    assert (spheres.distance(plate) <= 1e-12).all()
    assert (spheres.distance(_hull_samples(plate, 5000, 0)) <= 1e-12).all()


def test_a_rod_gets_slabs_and_a_cube_one_sphere():
    rod = _box((0.30, 0.03, 0.03), turn=1.0)
    spheres = fit_spheres(rod, max_spheres=6)
    assert len(spheres.radii) >= 3 and (spheres.distance(_hull_samples(rod, 5000, 1)) <= 1e-12).all()
    cube = _box((0.05, 0.05, 0.05), turn=0.2)
    assert len(fit_spheres(cube).radii) == 1
