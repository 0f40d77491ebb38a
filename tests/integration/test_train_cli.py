"""``rndf-train fit``: a tiny end-to-end training run, resume, and refusals."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from rndf.checkpoint import load_checkpoint
from rndf_training.cli import main


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "data"
    assert main(["data", "--configs", "40", "--points-per-link", "4", "--shard-size", "20",
                 "--seed", "11", "--out", str(out), "--workers", "1", "--quiet"]) == 0
    return out


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


FIT = ["--batch-size", "128", "--warmup-steps", "5", "--lr", "3e-3", "--val-fraction", "0.1",
       "--quiet", "--threads", "1"]


def test_fit_resume_and_checkpoint(tiny_data, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["fit", "--data", str(tiny_data), "--out", str(run), "--epochs", "4", *FIT]) == 0
    rows = _rows(run / "log.csv")
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
    assert float(rows[-1]["val_rmse_mm"]) < float(rows[0]["val_rmse_mm"])  # it learns
    ckpt = load_checkpoint(run / "best.safetensors", expect_robot="iiwa")
    assert ckpt.model_id == "iiwa-rndf-k64-run"  # from the run directory: not the bundled model's id
    assert ckpt.training["config"]["arch"] == "rndf" and ckpt.training["parameters"] == 95098
    assert ckpt.dataset["n_samples"] == 40 * 32
    from rndf_training.dataset import Dataset

    points = torch.from_numpy(Dataset(tiny_data).load(("points",))["points"].reshape(-1, 3))
    assert ckpt.domain is not None  # the training points' box, for the server (rndf.domain)
    assert ckpt.domain.project(points)[1].sum() == 0
    assert ckpt.domain.lower == tuple(points.min(0).values.tolist())

    # Without --resume an existing run is not overwritten.
    assert main(["fit", "--data", str(tiny_data), "--out", str(run), "--epochs", "4", *FIT]) == 2
    assert "--resume" in capsys.readouterr().err
    # With --resume it continues from epoch 4 (a new version may be named for the continued
    # model); changing the architecture is refused.
    assert main(["fit", "--data", str(tiny_data), "--out", str(run), "--epochs", "6", "--resume",
                 "--model-version", "1.1.0", *FIT]) == 0
    rows = _rows(run / "log.csv")
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["epochs_done"] == 6
    if summary["best_epoch"] > 4:
        assert load_checkpoint(run / "best.safetensors").model_version == "1.1.0"
    assert main(["fit", "--data", str(tiny_data), "--out", str(run), "--epochs", "8", "--resume",
                 "--arch", "njsdf", *FIT]) == 2
    assert "other settings" in capsys.readouterr().err


def test_fit_is_deterministic(tiny_data, tmp_path):
    for name in ("a", "b"):
        assert main(["fit", "--data", str(tiny_data), "--out", str(tmp_path / name), "--epochs", "2",
                     "--arch", "multihead", *FIT]) == 0
    a = _rows(tmp_path / "a" / "log.csv")
    b = _rows(tmp_path / "b" / "log.csv")
    assert [r["val_rmse_mm"] for r in a] == [r["val_rmse_mm"] for r in b]


def test_fit_bad_input(tmp_path, capsys):
    assert main(["fit", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "r")]) == 2
    assert "is not a dataset" in capsys.readouterr().err


def test_resume_on_another_dataset_is_refused(tiny_data, tmp_path, capsys):
    other = tmp_path / "other"
    assert main(["data", "--configs", "40", "--points-per-link", "4", "--shard-size", "20",
                 "--seed", "12", "--out", str(other), "--workers", "1", "--quiet"]) == 0
    run = tmp_path / "run"
    assert main(["fit", "--data", str(tiny_data), "--out", str(run), "--epochs", "1", *FIT]) == 0
    assert main(["fit", "--data", str(other), "--out", str(run), "--epochs", "2", "--resume",
                 *FIT]) == 2
    assert "not the dataset this run was trained on" in capsys.readouterr().err


def test_fit_native_gradients_follow_autograd(tiny_data, tmp_path):
    """The C kernel's gradients (the default for RNDF on the CPU) train as autograd's do,
    deterministically; the checkpoint says which computed them."""
    runs = {}
    for name, native in (("c", "on"), ("c2", "on"), ("torch", "off")):
        assert main(["fit", "--data", str(tiny_data), "--out", str(tmp_path / name), "--epochs", "3",
                     "--k", "32", "--native", native, *FIT]) == 0
        runs[name] = [float(r["val_rmse_mm"]) for r in _rows(tmp_path / name / "log.csv")]
    assert runs["c"] == runs["c2"]
    assert runs["c"] == pytest.approx(runs["torch"], rel=1e-3)
    assert runs["c"][-1] < runs["c"][0]
    gradients = {name: load_checkpoint(tmp_path / name / "best.safetensors").training["gradients"]
                 for name in ("c", "torch")}
    assert gradients == {"c": "rndf C kernel", "torch": "torch autograd"}


def test_fit_native_on_refuses_what_it_cannot_train(tiny_data, tmp_path, capsys):
    assert main(["fit", "--data", str(tiny_data), "--out", str(tmp_path / "r"), "--epochs", "1",
                 "--arch", "njsdf", "--native", "on", *FIT]) == 2
    assert "cannot train here" in capsys.readouterr().err


def test_close_weight_trains_the_weighted_objective(tiny_data, tmp_path, capsys):
    """--close-weight: the C kernel and autograd train the same weighted RMSE; the log keeps
    the plain validation RMSE beside the objective; a resumed run may change the weight and
    then chooses its best checkpoint by the new objective."""
    runs = {}
    for name, native in (("c", "on"), ("torch", "off")):
        assert main(["fit", "--data", str(tiny_data), "--out", str(tmp_path / name), "--epochs", "3",
                     "--k", "32", "--native", native, "--close-weight", "5", *FIT]) == 0
        runs[name] = _rows(tmp_path / name / "log.csv")
    objective = {name: [float(r["val_objective_mm"]) for r in rows] for name, rows in runs.items()}
    assert objective["c"] == pytest.approx(objective["torch"], rel=1e-3)
    for r in runs["c"]:  # weighted toward the close outputs, whose errors differ from the far ones'
        assert float(r["val_objective_mm"]) != pytest.approx(float(r["val_rmse_mm"]), rel=1e-4)
    plain = tmp_path / "plain"
    assert main(["fit", "--data", str(tiny_data), "--out", str(plain), "--epochs", "2", *FIT]) == 0
    rows = _rows(plain / "log.csv")
    assert [r["val_objective_mm"] for r in rows] == [r["val_rmse_mm"] for r in rows]
    # resume with another weight: allowed; the best is chosen anew, so epoch 3 is saved
    assert main(["fit", "--data", str(tiny_data), "--out", str(plain), "--epochs", "3", "--resume",
                 "--close-weight", "5", *FIT]) == 0
    ckpt = load_checkpoint(plain / "best.safetensors")
    assert ckpt.training["epochs_done"] == 3 and ckpt.training["config"]["close_weight"] == 5.0
    assert "close outputs weighted 5" in capsys.readouterr().out
    for bad in ("0", "-1", "nan"):
        assert main(["fit", "--data", str(tiny_data), "--out", str(tmp_path / "bad"), "--epochs", "1",
                     "--close-weight", bad, *FIT]) == 2
        assert "close_weight must be a positive number" in capsys.readouterr().err


def test_link_weights_train_the_weighted_objective(tiny_data, tmp_path, capsys):
    """--link-weights: the C kernel and autograd train the same objective, weighted per link;
    a resumed run may change them and then chooses its best checkpoint anew; a weight list
    of the wrong length or with a non-positive weight is refused by name."""
    weights = "1,1,1,1,1,3,4,4"
    runs = {}
    for name, native in (("c", "on"), ("torch", "off")):
        assert main(["fit", "--data", str(tiny_data), "--out", str(tmp_path / name), "--epochs", "2",
                     "--k", "32", "--native", native, "--close-weight", "2", "--link-weights",
                     weights, *FIT]) == 0
        runs[name] = [float(r["val_objective_mm"]) for r in _rows(tmp_path / name / "log.csv")]
    assert runs["c"] == pytest.approx(runs["torch"], rel=1e-3)
    ckpt = load_checkpoint(tmp_path / "c" / "best.safetensors")
    assert list(ckpt.training["config"]["link_weights"]) == [1, 1, 1, 1, 1, 3, 4, 4]
    assert "links weighted 1, 1, 1, 1, 1, 3, 4, 4" in capsys.readouterr().out
    plain = tmp_path / "plain"
    assert main(["fit", "--data", str(tiny_data), "--out", str(plain), "--epochs", "2", *FIT]) == 0
    assert main(["fit", "--data", str(tiny_data), "--out", str(plain), "--epochs", "3", "--resume",
                 "--link-weights", weights, *FIT]) == 0
    ckpt = load_checkpoint(plain / "best.safetensors")
    assert ckpt.training["epochs_done"] == 3 and ckpt.training["best_epoch"] == 3
    capsys.readouterr()
    bad_fit = ["fit", "--data", str(tiny_data), "--out", str(tmp_path / "bad"), "--epochs", "1", *FIT]
    for bad, message in (("1,2", "has 2 values; the robot has 8 links"),
                         ("1,1,1,1,1,1,1,0", "link_weights must be positive numbers")):
        assert main([*bad_fit, "--link-weights", bad]) == 2
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:  # argparse's usage error
        main([*bad_fit, "--link-weights", "1,x"])
    assert exit_info.value.code == 2
    assert "--link-weights: takes comma-separated numbers, got '1,x'" in capsys.readouterr().err


def test_clip_grad_norm_bounds_the_steps_gradient(tiny_data, tmp_path, capsys):
    """--clip-grad-norm rescales each step's gradient (C kernel and autograd alike): clipped to
    far below Adam's epsilon the steps all but vanish and the network stays where it started;
    it may change on resume; a negative norm is refused by name."""
    def trained(name, *options):
        out = tmp_path / name
        assert main(["fit", "--data", str(tiny_data), "--out", str(out), "--epochs", "1", "--k", "32",
                     *FIT, *options]) == 0  # options last: they override FIT's
        return load_checkpoint(out / "best.safetensors").network.state_dict()

    start = trained("untrained", "--lr", "1e-30")  # the same seed's initial weights, as good as untouched
    for native in ("on", "off"):
        free = trained(f"free-{native}", "--native", native, "--clip-grad-norm", "0")
        clipped = trained(f"clipped-{native}", "--native", native, "--clip-grad-norm", "1e-14")
        moved = {name: float((free[name] - start[name]).abs().max()) for name in start}
        moved_clipped = {name: float((clipped[name] - start[name]).abs().max()) for name in start}
        assert max(moved.values()) > 1e-3
        assert max(moved_clipped.values()) < 1e-3 * max(moved.values())
        loose = trained(f"loose-{native}", "--native", native, "--clip-grad-norm", "1e6")  # never engages
        assert all(torch.equal(loose[name], free[name]) for name in free)
    assert main(["fit", "--data", str(tiny_data), "--out", str(tmp_path / "free-on"), "--epochs", "2",
                 "--resume", "--k", "32", "--clip-grad-norm", "1", *FIT]) == 0
    capsys.readouterr()
    assert main(["fit", "--data", str(tiny_data), "--out", str(tmp_path / "bad"), "--epochs", "1",
                 "--clip-grad-norm", "-1", *FIT]) == 2
    assert "clip_grad_norm must be 0 (off) or a positive number" in capsys.readouterr().err


def test_time_budgets_stop_resumably(tiny_data, tmp_path):
    """--max-minutes counts training time over every resumed part, --run-minutes this run's."""
    run = tmp_path / "run"
    fit = ["fit", "--data", str(tiny_data), "--out", str(run), "--epochs", "4", *FIT]

    def epochs_and_reason():
        summary = json.loads((run / "summary.json").read_text())
        return [int(r["epoch"]) for r in _rows(run / "log.csv")], summary["stop_reason"]

    # Any epoch takes longer than a microsecond: each budget allows exactly one more epoch.
    assert main([*fit, "--max-minutes", "1e-8"]) == 0
    assert epochs_and_reason() == ([1], "time budget")
    assert main([*fit, "--resume", "--max-minutes", "1e-8"]) == 0  # the total is spent already
    assert epochs_and_reason() == ([1], "time budget")
    assert main([*fit, "--resume", "--run-minutes", "1e-8"]) == 0
    assert epochs_and_reason() == ([1, 2], "time budget of this run")
    assert main([*fit, "--resume"]) == 0
    assert epochs_and_reason() == ([1, 2, 3, 4], "epochs")


