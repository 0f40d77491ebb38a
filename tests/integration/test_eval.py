"""``rndf-train eval``: a perfect model scores zero error, the CLI writes its four files,
and a wrong robot, a missing model or a bad dataset are refused with exit code 2."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from matplotlib.image import imread

from rndf.checkpoint import Checkpoint, CheckpointError, RobotInfo, load_checkpoint, save_checkpoint
from rndf.networks import NetworkConfig, build_network
from rndf_training import evaluate
from rndf_training.cli import main
from rndf_training.dataset import Dataset, DatasetError

FAST = ["--threads", "1", "--chunk-size", "4096"]


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "data"
    assert main(["data", "--configs", "12", "--points-per-link", "4", "--shard-size", "6",
                 "--seed", "5", "--out", str(out), "--workers", "1", "--quiet"]) == 0
    return out


def _save(robot_info, path, seed=0, dataset=None):
    torch.manual_seed(seed)
    network = build_network(NetworkConfig(n_joints=len(robot_info.joint_names),
                                          n_links=len(robot_info.link_names)))
    return save_checkpoint(Checkpoint(network=network, model_id="test-rndf", model_version="0.0.1",
                                      robot=robot_info, dataset=dataset or {}), path)


@pytest.fixture(scope="module")
def model(tmp_path_factory, iiwa):
    return _save(RobotInfo.from_description(iiwa), tmp_path_factory.mktemp("model") / "m.safetensors")


class LookupNet(torch.nn.Module):
    """Returns the dataset's exact label for every (q, p) it has seen: a perfect model."""

    def __init__(self, dataset: Dataset):
        super().__init__()
        a = dataset.load(("q", "points", "sdf"))
        C, P = a["points"].shape[:2]
        keys = np.concatenate([np.repeat(a["q"], P, axis=0), a["points"].reshape(C * P, 3)], axis=1)
        self.table = {k.tobytes(): v for k, v in zip(keys.astype(np.float32), a["sdf"].reshape(C * P, -1))}
        self.n_links = a["sdf"].shape[-1]

    def forward(self, q, p):
        rows = torch.cat([q, p], dim=1).numpy().astype(np.float32)
        return torch.from_numpy(np.stack([self.table[r.tobytes()] for r in rows]))


def test_perfect_model_scores_zero_error(tiny_data):
    dataset = Dataset(tiny_data)
    metrics, timing = evaluate.evaluate_distances(LookupNet(dataset), dataset,
                                                  config=evaluate.EvalConfig(chunk_size=50))
    assert metrics["n_samples"] == timing["samples"] == 12 * 32
    assert metrics["pooled"]["rmse_close_mm"] == 0 and metrics["pooled"]["rmse_far_mm"] == 0
    assert metrics["max_abs_error_mm"] == 0
    assert all(r["accuracy"] == 1.0 and r["rmse_close_mm"] == 0 for r in metrics["per_link"])
    assert metrics["min_over_links"]["accuracy"] == 1.0
    assert metrics["pooled"]["n_close"] + metrics["pooled"]["n_far"] == 12 * 32 * 8
    assert timing["samples_per_s"] > 0


def test_jacobian_samples_are_seeded_and_in_band(tiny_data):
    dataset = Dataset(tiny_data)
    q, p, sdf = evaluate.select_jacobian_samples(dataset, 30, seed=3)
    q2, _, _ = evaluate.select_jacobian_samples(dataset, 30, seed=3)
    assert q.shape == (30, 7) and p.shape == (30, 3) and sdf.shape == (30, 8)
    np.testing.assert_array_equal(q, q2)
    a = np.abs(sdf)
    assert ((a > 0.002) & (a <= 0.1)).any(axis=1).all()


