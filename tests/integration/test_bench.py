"""``rndf-bench``: a tiny quick-like run on a tiny data set with random checkpoints writes its
three files with every section, and bad arguments are refused with exit code 2."""

from __future__ import annotations

import json

import pytest
from matplotlib.image import imread

from rndf.checkpoint import RobotInfo
from rndf_server.testing import make_checkpoint
from rndf_training.bench import accuracy, main
from rndf_training.cli import main as train_main


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    # q within the joint limits: the random checkpoints record no widened range, and the server
    # refuses a q beyond the range a model was trained on
    out = tmp_path_factory.mktemp("bench") / "data"
    assert (
        train_main(
            [
                "data",
                "--configs",
                "4",
                "--points-per-link",
                "4",
                "--shard-size",
                "4",
                "--seed",
                "3",
                "--limit-expansion",
                "0",
                "--out",
                str(out),
                "--workers",
                "1",
                "--quiet",
            ]
        )
        == 0
    )
    return out


@pytest.fixture(scope="module")
def models(tmp_path_factory, iiwa):
    robot = RobotInfo.from_description(iiwa)
    folder = tmp_path_factory.mktemp("models")
    return [
        make_checkpoint(
            folder / f"k{k}.safetensors", model_id=f"bench-k{k}", robot=robot, k=k, weight_gain=1.5, seed=k
        )
        for k in (32, 64)
    ]


def test_a_tiny_run_writes_table_json_and_plot(tiny_data, models, tmp_path):
    out = tmp_path / "results"
    argv = [
        "--data",
        str(tiny_data),
        "--models",
        *map(str, models),
        "--out",
        str(out),
        "--quick",
        "--batches",
        "1,7,64",
        "--threads",
        "1",
        "--exact-samples",
        "10",
        "--min-time",
        "0.005",
        "--latency-requests",
        "3",
    ]
    assert main(argv) == 0
    results = json.loads((out / "results.json").read_text())
    assert results["meta"]["n_samples"] == 64 and results["meta"]["quick"] is True

    timing = results["models"]["timing"]
    keys = {(r["model_id"], r["method"], r["output"], r["batch"]) for r in timing}
    for model_id in ("bench-k32", "bench-k64"):
        for method in ("eager", "fast"):
            for output in ("values", "values+jacobian"):
                assert {(model_id, method, output, b) for b in (1, 7, 64)} <= keys
    assert all(r["us_per_sample"] > 0 and r["device"] == "cpu" for r in timing)

    for a in results["models"]["agreement"]:
        assert a["fast_path"] == "FastRNDF"
        assert a["values_max_abs_diff_m"] <= 1e-5 and a["dd_dq_max_rel_diff"] <= 1e-4
    acc = {(a["method"], a["model"]) for a in results["models"]["accuracy"]}
    assert len(acc) == 4  # eager and fast, two models
    for a in results["models"]["accuracy"]:
        assert a["samples"] == 64 and a["n"] == 64 * 8 and a["rmse_m"] > 0

    exact = {m["method"]: m for m in results["exact"]["methods"]}
    assert "python-fcl (convex hull, GJK)" in exact and "python-fcl (mesh, BVH)" in exact
    for m in exact.values():
        assert m["samples"] == 10 and m["links"] == 8 and m["us_per_sample"] > m["fk_us_per_sample"] > 0
    # the mesh BVH is exact outside and never negative: its error is all in the sign
    mesh = exact["python-fcl (mesh, BVH)"]
    assert mesh["rmse_unsigned_m"] < 1e-5

    grpc = results["grpc"]
    modes = {(r["model_id"], r["mode"], r["configs"], r["points"], r["jacobian"]) for r in grpc["requests"]}
    assert ("bench-k32", "paired", 1, 1, False) in modes and ("bench-k64", "paired", 64, 1, True) in modes
    cloud = [r for r in grpc["requests"] if r["mode"] == "cloud" and r["configs"] == 1]
    assert cloud and all(r["latency_p50_ms"] > 0 and r["requests"] == 3 for r in cloud)
    # the server's own time per call, from its metrics: part of the client's latency
    assert all(0 < r["server_handler_mean_ms"] < max(r["latency_p99_ms"], r["latency_p50_ms"]) for r in cloud)
    assert max(grpc["max_abs_diff_vs_in_process_m"].values()) <= 1e-5
    assert 0 < grpc["rss_mb"]["VmRSS"] <= grpc["rss_mb"]["VmHWM"]
    assert sorted(grpc["models"]) == ["bench-k32", "bench-k64"]

    targets = {t["target"]: t for t in results["targets"]}
    assert any("server RSS" in name for name in targets)
    assert all(t["passed"] for name, t in targets.items() if "fast vs" in name)

    markdown = (out / "results.md").read_text()
    for heading in (
        "RNDF in process",
        "Fast path against the eager model",
        "Accuracy against the exact labels",
        "Through gRPC",
        "Targets",
    ):
        assert f"## {heading}" in markdown
    assert "python-fcl (convex hull, GJK)" in markdown
    # the accuracy table names its sample and each RMSE; these checkpoints record no evaluation
    assert f"On this run's 64 (q, p) samples, drawn with seed 0 from `{tiny_data}`" in markdown
    assert "| RMSE all (mm) | close RMSE, pooled (mm) | far RMSE, pooled (mm) |" in markdown
    assert "recorded evaluation" not in markdown
    assert "the server's handler (`rndf_request_seconds`" in markdown
    image = imread(out / "time_per_sample.png")
    assert image.shape[0] > 100 and image.shape[1] > 100


def test_bad_arguments_exit_2(tiny_data, models, tmp_path, capsys):
    assert main(["--data", str(tiny_data), "--models", str(tmp_path / "none.safetensors")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["--data", str(tiny_data), "--models", str(models[0]), "--batches", "1,x"]) == 2
    assert main(["--data", str(tmp_path), "--models", str(models[0]), "--out", str(tmp_path / "o")]) == 2
    assert "not a dataset" in capsys.readouterr().err


def test_accuracy_counts_sign_errors():
    import numpy as np

    truth = np.array([[-0.01, 0.2], [0.05, -0.3]])
    pred = np.array([[0.01, 0.2], [0.05, -0.3]])
    a = accuracy(pred, truth)
    assert a["sign_errors"] == 1 and a["samples"] == 2 and a["n"] == 4
    assert a["max_abs_error_m"] == pytest.approx(0.02)
    assert a["rmse_far_m"] == pytest.approx(0.0) and a["rmse_close_m"] == pytest.approx(0.02 / np.sqrt(2))
