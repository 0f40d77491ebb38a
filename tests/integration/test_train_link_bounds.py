"""``rndf-train fit`` records the link bounding spheres (rndf.bounds) in its checkpoints."""

from __future__ import annotations

import numpy as np

from rndf.bounds import default_slack
from rndf.checkpoint import load_checkpoint
from rndf_training.cli import main


def test_fit_records_link_bounds(tmp_path, iiwa):
    data, run = tmp_path / "data", tmp_path / "run"
    assert main(["data", "--configs", "20", "--points-per-link", "2", "--shard-size", "20",
                 "--seed", "3", "--out", str(data), "--workers", "1", "--quiet"]) == 0
    assert main(["fit", "--data", str(data), "--out", str(run), "--epochs", "1", "--batch-size", "64",
                 "--warmup-steps", "1", "--val-fraction", "0.1", "--quiet", "--threads", "1"]) == 0
    bounds = load_checkpoint(run / "best.safetensors").link_bounds
    assert bounds is not None and set(bounds.links) == set(iiwa.link_names)
    assert bounds.slack_m == default_slack({})
    for name, mesh in zip(iiwa.link_names, iiwa.meshes, strict=True):
        assert (bounds.links[name].distance(mesh.vertices) <= 0).all()
        assert np.isfinite(bounds.links[name].radii).all()