def test_cli_end_to_end(tiny_data, model, capsys):
    assert main(["eval", "--model", str(model), "--data", str(tiny_data), "--iso-configs", "1",
                 "--iso-resolution", "16", "--jacobian-samples", "20", *FAST]) == 0
    out_dir = model.with_name("m-eval")  # default: next to the model
    printed = capsys.readouterr().out
    assert "| lbr_iiwa_link_7 |" in printed and "**mean of links**" in printed
    for name in ("report.md", "report.json", "error_per_link.png", "isosurface.png"):
        assert (out_dir / name).is_file()
        assert f"wrote {out_dir / name}" in printed
    for name in ("error_per_link.png", "isosurface.png"):
        image = imread(out_dir / name)
        assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100
    report = json.loads((out_dir / "report.json").read_text())
    assert report["model"]["parameters"] == 95098 and report["model"]["network"]["arch"] == "rndf"
    assert report["dataset"]["n_samples"] == 12 * 32 and report["dataset"]["seed"] == 5
    assert len(report["dataset"]["manifest_sha256"]) == 64
    assert len(report["distance"]["per_link"]) == 8
    assert report["jacobian"]["samples"] == 20 and report["jacobian"]["pairs"] > 0
    assert report["jacobian"]["per_link"][0]["pairs"] == 0  # the base link does not move
    assert len(report["isosurface"]) == 1 and report["isosurface"][0]["resolution"] == 16
    assert report["isosurface"][0]["inside_fraction_exact"] > 0
    assert report["timing"]["samples_per_s"] > 0 and report["paper_table_i"]["parameters"] == 95098
    assert set(report["files"]) == {"report_md", "report_json", "error_per_link_png", "isosurface_png"}
    md = (out_dir / "report.md").read_text()
    assert md.startswith("# Evaluation of test-rndf 0.0.1") and "## Jacobian" in md
    assert "target" not in md.lower() and "met" not in md.split()  # no verdict unless --targets


def test_cli_targets_judges_only_when_asked_and_only_a_model_in_range(tiny_data, model, tmp_path, capsys):
    out = tmp_path / "ev"
    assert main(["eval", "--model", str(model), "--data", str(tiny_data), "--out", str(out),
                 "--iso-configs", "0", "--jacobian-samples", "0", "--targets", *FAST]) == 0
    printed = capsys.readouterr().out
    md = (out / "report.md").read_text()
    report = json.loads((out / "report.json").read_text())
    close = report["distance"]["mean_of_links"]["rmse_close_mm"]
    assert close > 10  # an untrained network: far off
    for text in (printed, md):
        assert "## This project's targets (--targets)" in text
        assert f"not judged: the close RMSE (mean of links) is {close:.2f} mm, above 10 mm" in text
        assert " met" not in text


def test_cli_json_without_robot_checks(tiny_data, model, tmp_path, capsys):
    out = tmp_path / "ev"
    assert main(["eval", "--model", str(model), "--data", str(tiny_data), "--out", str(out),
                 "--iso-configs", "0", "--jacobian-samples", "0", "--json", *FAST]) == 0
    text = capsys.readouterr().out
    report = json.loads(text[:text.rindex("}") + 1])
    assert report["jacobian"] is None and report["isosurface"] == []
    assert sorted(p.name for p in out.iterdir()) == ["error_per_link.png", "report.json", "report.md"]


def test_wrong_robot_is_refused(tiny_data, model, tmp_path, capsys):
    info = load_checkpoint(model).robot
    other = _save(dataclasses.replace(info, urdf_sha256="0" * 64, urdf_text=""), tmp_path / "o.safetensors")
    assert main(["eval", "--model", str(other), "--data", str(tiny_data), *FAST]) == 2
    err = capsys.readouterr().err
    assert "rndf-train eval: error:" in err and "was made for robot 'iiwa'" in err
    renamed = _save(dataclasses.replace(info, link_names=tuple(f"x{i}" for i in range(8))),
                    tmp_path / "r.safetensors")
    assert main(["eval", "--model", str(renamed), "--data", str(tiny_data), *FAST]) == 2
    assert "links" in capsys.readouterr().err


