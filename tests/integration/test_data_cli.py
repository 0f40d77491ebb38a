"""``rndf-train data`` / ``stats``: sharding, manifest, resume, reproducibility, errors."""

from __future__ import annotations

import json
import re
import shutil
import time

import numpy as np
import pytest

from rndf_training.cli import main
from rndf_training.dataset import Dataset

SMALL = ["--configs", "6", "--shard-size", "2", "--points-per-link", "4", "--quiet"]


def _arrays(path):
    return Dataset(path).load()


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "iiwa"
    assert main(["data", "--robot", "iiwa", "--seed", "3", "--out", str(out), "--workers", "1",
                 *SMALL]) == 0
    return out


def test_layout_and_manifest(dataset_dir):
    manifest = json.loads((dataset_dir / "manifest.json").read_text())
    assert manifest["complete"] and manifest["n_configs"] == 6 and manifest["n_samples"] == 6 * 32
    assert manifest["robot"]["link_names"][0] == "lbr_iiwa_link_0"
    assert len(manifest["robot"]["urdf_sha256"]) == 64
    assert manifest["sampler"]["points_per_link"] == 4 and manifest["seed"] == 3
    assert [s["configs"] for s in manifest["shards"]] == [[0, 2], [2, 4], [4, 6]]
    assert set(manifest["shards"][0]["files"]["sdf"]) == {"shape", "dtype", "sha256"}
    stats = manifest["statistics"]
    assert 0 < stats["inside_fraction"] < 1 and len(stats["per_link"]) == 8
    a = _arrays(dataset_dir)
    assert a["q"].shape == (6, 7) and a["points"].shape == (6, 32, 3) and a["sdf"].shape == (6, 32, 8)
    assert a["sdf"].dtype == np.float32
    # shards are memory-mapped on read
    shard = next(Dataset(dataset_dir).shards())
    assert isinstance(shard["sdf"], np.memmap)


def test_labels_are_exact_for_stored_inputs(dataset_dir, iiwa):
    from rndf_training.ground_truth import RobotDistanceField

    a = _arrays(dataset_dir)
    exact = RobotDistanceField(iiwa).signed_distances(a["q"].astype(float), a["points"].astype(float))
    np.testing.assert_allclose(a["sdf"], exact, atol=1e-7)


def test_resume_regenerates_only_missing_or_corrupt_shards(dataset_dir, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(dataset_dir, copy)
    before = _arrays(dataset_dir)
    shutil.rmtree(copy / "shards" / "shard-00001")
    with open(copy / "shards" / "shard-00002" / "points.npy", "r+b") as f:
        f.seek(-4, 2)
        f.write(b"\x00\x00\x80\x7f")
    args = ["data", "--robot", "iiwa", "--seed", "3", "--out", str(copy), "--workers", "1", *SMALL]
    started = time.perf_counter()
    assert main(args) == 0
    wall = time.perf_counter() - started
    out = capsys.readouterr().out
    assert "2 generated, 1 reused" in out
    # the shards' time and the command's, each named (the second is at least the first)
    shards, total = map(float, re.search(r"generating them ([\d.]+) s .* ([\d.]+) s in all", out).groups())
    assert shards <= total and total >= wall - 0.1
    after = _arrays(copy)
    for name in before:
        np.testing.assert_array_equal(before[name], after[name])
    assert main(args) == 0
    assert "0 generated, 3 reused" in capsys.readouterr().out


def test_a_complete_dataset_is_left_untouched_and_a_second_generator_waits(dataset_dir):
    """Re-running on a complete dataset does not rewrite its manifest (so a training that
    reads it meanwhile never sees it incomplete); a run that finds the directory's lock
    held waits for it."""
    import threading

    from rndf_training.dataset import _generation_lock

    manifest = dataset_dir / "manifest.json"
    before = (manifest.read_bytes(), manifest.stat().st_mtime_ns)
    args = ["data", "--robot", "iiwa", "--seed", "3", "--out", str(dataset_dir), "--workers", "1", *SMALL]
    assert main(args) == 0
    assert (manifest.read_bytes(), manifest.stat().st_mtime_ns) == before
    done = threading.Event()
    with _generation_lock(dataset_dir):
        runner = threading.Thread(target=lambda: (main(args), done.set()))
        runner.start()
        assert not done.wait(1.0)  # blocked on the lock
    runner.join(60)
    assert done.is_set() and manifest.read_bytes() == before[0]


def test_other_settings_in_same_directory_are_refused(dataset_dir, capsys):
    code = main(["data", "--robot", "iiwa", "--seed", "4", "--out", str(dataset_dir), *SMALL])
    assert code == 2
    assert "other settings (seed)" in capsys.readouterr().err


def test_parallel_workers_give_the_same_dataset(dataset_dir, tmp_path):
    out = tmp_path / "parallel"
    assert main(["data", "--robot", "iiwa", "--seed", "3", "--out", str(out), "--workers", "2",
                 *SMALL]) == 0
    a, b = _arrays(dataset_dir), _arrays(out)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])


def test_stats_command(dataset_dir, capsys):
    assert main(["stats", str(dataset_dir)]) == 0
    out = capsys.readouterr().out
    assert "inside the robot" in out and "lbr_iiwa_joint_7" in out
    assert main(["stats", str(dataset_dir), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["n_samples"] == 192


@pytest.mark.parametrize("args, message", [
    (["data", "--robot", "ur5", "--configs", "2", "--out", "X"],
     "known presets: allegro, allegro-finger, allegro-palm, allegro-thumb, iiwa, iiwa-allegro"),
    (["data", "--robot", "missing.urdf", "--configs", "2", "--out", "X"], "URDF file not found"),
    (["data", "--configs", "0", "--out", "X"], "n_configs must be >= 1"),
    (["data", "--configs", "2", "--points-per-link", "0", "--out", "X"], "points_per_link"),
    (["stats", "nowhere"], "is not a dataset"),
])
def test_bad_input_is_a_clear_error(args, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(args) == 2
    assert message in capsys.readouterr().err


def test_incomplete_dataset_is_refused(dataset_dir, tmp_path):
    copy = tmp_path / "incomplete"
    shutil.copytree(dataset_dir, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    (copy / "manifest.json").write_text(json.dumps({**manifest, "complete": False}))
    with pytest.raises(ValueError, match="did not finish"):
        Dataset(copy)
