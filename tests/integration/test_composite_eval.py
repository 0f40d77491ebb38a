"""``rndf-train eval`` on a composite description, against exact ground truth of the whole
system (a dataset of the iiwa-allegro preset): every link's figures, the Jacobian over all 23
joints against finite differences, the record written into the description, and a composite
that is not the dataset's robot refused."""

from __future__ import annotations

import json

import pytest
from composite_fixtures import write_composite

from rndf.checkpoint import CheckpointError
from rndf_training.cli import main
from rndf_training.evaluate import EvalConfig, evaluate_checkpoint


@pytest.fixture(scope="module")
def system_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("system") / "data"
    assert main(["data", "--robot", "iiwa-allegro", "--configs", "6", "--points-per-link", "2",
                 "--shard-size", "6", "--seed", "3", "--out", str(out), "--workers", "1", "--quiet"]) == 0
    return out


def test_eval_covers_every_link_and_joint_and_records(system_data, tmp_path, capsys):
    path = write_composite(tmp_path)
    assert main(["eval", "--model", str(path), "--data", str(system_data), "--out", str(tmp_path / "eval"),
                 "--jacobian-samples", "6", "--iso-configs", "0", "--threads", "1", "--record"]) == 0
    report = json.loads((tmp_path / "eval" / "report.json").read_text())
    links = [row["link"] for row in report["distance"]["per_link"]]
    assert len(links) == 29 and links[8] == "palm_link" and links[-1] == "link_15.0_tip"
    assert report["model"]["network"]["arch"] == "composite"
    assert report["jacobian"]["samples"] > 0
    recorded = json.loads(path.read_text())["evaluation"]
    assert recorded["rmse_m"] > 0 and recorded["num_samples"] == 6 * 29 * 2
    assert "recorded the figures" in capsys.readouterr().out


def test_a_composite_with_another_mount_is_not_the_datasets_robot(system_data, tmp_path):
    path = write_composite(tmp_path)
    data = json.loads(path.read_text())
    data["hand_mount"]["xyz"] = [0.0, 0.0, 0.2]
    path.write_text(json.dumps(data))
    with pytest.raises(CheckpointError, match="link poses differ"):
        evaluate_checkpoint(path, system_data, device="cpu",
                            config=EvalConfig(jacobian_samples=0, iso_configs=0))
