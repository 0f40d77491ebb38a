"""``results.json`` and ``results.md``: the results as JSON and as markdown tables."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["fmt", "write_json", "write_markdown"]


def _json_default(obj: Any) -> Any:
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def write_json(results: dict, path: Path) -> None:
    """results.json: the results dict, numpy scalars and paths as plain JSON."""
    path.write_text(json.dumps(results, indent=2, default=_json_default) + "\n")


def fmt(x: float | None, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    if abs(x) >= 100:
        return f"{x:.1f}"
    if 0 < abs(x) < 0.01:
        return f"{x:.2e}"
    return f"{x:.{digits}f}"


def write_markdown(results: dict, path: Path) -> None:
    """results.md: the run's header line, then a section for each measurement the results hold."""
    lines = _header(results["meta"])
    for section in (_timing_section, _agreement_section, _accuracy_section, _grpc_section,
                    _targets_section):
        lines += section(results)
    for note in results.get("notes", []):
        lines.append(f"- {note}")
    path.write_text("\n".join(lines) + "\n")


def _header(meta: dict) -> list[str]:
    """The title and the line saying when, where and on what the run was made."""
    return [
        "# rndf-bench results",
        "",
        f"{meta['started']} on {meta['cpu']} ({meta['cpu_count']} CPUs, torch {meta['torch']}, "
        f"{meta['threads']} torch threads{', ' + meta['cuda'] if meta.get('cuda') else ''}); "
        f"load average at start {meta['load_average_start']}, at end {meta.get('load_average_end')}. "
        f"{meta['n_samples']:,} samples from `{meta['data']}`"
        f"{' (quick mode)' if meta['quick'] else ''}; times are medians.",
        "",
    ]


