"""The sampler: kinds, counts, ranges, determinism, settings."""

from __future__ import annotations

import numpy as np
import pytest

from rndf_training.ground_truth import RobotDistanceField
from rndf_training.sampler import KIND_CODES, Sampler, SamplerConfig


@pytest.fixture(scope="module")
def iiwa_sampler(iiwa):
    field = RobotDistanceField(iiwa)
    return Sampler(iiwa, SamplerConfig(), field.links), field


def test_counts_follow_the_mix():
    assert SamplerConfig().counts_per_link() == {"surface": 11, "inside": 5, "near": 5, "far": 4}
    counts = SamplerConfig(points_per_link=7, fraction_far=0).counts_per_link()
    assert sum(counts.values()) == 7 and counts["far"] == 0


@pytest.mark.parametrize("kwargs, message", [
    ({"points_per_link": 0}, "points_per_link"),
    ({"fraction_inside": -0.1}, "fractions"),
    ({"surface_band": float("nan")}, "surface_band"),
    ({"workspace": (0, 0, 0, 1, 1)}, "workspace"),
    ({"workspace": (1, 0, 0, 0, 1, 1)}, "workspace"),
])
def test_bad_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        SamplerConfig(**kwargs)


def test_settings_round_trip():
    config = SamplerConfig(points_per_link=9, workspace=(-1, -1, 0, 1, 1, 1))
    assert SamplerConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="unknown sampler settings"):
        SamplerConfig.from_dict({**config.to_dict(), "colour": 1})


def test_points_are_where_their_kind_says(iiwa, iiwa_sampler):
    sampler, field = iiwa_sampler
    block = sampler.sample(40, np.random.default_rng(0))
    assert block.q.shape == (40, 7) and block.points.shape == (40, 200, 3)
    assert block.points.dtype == np.float32
    d = field.signed_distances(block.q.astype(float), block.points.astype(float))  # (C, P, L)
    own = np.take_along_axis(d, block.source_link[..., None].astype(int), axis=-1)[..., 0]
    kind = block.kind
    assert (own[kind == KIND_CODES["inside"]] < 1e-6).all()
    band = sampler.config.surface_band
    assert (np.abs(own[kind == KIND_CODES["surface"]]) <= band + 1e-6).all()
    far = block.points[kind == KIND_CODES["far"]]
    lo, hi = sampler.workspace
    assert (far >= lo - 1e-6).all() and (far <= hi + 1e-6).all()
    inside_fraction = (d.min(-1) < 0).mean()
    assert 0.35 < inside_fraction < 0.65
    counts = np.bincount(block.source_link.reshape(-1), minlength=8)
    assert (counts == 40 * 25).all()


def test_same_seed_same_samples(iiwa_sampler):
    sampler, _ = iiwa_sampler
    a = sampler.sample(3, np.random.default_rng(42))
    b = sampler.sample(3, np.random.default_rng(42))
    c = sampler.sample(3, np.random.default_rng(43))
    assert np.array_equal(a.points, b.points) and np.array_equal(a.q, b.q)
    assert not np.array_equal(a.points, c.points)