def test_a_resumed_run_continues_exactly_with_or_without_the_kernel(tiny_data, tmp_path):
    """Stopped after each epoch and resumed, a run logs what the uninterrupted one does, bit
    for bit; the optimiser state is saved per parameter whichever computed the gradients,
    so a run may switch between the C kernel and autograd on --resume."""
    fit = ["fit", "--data", str(tiny_data), "--epochs", "3", "--k", "32", *FIT]
    assert main([*fit, "--out", str(tmp_path / "straight"), "--native", "on"]) == 0
    straight = [float(r["val_rmse_mm"]) for r in _rows(tmp_path / "straight" / "log.csv")]
    for name, natives in (("kernel", ("on", "on", "on")), ("switched", ("on", "off", "on"))):
        run = tmp_path / name
        for part, native in enumerate(natives):
            resume = ["--resume"] if part else []
            assert main([*fit, "--out", str(run), "--native", native, "--run-minutes", "1e-8", *resume]) == 0
        logged = [float(r["val_rmse_mm"]) for r in _rows(run / "log.csv")]
        if name == "kernel":
            assert logged == straight
        else:
            assert logged[0] == straight[0] and logged == pytest.approx(straight, rel=1e-3)
    state = torch.load(tmp_path / "straight" / "state.pt", weights_only=False)
    assert len(state["optimizer"]["state"]) == len(state["network"])  # one entry per parameter


