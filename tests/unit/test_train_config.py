"""The default model id of a training run (rndf_training.train.config.default_model_id)."""

from __future__ import annotations

from pathlib import Path

import pytest

from rndf_training.train import TrainConfig
from rndf_training.train.config import default_model_id


@pytest.mark.parametrize(
    ("config", "out", "expected"),
    [
        (TrainConfig(), "runs/k64", "iiwa-rndf-k64-k64"),  # the README's fit command
        (TrainConfig(k=128), "runs/k128/", "iiwa-rndf-k128-k128"),
        (TrainConfig(arch="njsdf"), "runs/baseline", "iiwa-njsdf-baseline"),
        (TrainConfig(), "runs/iiwa-rndf-k64-lr3e-3", "iiwa-rndf-k64-lr3e-3"),  # named for it already
        (TrainConfig(), "runs/iiwa-rndf-k64", "iiwa-rndf-k64-iiwa-rndf-k64"),  # never the bare prefix
        (TrainConfig(), "runs/my run #2", "iiwa-rndf-k64-my-run-2"),
        (TrainConfig(), ".", "iiwa-rndf-k64-" + Path.cwd().name),
    ],
)
def test_default_model_id_comes_from_the_run_directory(config, out, expected):
    assert default_model_id("iiwa", config, out) == expected


def test_no_default_id_is_a_bundled_models_id():
    from rndf.bundled import bundled_model_dir
    from rndf.checkpoint import read_metadata

    bundled = {read_metadata(p)["model_id"] for p in bundled_model_dir().glob("*.safetensors")}
    assert bundled  # iiwa-rndf-k64, iiwa-rndf-k128
    for k in (64, 128):
        for out in ("runs/k64", "runs/k128", "runs/iiwa-rndf-k64", "runs/iiwa-rndf-k128", "runs/x"):
            assert default_model_id("iiwa", TrainConfig(k=k), out) not in bundled
