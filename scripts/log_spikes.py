"""Training stability from ``rndf-train fit`` logs: the epochs whose mean training RMSE jumped
(a "spike": the loss blowing up within the epoch), and the validation error every few epochs.

    python scripts/log_spikes.py runs/a/log.csv runs/b/log.csv [--factor 1.5] [--every 10]

Compare runs side by side at equal epochs; the best epoch is the one with the lowest validation
objective (the one ``best.safetensors`` holds).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def spikes(train_rmse: list[float], factor: float) -> list[int]:
    """1-based epochs whose training RMSE exceeds ``factor`` times the epoch before's."""
    return [i + 1 for i in range(1, len(train_rmse)) if train_rmse[i] > factor * train_rmse[i - 1]]


def describe(path: Path, factor: float, every: int) -> str:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return f"{path}: no epochs logged"
    train = [float(r["train_rmse_mm"]) for r in rows]
    close = [float(r["val_rmse_close_mm"]) for r in rows]
    far = [float(r["val_rmse_far_mm"]) for r in rows]
    objective = [float(r.get("val_objective_mm") or r["val_rmse_mm"]) for r in rows]
    jumps = spikes(train, factor)
    best = min(range(len(rows)), key=objective.__getitem__)
    lines = [f"{path}: {len(rows)} epochs, {len(jumps)} with a training RMSE over {factor:g}x the "
             f"epoch before's" + (f" (epochs {', '.join(map(str, jumps))}; largest "
                                  f"{max(train[e - 1] for e in jumps):.1f} mm)" if jumps else "")]
    for epoch in range(every, len(rows) + 1, every):
        lines.append(f"  epoch {epoch:>4}: validation close / far {close[epoch - 1]:.2f} / "
                     f"{far[epoch - 1]:.2f} mm (best close so far {min(close[:epoch]):.2f})")
    lines.append(f"  best epoch {best + 1}: validation close / far {close[best]:.2f} / {far[best]:.2f} mm, "
                 f"objective {objective[best]:.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("logs", nargs="+", type=Path, help="log.csv files of rndf-train fit runs")
    parser.add_argument("--factor", type=float, default=1.5, help="a spike: training RMSE over this "
                        "times the epoch before's")
    parser.add_argument("--every", type=int, default=10, help="print the validation error every N epochs")
    args = parser.parse_args(argv)
    print("\n".join(describe(path, args.factor, args.every) for path in args.logs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
