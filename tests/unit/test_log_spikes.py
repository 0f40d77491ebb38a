"""scripts/log_spikes.py: the epochs whose training RMSE jumped, from a fit log."""

from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "log_spikes.py"


def _module():
    spec = importlib.util.spec_from_file_location("log_spikes", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_spikes_and_the_best_epoch(tmp_path, capsys):
    log_spikes = _module()
    assert log_spikes.spikes([10.0, 6.0, 5.0, 40.0, 6.0, 8.9, 9.0], 1.5) == [4]
    assert log_spikes.spikes([10.0, 6.0, 5.0, 40.0, 6.0, 8.9, 9.0], 1.4) == [4, 6]
    log = tmp_path / "log.csv"
    with open(log, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["epoch", "train_rmse_mm", "val_rmse_mm", "val_rmse_close_mm", "val_rmse_far_mm",
                         "val_objective_mm"])
        for epoch, (train, val) in enumerate([(10, 8), (6, 5), (30, 9), (5, 4), (4.5, 4.2)], 1):
            writer.writerow([epoch, train, val, val + 1, val - 1, val])
    assert log_spikes.main([str(log), "--every", "2"]) == 0
    out = capsys.readouterr().out
    assert "5 epochs, 1 with a training RMSE over 1.5x the epoch before's (epochs 3; largest 30.0 mm)" in out
    assert "epoch    4: validation close / far 5.00 / 3.00 mm (best close so far 5.00)" in out
    assert "best epoch 4: validation close / far 5.00 / 3.00 mm, objective 4.000" in out
