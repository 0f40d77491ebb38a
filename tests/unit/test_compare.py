"""rndf-train compare: Table I side by side from eval reports, budgets read from checkpoints."""

from __future__ import annotations

import json

import pytest

from rndf_training.cli import main
from rndf_training.compare import comparison_markdown, load_rows


def report(tmp_path, name, arch, close_mm, *, k=64, test_sha="t" * 64, model_path=None):
    links = [{"link": f"l{i}", "rmse_close_mm": close_mm * (1 + 0.1 * i), "accuracy": 0.99 - 0.001 * i}
             for i in range(8)]
    data = {
        "format": "rndf-evaluation",
        "model": {"path": str(model_path or tmp_path / f"{name}.safetensors"), "model_id": name,
                  "network": {"arch": arch, "k": k}, "parameters": 1000,
                  "training_dataset_sha256": "d" * 64},
        "dataset": {"manifest_sha256": test_sha},
        "distance": {"per_link": links,
                     "mean_of_links": {"rmse_close_mm": close_mm, "rmse_far_mm": close_mm / 2,
                                       "accuracy": 0.99},
                     "close_rmse_ratio": {"value": 1.7}, "max_abs_error_mm": 40.0},
        "jacobian": {"overall": {"cosine": {"median": 0.99}}},
        "isosurface": [{"voxel_iou": 0.8}, {"voxel_iou": 0.9}],
        "paper_table_i": {"rmse_close_mm": {"rndf": 1.7, "njsdf": 8.4}[arch], "rmse_far_mm": 2.0,
                          "link_1_close_mm": 1.3, "link_8_close_mm": 1.7, "accuracy": 0.98},
    }
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(data))
    return path


def test_table_with_ratios_against_the_paper(tmp_path):
    rows = load_rows([report(tmp_path, "a", "rndf", 2.0), report(tmp_path, "b", "njsdf", 6.0)])
    text = comparison_markdown(rows)
    assert "| RNDF K=64 (`a`) |" in text and "| Neural-JSDF (`b`) |" in text
    assert "Neural-JSDF / RNDF K=64 close RMSE: 3.00x (paper: 4.94x)" in text
    assert "Lowest close RMSE: RNDF K=64 (2.00 mm)" in text
    assert rows[0]["link_last_close_mm"] == pytest.approx(3.4)
    assert "| first link close | last link close |" in text  # not "link 1": ours count from 0
    assert rows[0]["iso_iou_mean"] == pytest.approx(0.85)
    assert rows[0]["epochs"] is None  # the checkpoint is gone: figures only, no budget


def test_different_evaluation_sets_are_flagged(tmp_path):
    rows = load_rows([report(tmp_path, "a", "rndf", 2.0),
                      report(tmp_path, "b", "njsdf", 6.0, test_sha="u" * 64)])
    assert "evaluation sets differ" in comparison_markdown(rows)


def test_budgets_from_the_checkpoints(tmp_path):
    import dataclasses

    from rndf.checkpoint import load_checkpoint, save_checkpoint
    from rndf_server.testing import make_checkpoint

    paths = []
    # (name, scheduled epochs, best epoch, batch, oversampled links)
    for name, epochs, best, batch, links in (("a", 10, 9, 4096, []), ("b", 10, 10, 4096, []),
                                             ("c", 20, 18, 1024, []), ("d", 10, 7, 4096, [4, 5])):
        path = make_checkpoint(tmp_path / f"{name}.safetensors", model_id=name)
        config = {"epochs": epochs, "epoch_samples": 4_000_000, "batch_size": batch, "lr": 2e-3,
                  "oversample_links": links, "oversample_factor": 3}
        training = {"config": config, "epochs_done": best, "train_seconds": 600.0,
                    "hardware": "x86_64, 1 torch threads"}
        save_checkpoint(dataclasses.replace(load_checkpoint(path), training=training), path)
        paths.append(path)
    rows = load_rows([report(tmp_path, "a", "rndf", 2.0, model_path=paths[0]),
                      report(tmp_path, "b", "njsdf", 6.0, model_path=paths[1])])
    assert rows[0]["epochs"] == 10 and rows[0]["scheduled_samples"] == 40_000_000
    assert rows[0]["best_epoch"] == 9 and rows[0]["train_minutes"] == 10
    text = comparison_markdown(rows)
    # the best checkpoints' epochs differ (9, 10), the schedules do not
    assert "same budget: 10 epochs, 40,000,000 samples" in text
    assert "The training budgets differ" not in text and "drawn differently" not in text
    assert "| 10 epochs, best at 9 after 10 min, x86_64, 1 torch threads" in text
    with_longer = rows + load_rows([report(tmp_path, "c", "rndf", 1.5, model_path=paths[2])])
    text = comparison_markdown(with_longer)
    assert "The training budgets differ" in text
    # each row then says how it was trained
    assert "| 20 epochs, best at 18 after 10 min, batch 1024, peak learning rate 0.002, x86_64" in text
    assert "| 10 epochs, best at 9 after 10 min, batch 4096, peak learning rate 0.002, x86_64" in text
    with_oversampled = rows + load_rows([report(tmp_path, "d", "rndf", 1.5, model_path=paths[3])])
    text = comparison_markdown(with_oversampled)
    assert "The training budgets differ" not in text and "drawn differently" in text
    assert "| 10 epochs, best at 7 after 10 min, links 4,5 drawn 3x, x86_64" in text


def test_bad_reports_name_the_file(tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert main(["compare", str(bad)]) == 2
    assert "bad.json" in capsys.readouterr().err
    out = tmp_path / "table.md"
    assert main(["compare", str(report(tmp_path, "a", "rndf", 2.0)), "--out", str(out)]) == 0
    assert out.read_text().startswith("# Architecture comparison")
    assert json.loads(out.with_suffix(".json").read_text())[0]["model_id"] == "a"