def test_installed_urdf_must_match_the_checkpoint(tiny_data, model, iiwa, monkeypatch):
    class Installed:  # stands in for RobotDescription without reloading the meshes
        @staticmethod
        def load(spec, geometry=None):
            return iiwa

    monkeypatch.setattr(evaluate.loading, "RobotDescription", Installed)
    ckpt = load_checkpoint(model)
    assert evaluate.load_robot_for(ckpt) is iiwa
    stale = dataclasses.replace(ckpt, robot=dataclasses.replace(ckpt.robot, urdf_sha256="f" * 64))
    with pytest.raises(CheckpointError, match="was trained on ffffffffffff"):
        evaluate.load_robot_for(stale)
    with pytest.raises(DatasetError, match="was made for robot"):
        evaluate.check_dataset_matches(stale, Dataset(tiny_data))


def test_missing_files_are_refused(tiny_data, model, tmp_path, capsys):
    assert main(["eval", "--model", str(tmp_path / "none.safetensors"), "--data", str(tiny_data)]) == 2
    assert "model not found" in capsys.readouterr().err
    assert main(["eval", "--model", str(model), "--data", str(tmp_path / "nodata")]) == 2
    assert "is not a dataset" in capsys.readouterr().err
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    assert main(["eval", "--model", str(bad), "--data", str(tiny_data)]) == 2
    assert "not a readable safetensors file" in capsys.readouterr().err


def test_training_data_is_flagged(tiny_data, model, tmp_path, capsys):
    info = load_checkpoint(model).robot
    dataset = Dataset(tiny_data)
    cases = [({"manifest_sha256": dataset.manifest_sha256, "seed": 5}, False, "THE TRAINING SET"),
             ({"manifest_sha256": "0" * 64, "seed": 5}, True, "SAME SEED AS THE TRAINING SET"),
             ({"manifest_sha256": "0" * 64, "seed": 6}, True, "held out (not the training set)")]
    for i, (record, held_out, text) in enumerate(cases):
        path = _save(info, tmp_path / f"t{i}.safetensors", dataset=record)
        assert main(["eval", "--model", str(path), "--data", str(tiny_data), "--iso-configs", "0",
                     "--jacobian-samples", "0", *FAST]) == 0
        assert text in capsys.readouterr().out
        report = json.loads((tmp_path / f"t{i}-eval" / "report.json").read_text())
        assert report["dataset"]["held_out"] is held_out


def test_record_writes_served_accuracy(tiny_data, model, tmp_path):
    import shutil

    from rndf_client import DistanceClient
    from rndf_server import ServerConfig, run_server

    recorded = tmp_path / "models" / "m.safetensors"
    recorded.parent.mkdir()
    shutil.copy(model, recorded)
    assert main(["eval", "--model", str(recorded), "--data", str(tiny_data), "--out",
                 str(tmp_path / "ev"), "--iso-configs", "0", "--jacobian-samples", "0", "--record",
                 *FAST]) == 0
    report = json.loads((tmp_path / "ev" / "report.json").read_text())
    evaluation = load_checkpoint(recorded).evaluation
    assert evaluation["rmse_m"] == pytest.approx(report["distance"]["pooled"]["rmse_mm"] * 1e-3)
    assert evaluation["num_samples"] == 12 * 32
    config = ServerConfig(address="127.0.0.1:0", model_dir=recorded.parent, torch_threads=1)
    with run_server(config) as server, DistanceClient(f"127.0.0.1:{server.port}") as client:
        accuracy = client.get_model().accuracy
    assert accuracy.rmse == pytest.approx(evaluation["rmse_m"])
    assert accuracy.mae == pytest.approx(report["distance"]["pooled"]["mae_mm"] * 1e-3)
    assert 0 < accuracy.mae <= accuracy.rmse
    assert accuracy.num_samples == 12 * 32
    assert accuracy.extra["lbr_iiwa_link_7_rmse_close_m"] == pytest.approx(
        evaluation["lbr_iiwa_link_7_rmse_close_m"])