def _timing_section(results: dict) -> list[str]:
    """In process: microseconds per sample, a column per batch size."""
    lines: list[str] = []
    timing = results.get("models", {}).get("timing", [])
    if timing:
        batches = sorted({r["batch"] for r in timing})
        lines += [
            "## RNDF in process: microseconds per (q, p) sample, all links",
            "",
            "eager values: the network called on the whole batch; eager values+jacobian: "
            "`distance_and_jacobian` in chunks of 2,048 (the server's eager path); fast: `rndf.fast`; "
            "fast-fp32 (where the fast values use AMX): the same kernel with its values on float32 FMAs "
            "(`RNDF_AMX=0`), timed beside it.",
            "",
            "| model | device | method | output | " + " | ".join(f"{b:,}" for b in batches) + " |",
            "|---" * (4 + len(batches)) + "|",
        ]
        keys = []
        for r in timing:
            key = (r["model"], r["device"], r["method"], r["output"])
            if key not in keys:
                keys.append(key)
        for key in keys:
            cells = []
            for b in batches:
                row = next(
                    (
                        r
                        for r in timing
                        if (r["model"], r["device"], r["method"], r["output"]) == key and r["batch"] == b
                    ),
                    None,
                )
                cells.append(fmt(row["us_per_sample"]) if row else "-")
            lines.append("| " + " | ".join(key) + " | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _agreement_section(results: dict) -> list[str]:
    """The fast path against the eager model and autograd."""
    lines: list[str] = []
    agreement = results.get("models", {}).get("agreement", [])
    if agreement:
        lines += [
            "## Fast path against the eager model",
            "",
            "Jacobian differences relative to autograd's, max over samples with norms over all links "
            "and inputs of a sample (per link: over (sample, link) pairs, where near-zero link "
            "Jacobians make float32 rounding visible; float32 autograd against float64 for scale).",
            "",
            "| model | device | evaluator | max abs diff of d (m) | dd/dq rel diff | dd/dp rel diff "
            "| dd/dq per link | autograd fp32 vs fp64 per link |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for a in agreement:
            lines.append(
                f"| {a['model']} | {a['device']} | {a['fast_path']} "
                f"(kernel: {a.get('values_kernel', 'torch')}{', AMX' if a.get('uses_amx') else ''}, "
                f"{a.get('workers', 1)} workers) | "
                f"{a['values_max_abs_diff_m']:.2e} | {a['dd_dq_max_rel_diff']:.2e} | "
                f"{a['dd_dp_max_rel_diff']:.2e} | {a['dd_dq_max_rel_diff_per_link']:.2e} | "
                f"{a['autograd_fp32_vs_fp64_dd_dq_max_rel_diff_per_link']:.2e} |"
            )
        lines.append("")
    return lines


def _accuracy_section(results: dict) -> list[str]:
    """Every method's errors against the exact labels, beside its time per sample."""
    lines: list[str] = []
    timing = results.get("models", {}).get("timing", [])
    acc = list(results.get("models", {}).get("accuracy", []))
    exact = results.get("exact", {}).get("methods", [])
    if acc or exact:
        meta = results.get("meta", {})
        lines += [
            "## Accuracy against the exact labels",
            "",
            f"On this run's {meta.get('n_samples', 0):,} (q, p) samples, drawn with seed {meta.get('seed')} "
            f"from `{meta.get('data')}`, every link of each: *all* is the RMSE over every (sample, link) "
            "pair, *close* / *far* over the pairs with |d| <= 100 mm / > 100 mm (pooled over links). "
            "A subset's figures: each checkpoint's own, over its whole evaluation set, follow the table.",
            "",
            "| method | model / geometry | samples | us/sample | RMSE all (mm) | close RMSE, pooled (mm) "
            "| far RMSE, pooled (mm) | max error (mm) | sign errors |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for a in acc:
            big = max(
                (r["batch"] for r in timing if r["model"] == a["model"] and r["device"] == a["device"]),
                default=None,
            )
            method = a["method"].split()[-1]
            t = next(
                (
                    r
                    for r in timing
                    if r["model"] == a["model"]
                    and r["device"] == a["device"]
                    and r["method"] == method
                    and r["output"] == "values"
                    and r["batch"] == big
                ),
                None,
            )
            lines.append(
                _acc_row(f"{a['method']} ({a['device']})", a["model"], a, t["us_per_sample"] if t else None)
            )
        for e in exact:
            lines.append(_acc_row(e["method"], f"all {e['links']} links, exact", e, e["us_per_sample"]))
        lines.append("")
        lines += _recorded_lines(results)
        if exact:
            lines += [
                "Exact methods: one point (a sphere of radius 1e-9 m) against each link in a Python loop, "
                "batched forward kinematics included; a BVH mesh distance is never negative inside "
                "(its sign errors are the inside points), the convex hull overstates the link.",
                "",
            ]
    return lines


def _recorded_lines(results: dict) -> list[str]:
    """Each checkpoint's recorded evaluation (rndf-train eval --record, its whole evaluation
    set): the figures that GetModel, rndf-query models and the README give."""
    models = [m for m in results.get("models", {}).get("models", []) if m.get("recorded_evaluation")]
    if not models:
        return []
    mm = lambda x: "-" if x is None else f"{x * 1e3:.2f}"  # noqa: E731
    lines = [
        "Each checkpoint's recorded evaluation (`rndf-train eval --record` on its whole evaluation set; "
        "what `rndf-query models` lists as rmse_all_mm / rmse_close_mm / rmse_far_mm): *all* over every "
        "(sample, link) pair, *close* / *far* the mean over links of each link's RMSE.",
        "",
        "| model | samples | evaluation set | RMSE all (mm) | close RMSE, mean of links (mm) "
        "| far RMSE, mean of links (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for m in models:
        r = m["recorded_evaluation"]
        same = r.get("dataset") == results.get("meta", {}).get("dataset_manifest_sha256")
        dataset = (r.get("dataset") or "-")[:12] + (" (this run's data set)" if same else "")
        lines.append(f"| {m['model_id']} | {r.get('num_samples') or 0:,} | {dataset} | {mm(r['rmse_m'])} | "
                     f"{mm(r.get('rmse_close_m'))} | {mm(r.get('rmse_far_m'))} |")
    lines.append("")
    return lines


def _grpc_section(results: dict) -> list[str]:
    """Through gRPC on loopback: latency, throughput, share of in-process speed, RSS."""
    lines: list[str] = []
    grpc = results.get("grpc", {})
    if grpc.get("requests"):
        lines += [
            "## Through gRPC on loopback (one request at a time)",
            "",
            f"`rndf-server --device cpu` with the server's defaults"
            f"{' and ' + ' '.join(grpc.get('server_args', [])) if grpc.get('server_args') else ''}; "
            "the client is `rndf_client.DistanceClient` in the benchmark's process. Paired requests "
            "alternate (in runs, as in process) with the same batch through `rndf.fast` in the "
            "benchmark's process: the last column is the service's share of that speed.",
            "",
            "| model | mode | configs x points | jacobian | p50 latency (ms) | us/sample | samples/s "
            "| share of in-process |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in grpc["requests"]:
            inproc = r.get("in_process_samples_per_s")
            share = r["samples_per_s"] / inproc if inproc else None
            lines.append(
                f"| {r['model_id']} | {r['mode']} | {r['configs']} x {r['points']:,} | "
                f"{'yes' if r['jacobian'] else 'no'} | {fmt(r['latency_p50_ms'])} | "
                f"{fmt(r['us_per_sample'])} | {fmt(r['samples_per_s'])} | "
                f"{'' if share is None else f'{share:.0%}'} |"
            )
        for r in grpc["requests"]:
            if r.get("server_handler_mean_ms") is not None:
                lines += [
                    "",
                    f"{r['model_id']} cloud {r['configs']} x {r['points']:,}: the server's handler "
                    f"(`rndf_request_seconds`, mean over the {r['requests']} calls) took "
                    f"{fmt(r['server_handler_mean_ms'])} ms of the client's p50 "
                    f"{fmt(r['latency_p50_ms'])} ms; the rest is gRPC transport and the client.",
                ]
        rss = grpc.get("rss_mb", {})
        lines += [
            "",
            f"Server RSS: {fmt(rss.get('VmRSS'), 1)} MB (peak {fmt(rss.get('VmHWM'), 1)} MB) with "
            f"{len(grpc.get('models', []))} models; after start "
            f"{fmt(grpc.get('rss_after_start_mb', {}).get('VmRSS'), 1)} MB.",
            "",
        ]
    elif grpc.get("skipped"):
        lines += [f"gRPC: skipped ({grpc['skipped']}).", ""]
    return lines


def _targets_section(results: dict) -> list[str]:
    """The targets with their measured values."""
    lines: list[str] = []
    if results.get("targets"):
        lines += ["## Targets", "", "| target | measured | goal | met |", "|---|---|---|---|"]
        for t in results["targets"]:
            lines.append(
                f"| {t['target']} | {fmt(t['value'])} | {t['goal']} | "
                f"{'-' if t['passed'] is None else ('yes' if t['passed'] else 'no')} |"
            )
        lines.append("")
    return lines



def _acc_row(method: str, model: str, a: dict, us: float | None) -> str:
    mm = lambda x: "-" if x is None else f"{x * 1e3:.2f}"  # noqa: E731
    return (
        f"| {method} | {model} | {a['samples']:,} | {fmt(us)} | {mm(a['rmse_m'])} | "
        f"{mm(a['rmse_close_m'])} | {mm(a['rmse_far_m'])} | {mm(a['max_abs_error_m'])} | "
        f"{a['sign_errors']:,} ({a['sign_error_rate'] * 100:.2f} %) |"
    )