def test_fit_defaults_are_the_training_configs():
    """The CLI's defaults are TrainConfig's (the parser does not import torch to read them)."""
    import dataclasses

    from rndf_training.cli import build_parser
    from rndf_training.train import TrainConfig

    args = build_parser().parse_args(["fit", "--data", "d", "--out", "o"])
    defaults = TrainConfig()
    for field in dataclasses.fields(TrainConfig):
        if hasattr(args, field.name) and field.name not in ("model_id",):  # "" there, None here
            assert getattr(args, field.name) == getattr(defaults, field.name), field.name



def test_oversampled_links_are_recorded_and_bad_ones_refused(tiny_data, tmp_path, capsys):
    """--oversample-links trains (the pool is sampled, not the loss weighted: the objective
    stays the plain RMSE), is recorded in the checkpoint and may not change on --resume; a
    link index out of range or a factor below 2 is refused by name."""
    run = tmp_path / "over"
    assert main(["fit", "--data", str(tiny_data), "--out", str(run), "--epochs", "1",
                 "--oversample-links", "5,6,7", "--oversample-factor", "3", *FIT]) == 0
    assert "samples near links 5, 6, 7 drawn 3x" in capsys.readouterr().out
    config = load_checkpoint(run / "best.safetensors").training["config"]
    assert list(config["oversample_links"]) == [5, 6, 7] and config["oversample_factor"] == 3
    rows = _rows(run / "log.csv")
    assert [r["val_objective_mm"] for r in rows] == [r["val_rmse_mm"] for r in rows]
    assert main(["fit", "--data", str(tiny_data), "--out", str(run), "--epochs", "2", "--resume",
                 "--oversample-factor", "4", "--oversample-links", "5,6,7", *FIT]) == 2
    assert "oversample_factor" in capsys.readouterr().err
    bad_fit = ["fit", "--data", str(tiny_data), "--out", str(tmp_path / "bad"), "--epochs", "1", *FIT]
    for extra, message in ((["--oversample-links", "8", "--oversample-factor", "2"], "link indices in 0..7"),
                           (["--oversample-links", "6", "--oversample-factor", "1"], "at least 2")):
        assert main([*bad_fit, *extra]) == 2
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit):  # argparse's usage error
        main([*bad_fit, "--oversample-links", "5.5"])
    assert "takes comma-separated whole numbers, got '5.5'" in capsys.readouterr().err
