"""The benchmark's targets (the issue's goals), each with its measured value."""

from __future__ import annotations

from typing import Any

__all__ = ["evaluate_targets"]


def _timing(results: dict, **where: Any) -> dict | None:
    for row in results.get("models", {}).get("timing", []):
        if all(row.get(k) == v for k, v in where.items()):
            return row
    return None


def evaluate_targets(results: dict) -> list[dict[str, Any]]:
    """The issue's targets, each with its measured value (None when not measured)."""
    targets = []

    def add(name: str, value: float | None, target: str, passed: bool | None) -> None:
        targets.append({"target": name, "value": value, "goal": target, "passed": passed})

    models = results.get("models", {})
    k64 = [m for m in models.get("models", []) if m["arch"] == "rndf" and m["k"] == 64]
    model_ids = [m["model_id"] for m in (k64 or [m for m in models.get("models", []) if m["arch"] == "rndf"])]
    batches = sorted({r["batch"] for r in models.get("timing", [])})
    big = [b for b in batches if b >= 16384]
    exact = {
        m["geometry"]: m for m in results.get("exact", {}).get("methods", []) if m["library"] == "python-fcl"
    }
    for model_id in model_ids[:1]:
        for b in big:
            fast = _timing(results, model_id=model_id, device="cpu", method="fast", output="values", batch=b)
            eager = _timing(
                results, model_id=model_id, device="cpu", method="eager", output="values", batch=b
            )
            if fast and eager:
                ratio = fast["samples_per_s"] / eager["samples_per_s"]
                add(f"{model_id} values, batch {b}: fast / eager samples/s", ratio, ">= 2.5", ratio >= 2.5)
                add(
                    f"{model_id} values, batch {b}: fast us/sample",
                    fast["us_per_sample"],
                    "<= 2.0 (aim)",
                    fast["us_per_sample"] <= 2.0,
                )
            jac = _timing(
                results, model_id=model_id, device="cpu", method="fast", output="values+jacobian", batch=b
            )
            if fast and jac:
                ratio = jac["us_per_sample"] / fast["us_per_sample"]
                add(f"{model_id} batch {b}: values+dd/dq time / values time", ratio, "<= 3", ratio <= 3)
            if fast and "mesh" in exact:
                ratio = exact["mesh"]["us_per_sample"] / fast["us_per_sample"]
                add(
                    f"{model_id} batch {b}: python-fcl mesh (8 links) / fast, per sample",
                    ratio,
                    ">= 50",
                    ratio >= 50,
                )
        grpc = results.get("grpc", {})
        for row in grpc.get("requests", []):
            if row["model_id"] != model_id:
                continue
            if row["mode"] == "paired" and row["samples"] == 16384 and not row["jacobian"]:
                # against the same batch in process, timed beside it (older results: the
                # in-process table's figure)
                table = _timing(
                    results, model_id=model_id, device="cpu", method="fast", output="values", batch=16384
                )
                inproc = row.get("in_process_samples_per_s") or (table or {}).get("samples_per_s")
                if inproc:
                    share = row["samples_per_s"] / inproc
                    add(
                        f"{model_id} gRPC paired 16,384: share of in-process samples/s",
                        share,
                        ">= 0.70",
                        share >= 0.70,
                    )
            if row["mode"] == "cloud" and row["configs"] == 1 and row["points"] == 1000:
                add(
                    f"{model_id} gRPC cloud 1 x 1,000: p50 latency (ms)",
                    row["latency_p50_ms"],
                    "<= 2 ms",
                    row["latency_p50_ms"] <= 2.0,
                )
    for a in models.get("agreement", []):
        add(
            f"{a['model']} {a['device']}: fast vs eager, max |d difference| (m)",
            a["values_max_abs_diff_m"],
            "<= 1e-5",
            a["values_max_abs_diff_m"] <= 1e-5,
        )
        add(
            f"{a['model']} {a['device']}: fast vs autograd, dd/dq relative to its norm",
            a["dd_dq_max_rel_diff"],
            "<= 1e-4",
            a["dd_dq_max_rel_diff"] <= 1e-4,
        )
    rss = results.get("grpc", {}).get("rss_mb", {}).get("VmRSS")
    if rss is not None:
        n = len(results.get("grpc", {}).get("models", []))
        add(f"server RSS with {n} models on CPU (MB)", rss, "< 600", rss < 600)
    gpu = [
        r
        for r in models.get("timing", [])
        if r["device"].startswith("cuda")
        and r["method"] == "fast"
        and r["output"] == "values"
        and r["batch"] == 100_000
        and r["k"] == 64
    ]
    for row in gpu:
        add(
            f"{row['model_id']} CUDA values, batch 100,000 (us/sample)",
            row["us_per_sample"],
            "< 0.183 (paper)",
            row["us_per_sample"] < 0.183,
        )
    return targets
