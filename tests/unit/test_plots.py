"""The figures' layout: bars from 0, legends beside the axes (never on a bar or a line), and the
bench's eager and fast lines told apart by more than their dashes. Drawn from committed data."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
from matplotlib.patches import Rectangle

from rndf_training.bench.plot import time_per_sample_figure
from rndf_training.plots import error_per_link_figure

DOCS = Path(__file__).resolve().parents[2] / "docs"


def _drawn(fig):
    fig.canvas.draw()
    return fig.canvas.get_renderer()


def _legends(fig):
    return [*fig.legends, *(a.get_legend() for a in fig.axes if a.get_legend() is not None)]


def _beside_every_axes(fig) -> bool:
    renderer = _drawn(fig)
    boxes = [a.get_window_extent(renderer) for a in fig.axes]
    return all(not legend.get_window_extent(renderer).overlaps(box)
               for legend in _legends(fig) for box in boxes)


@pytest.fixture(scope="module")
def report():
    return json.loads((DOCS / "models" / "iiwa-rndf-k64" / "report.json").read_text())


def test_error_per_link_bars_start_at_0_and_legends_sit_beside_them(report):
    fig = error_per_link_figure(report)
    rmse, wrong = fig.axes
    assert rmse.get_ylim()[0] == 0 and wrong.get_ylim()[0] == 0
    bars = [p for p in wrong.patches if isinstance(p, Rectangle)]
    per_link = report["distance"]["per_link"]
    assert [b.get_height() for b in bars] == pytest.approx([100 * (1 - r["accuracy"]) for r in per_link])
    assert max(b.get_height() for b in bars) < wrong.get_ylim()[1]  # with room for the figures
    assert len(_legends(fig)) == 2 and _beside_every_axes(fig)


def test_error_per_link_of_a_poor_model_still_starts_at_0(report):
    poor = copy.deepcopy(report)
    for row in poor["distance"]["per_link"]:
        row["accuracy"] = 0.11  # a 1-epoch model's
    poor["distance"]["min_over_links"]["accuracy"] = 0.12
    _, wrong = error_per_link_figure(poor).axes
    assert wrong.get_ylim()[0] == 0 and wrong.get_ylim()[1] >= 89


@pytest.mark.parametrize("machine", ["cpu-2core", "cpu-2core-epyc"])
def test_time_per_sample_legend_beside_the_axes_and_eager_unlike_fast(machine):
    results = json.loads((DOCS / "bench" / machine / "results.json").read_text())
    fig = time_per_sample_figure(results)
    assert _beside_every_axes(fig)
    lines = {line.get_label(): line for line in fig.axes[0].get_lines()}
    pairs = [(label, label.replace(": eager,", ": fast,")) for label in lines if ": eager," in label]
    assert pairs
    for eager, fast in pairs:
        e, f = lines[eager], lines[fast]
        assert e.get_color() == f.get_color()  # one model and device: one colour
        assert e.get_linestyle() != f.get_linestyle()
        assert e.get_markerfacecolor() == "white" and f.get_markerfacecolor() == f.get_color()
        assert e.get_linewidth() < f.get_linewidth()
    exact = [line for label, line in lines.items() if "exact" in label]
    assert len(exact) == len(results.get("exact", {}).get("methods", []))
