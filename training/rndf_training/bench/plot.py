"""``time_per_sample.png``: time per sample against batch size, with the exact methods and the
paper's figures."""

from __future__ import annotations

from pathlib import Path

__all__ = ["PAPER", "write_plot"]

PAPER = {  # the RNDF paper's figures: batch 100,000, all 8 links, us per sample
    "RNDF K=64 CPU (paper, 16 cores)": 3.03,
    "RNDF K=64 GPU (paper, RTX 3070)": 0.183,
    "GJK 8 hulls (paper, literature)": 4.8,
}


def write_plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    timing = results.get("models", {}).get("timing", [])
    fig, ax = plt.subplots(figsize=(9, 6))
    keys = []
    for r in timing:
        key = (r["model"], r["device"], r["method"], r["output"])
        if key not in keys:
            keys.append(key)
    palette = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    groups = list(dict.fromkeys((k[0], k[1]) for k in keys))  # one colour per model and device
    for key in keys:
        rows = sorted(
            (r for r in timing if (r["model"], r["device"], r["method"], r["output"]) == key),
            key=lambda r: r["batch"],
        )
        ax.plot(
            [r["batch"] for r in rows],
            [r["us_per_sample"] for r in rows],
            {"fast": "-", "fast-fp32": ":"}.get(key[2], "--"),
            marker="o" if key[3] == "values" else "s",
            color=palette[groups.index((key[0], key[1])) % len(palette)],
            label=f"{key[0]} {key[1]} {key[2]} {key[3]}",
        )
    greys = iter(["0.15", "0.35", "0.55", "0.7", "0.8", "0.9"])
    for e in results.get("exact", {}).get("methods", []):
        ax.axhline(
            e["us_per_sample"],
            linestyle=":" if e["geometry"] == "mesh" else "-.",
            color=next(greys, "0.5"),
            label=f"{e['method']} ({e['links']} links, exact)",
        )
    for (name, us), marker in zip(PAPER.items(), ("x", "+", "*"), strict=True):
        ax.plot([100_000], [us], marker, color="red", markersize=10, label=name)
    for r in results.get("grpc", {}).get("requests", []):
        if r["mode"] == "paired" and not r["jacobian"]:
            ax.plot([r["samples"]], [r["us_per_sample"]], "^", color="black", markersize=6)
    ax.plot([], [], "^", color="black", label="through gRPC, paired values")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("batch size (samples per call)")
    ax.set_ylabel("time per (q, p) sample, all links (us)")
    ax.set_title("RNDF against exact distance")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
