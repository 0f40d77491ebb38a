"""scripts/ship_bundled_model.py: a tiny run shipped into temporary model and report folders,
and the refusals that protect a bundled model."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from rndf.checkpoint import Checkpoint, RobotInfo, load_checkpoint, read_metadata, save_checkpoint
from rndf.networks import NetworkConfig, build_network
from rndf_training.cli import main as rndf_train

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "ship_bundled_model.py"


@pytest.fixture(scope="module")
def ship():
    spec = importlib.util.spec_from_file_location("ship_bundled_model", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("ship")
    data, run = root / "data", root / "run"
    assert rndf_train(["data", "--configs", "16", "--points-per-link", "4", "--shard-size", "8",
                       "--seed", "3", "--out", str(data), "--workers", "1", "--quiet"]) == 0
    assert rndf_train(["fit", "--data", str(data), "--out", str(run), "--epochs", "2",
                       "--batch-size", "64", "--warmup-steps", "2", "--val-fraction", "0.2",
                       "--quiet", "--threads", "1",
                       "--model-id", "iiwa-rndf-k64"]) == 0  # as scripts/train_bundled_models.sh names it
    return data, run


def _folders(tmp_path):
    return {name: tmp_path / name for name in ("models", "reports")}


def _ship_args(data, run, folders):
    return ["64", "--run", str(run), "--data", str(data), "--models-dir", str(folders["models"]),
            "--reports-dir", str(folders["reports"]),
            "--threads", "1", "--eval-args", "--iso-configs 0 --jacobian-samples 10 --chunk-size 4096"]


def test_ships_a_run_and_prints_its_figures(ship, tiny_run, tmp_path, capfd):
    data, run = tiny_run
    folders = _folders(tmp_path)
    folders["models"].mkdir()
    assert ship.main(_ship_args(data, run, folders)) == 0

    bundled = folders["models"] / "iiwa-rndf-k64.safetensors"
    assert load_checkpoint(bundled).model_id == "iiwa-rndf-k64"
    assert read_metadata(bundled)["evaluation"]["num_samples"] > 0  # recorded for the server
    assert (folders["reports"] / "iiwa-rndf-k64" / "report.json").exists()
    for name, record in ship.TRAINING_RECORDS.items():
        assert (folders["reports"] / "iiwa-rndf-k64" / record).read_bytes() == (run / name).read_bytes()
    assert not (folders["reports"] / "iiwa-rndf-k64" / "state.pt").exists()  # states stay in the run
    out = capfd.readouterr().out
    assert "iiwa-rndf-k64 1.0.0, link 6 close points" in out  # the recess table ran
    assert "model version 1.0.0 (was" not in out  # nothing was bundled before
    assert "stage: epochs 1-2" in out and "close RMSE by link" in out

    # Shipping the same weights again is allowed (a re-evaluation) and compares with the last.
    assert ship.main(_ship_args(data, run, folders)) == 0
    out = capfd.readouterr().out
    assert "model version 1.0.0 (was 1.0.0)" in out and "+0.0 %" in out
    assert "stage: no epochs beyond the committed log's 2" in out


def test_a_run_from_scratch_is_a_stage_of_all_its_epochs(ship):
    committed = [{"epoch": "1", "train_rmse_mm": "9.0"}, {"epoch": "2", "train_rmse_mm": "5.0"}]
    resumed = committed + [{"epoch": "3", "train_rmse_mm": "4.0"}]
    fresh = [{"epoch": "1", "train_rmse_mm": "7.0"}, {"epoch": "2", "train_rmse_mm": "3.0"},
             {"epoch": "3", "train_rmse_mm": "2.0"}]
    assert ship.continued_epochs(committed, resumed) == 2
    assert ship.continued_epochs(committed, fresh) == 0
    assert ship.continued_epochs([], fresh) == 0
    assert ship.continued_epochs(committed, committed[:1]) == 0  # a shorter log continues nothing


def _save(path, model_id, version, seed, iiwa):
    torch.manual_seed(seed)
    network = build_network(NetworkConfig(n_joints=7, n_links=8))
    return save_checkpoint(Checkpoint(network=network, model_id=model_id, model_version=version,
                                      robot=RobotInfo.from_description(iiwa)), path)


def test_refuses_another_model_a_reused_version_and_a_missing_run(ship, iiwa, tmp_path):
    bundled = _save(tmp_path / "bundled.safetensors", "iiwa-rndf-k64", "1.2.0", 0, iiwa)
    with pytest.raises(ship.ShipError, match="model id 'other'"):
        ship.check_shippable(_save(tmp_path / "a.safetensors", "other", "1.3.0", 1, iiwa), bundled,
                             "iiwa-rndf-k64")
    with pytest.raises(ship.ShipError, match=r"version 1\.2\.0 is already bundled"):
        ship.check_shippable(_save(tmp_path / "b.safetensors", "iiwa-rndf-k64", "1.2.0", 1, iiwa),
                             bundled, "iiwa-rndf-k64")
    with pytest.raises(ship.ShipError, match="no best checkpoint"):
        ship.check_shippable(tmp_path / "none.safetensors", bundled, "iiwa-rndf-k64")
    # A new version, or the same weights under the same version, may be shipped.
    ship.check_shippable(_save(tmp_path / "c.safetensors", "iiwa-rndf-k64", "1.3.0", 1, iiwa), bundled,
                         "iiwa-rndf-k64")
    ship.check_shippable(_save(tmp_path / "d.safetensors", "iiwa-rndf-k64", "1.2.0", 0, iiwa), bundled,
                         "iiwa-rndf-k64")


def test_a_missing_run_exits_2_and_copies_nothing(ship, tmp_path, capsys):
    folders = _folders(tmp_path)
    assert ship.main(_ship_args(tmp_path, tmp_path / "none", folders)) == 2
    assert "no best checkpoint" in capsys.readouterr().err
    assert not any(folder.exists() for folder in folders.values())


def test_the_run_defaults_to_rndf_runs(ship, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("RNDF_RUNS", str(tmp_path / "elsewhere"))
    folders = _folders(tmp_path)
    args = _ship_args(tmp_path, tmp_path / "unused", folders)
    del args[1:3]  # no --run
    assert ship.main(args) == 2
    assert f"{tmp_path / 'elsewhere' / 'iiwa-rndf-k64' / 'best.safetensors'}: no best checkpoint" in (
        capsys.readouterr().err)
