"""``time_per_sample.png``: time per sample against batch size, with the exact methods and the
paper's figures."""

from __future__ import annotations

from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

__all__ = ["PAPER", "time_per_sample_figure", "write_plot"]

PAPER = {  # the RNDF paper's figures: batch 100,000, all 8 links, us per sample
    "RNDF K=64 CPU (paper, 16 cores)": 3.03,
    "RNDF K=64 GPU (paper, RTX 3070)": 0.183,
    "GJK 8 hulls (paper, literature)": 4.8,
}


def write_plot(results: dict, path: Path) -> None:
    """Write :func:`time_per_sample_figure` to ``path``."""
    time_per_sample_figure(results).savefig(path, dpi=120)


# Line styles by method: the fast path solid with filled markers, the eager model dashed, thin
# and with hollow markers, float32 inputs of the fast path dotted; one colour per model and device.
_METHOD_STYLE = {
    "fast": {"linestyle": "-", "linewidth": 1.8},
    "fast-fp32": {"linestyle": ":", "linewidth": 1.4},
    "eager": {"linestyle": "--", "linewidth": 1.0, "markerfacecolor": "white"},
}


def time_per_sample_figure(results: dict) -> Figure:
    """Time per sample against batch size: every in-process method, the exact methods as
    horizontal lines, the paper's figures and the gRPC points. The legend sits beside the
    axes, covering no line."""
    timing = results.get("models", {}).get("timing", [])
    fig = Figure(figsize=(12, 6.5), layout="constrained")
    FigureCanvasAgg(fig)  # Agg whatever the global backend is
    ax = fig.subplots()
    keys = []
    for r in timing:
        key = (r["model"], r["device"], r["method"], r["output"])
        if key not in keys:
            keys.append(key)
    palette = ["#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2"]
    groups = list(dict.fromkeys((k[0], k[1]) for k in keys))  # one colour per model and device
    for key in keys:
        rows = sorted(
            (r for r in timing if (r["model"], r["device"], r["method"], r["output"]) == key),
            key=lambda r: r["batch"],
        )
        ax.plot(
            [r["batch"] for r in rows],
            [r["us_per_sample"] for r in rows],
            marker="o" if key[3] == "values" else "s",
            color=palette[groups.index((key[0], key[1])) % len(palette)],
            label=f"{key[0]} {key[1]}: {key[2]}, {key[3]}",
            **_METHOD_STYLE.get(key[2], _METHOD_STYLE["eager"]),
        )
    greys = iter(["0.1", "0.3", "0.5", "0.65"])
    for e in results.get("exact", {}).get("methods", []):
        ax.axhline(
            e["us_per_sample"],
            linestyle=(0, (1, 1)) if e["geometry"] == "mesh" else "-.",
            linewidth=1.6,
            color=next(greys, "0.5"),
            label=f"{e['method']} ({e['links']} links, exact)",
        )
    for (name, us), marker in zip(PAPER.items(), ("x", "+", "*"), strict=True):
        ax.plot([100_000], [us], marker, color="red", markersize=10, linestyle="none", label=name)
    grpc = [r for r in results.get("grpc", {}).get("requests", [])
            if r["mode"] == "paired" and not r["jacobian"]]
    ax.plot([r["samples"] for r in grpc], [r["us_per_sample"] for r in grpc], "^", color="black",
            markersize=6, linestyle="none", label="through gRPC, paired values")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("batch size (samples per call)")
    ax.set_ylabel("time per (q, p) sample, all links (us)")
    ax.set_title("RNDF against exact distance")
    ax.grid(True, which="both", alpha=0.3)
    fig.legend(fontsize=7, loc="outside right upper")
    return fig
