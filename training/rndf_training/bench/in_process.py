"""RNDF in the benchmark's process: eager and fast, values and values + dd/dq, per model, device
and batch size; their accuracy, and the fast path's agreement with the eager one."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from rndf_training.bench.samples import accuracy
from rndf_training.bench.settings import Settings
from rndf_training.bench.timing import measure_side_by_side

__all__ = ["bench_models"]


def bench_models(settings: Settings, samples: dict[str, Any], record: Callable[[str], None]) -> dict:
    """In-process timings (eager and fast, values and values + dd/dq), accuracy and the
    fast path's agreement with the eager one, for every model and device."""
    import torch

    from rndf.checkpoint import load_checkpoint
    from rndf.fast import fast_evaluator

    timing, acc, agreement, models = [], [], [], []
    for path in settings.models:
        for device_name in settings.devices:
            device = torch.device(device_name)
            checkpoint = load_checkpoint(path, device=device)
            config = checkpoint.config
            name = f"{checkpoint.model_id} ({config.describe()})"
            if device_name == settings.devices[0]:
                models.append(
                    {
                        "model_id": checkpoint.model_id,
                        "path": str(path),
                        "arch": config.arch,
                        "k": config.k,
                        "n_joints": config.n_joints,
                        "n_links": config.n_links,
                        # the checkpoint's own figures (rndf-train eval --record, its whole
                        # evaluation set): what GetModel, rndf-query models and the README give
                        "recorded_evaluation": recorded_figures(checkpoint.evaluation),
                    }
                )
            q_all = torch.from_numpy(samples["q"]).to(device)
            p_all = torch.from_numpy(samples["p"]).to(device)
            if q_all.shape[1] != config.n_joints or samples["sdf"].shape[1] != config.n_links:
                raise SystemExit(
                    f"{path}: the model takes {config.n_joints} joints and gives "
                    f"{config.n_links} links; the data set has {q_all.shape[1]} and "
                    f"{samples['sdf'].shape[1]}"
                )
            fast = fast_evaluator(checkpoint.network, workers=settings.fast_workers)
            for row in _time_methods(settings, checkpoint, name, device_name, fast, q_all, p_all):
                timing.append(row)
                record(
                    f"{name} {device_name} {row['method']} {row['output']} batch {row['batch']}: "
                    f"{row['us_per_sample']:.3f} us/sample"
                )
            # accuracy against the exact labels, and fast against eager, on every sample
            d_eager, d_fast = _distances(checkpoint.network, fast, q_all, p_all)
            for method, d in (("eager", d_eager), ("fast", d_fast)):
                acc.append(
                    {
                        "method": f"RNDF {method}",
                        "model": name,
                        "device": device_name,
                        **accuracy(d, samples["sdf"]),
                    }
                )
            record(_accuracy_line(name, device_name, acc[-1], checkpoint.evaluation, settings))
            agreement.append(_agreement(path, checkpoint.network, fast, q_all, p_all, d_eager, d_fast,
                                        name, device_name))
    return {"timing": timing, "accuracy": acc, "agreement": agreement, "models": models}


def recorded_figures(evaluation: dict[str, Any]) -> dict[str, Any] | None:
    """The RMSEs of a checkpoint's evaluation record (metres), or None where it has none."""
    if evaluation.get("rmse_m") is None:
        return None
    keys = ("rmse_m", "rmse_close_m", "rmse_far_m", "num_samples", "dataset")
    return {key: evaluation.get(key) for key in keys}


def _accuracy_line(name: str, device_name: str, acc: dict, evaluation: dict[str, Any],
                   settings: Settings) -> str:
    """The fast path's RMSEs on the benchmark's samples, each named, beside the checkpoint's own."""
    mm = lambda x: "-" if x is None else f"{x * 1e3:.2f}"  # noqa: E731
    line = (f"{name} {device_name} fast: RMSE on the {acc['samples']:,} samples drawn from {settings.data}: "
            f"all {mm(acc['rmse_m'])} mm, close {mm(acc['rmse_close_m'])} mm (pooled over links)")
    recorded = recorded_figures(evaluation)
    if recorded:
        n = recorded["num_samples"]
        line += (f"; its evaluation record ({f'{n:,}' if n else 'all'} samples of its set): "
                 f"all {mm(recorded['rmse_m'])} mm, close {mm(recorded['rmse_close_m'])} mm (mean of links)")
    return line


def _time_methods(settings: Settings, checkpoint: Any, name: str, device_name: str, fast: Any,
                  q_all: Any, p_all: Any) -> list[dict]:
    """One model on one device: a row per method, output and batch size (batches beyond the
    samples left out), in the table's order. q_all (n, m), p_all (n, 3) on the device."""
    import torch

    from rndf.fast import EagerEvaluator, FastRNDF

    net, config, device = checkpoint.network, checkpoint.config, q_all.device
    n_samples = q_all.shape[0]
    eager_chunked = EagerEvaluator(net)
    sync = torch.cuda.synchronize if device.type == "cuda" else None

    def eager_values(q, p, net=net):
        with torch.inference_mode():
            return net(q, p)

    methods = {
        ("eager", "values"): eager_values,  # the whole batch in one call
        ("fast", "values"): fast.distance,
        ("eager", "values+jacobian"): eager_chunked.distance_and_jacobian,
        ("fast", "values+jacobian"): fast.distance_and_jacobian,
    }
    # Per batch size, eager values, fast values and fast values + dd/dq are timed
    # side by side (alternating runs of calls), so that the ratios of the targets
    # share the machine's state; the slow eager Jacobian is timed on its own.
    groups = [
        [("eager", "values"), ("fast", "values"), ("fast", "values+jacobian")],
        [("eager", "values+jacobian")],
    ]
    if getattr(fast, "uses_amx", False):  # and what AMX gains, in the same runs
        fast_fp32 = FastRNDF(net, workers=settings.fast_workers, amx=False)
        methods[("fast-fp32", "values")] = fast_fp32.distance
        groups[0].insert(2, ("fast-fp32", "values"))
    rows: dict[tuple[str, str, int], dict] = {}
    for batch in settings.batches:
        if batch > n_samples:
            continue
        q, p = q_all[:batch], p_all[:batch]
        for group in groups:
            plans = {}
            for method, output in group:
                # the eager methods are slow: fewer repetitions at large batches
                slow = batch * (30 if method == "eager" else 1) >= 2e5
                plans[(method, output)] = (
                    lambda fn=methods[(method, output)], q=q, p=p: fn(q, p),
                    settings.min_time_s / 4 if slow else settings.min_time_s,
                    1 if batch >= 16384 and method == "eager" else 3,
                )
            for (method, output), t in measure_side_by_side(plans, sync=sync).items():
                rows[(method, output, batch)] = {
                    "model": name,
                    "model_id": checkpoint.model_id,
                    "arch": config.arch,
                    "k": config.k,
                    "device": device_name,
                    "method": method,
                    "output": output,
                    "batch": batch,
                    "us_per_sample": t["median_s"] / batch * 1e6,
                    "us_per_sample_best": t["min_s"] / batch * 1e6,
                    "samples_per_s": batch / t["median_s"],
                    "reps": t["reps"],
                }
    return [  # the table's order
        rows[(method, output, batch)]
        for (method, output) in methods
        for batch in settings.batches
        if (method, output, batch) in rows
    ]


def _distances(net: Any, fast: Any, q_all: Any, p_all: Any) -> tuple[np.ndarray, np.ndarray]:
    """(eager, fast) distances (n, L) of every sample, numpy."""
    import torch

    n_samples = q_all.shape[0]
    with torch.inference_mode():
        d_eager = (
            torch.cat(
                [net(q_all[i : i + 8192], p_all[i : i + 8192]) for i in range(0, n_samples, 8192)]
            )
            .cpu()
            .numpy()
        )
    d_fast = fast.distance(q_all, p_all).cpu().numpy()
    return d_eager, d_fast


def _agreement(path: Any, net: Any, fast: Any, q_all: Any, p_all: Any, d_eager: np.ndarray,
               d_fast: np.ndarray, name: str, device_name: str) -> dict:
    """The fast path against the eager model: values, and dd/dq and dd/dp against autograd in
    float32 and float64, on the first 2,048 samples."""
    import torch

    from rndf.checkpoint import load_checkpoint
    from rndf.networks import distance_and_jacobian

    device = q_all.device
    n_samples = q_all.shape[0]
    n_jac = min(n_samples, 2048)
    qj, pj = q_all[:n_jac], p_all[:n_jac]
    with torch.no_grad():
        ref = distance_and_jacobian(net, qj, pj, wrt_q=True, wrt_p=True)
        net64 = load_checkpoint(path, device=device, dtype=torch.float64).network
        exact = distance_and_jacobian(net64, qj.double(), pj.double(), wrt_q=True, wrt_p=True)
    got = fast.distance_and_jacobian(qj, pj, wrt_q=True, wrt_p=True)
    return {
        "model": name,
        "device": device_name,
        "fast_path": type(fast).__name__,
        "values_kernel": getattr(fast, "values_kernel", "torch"),
        "uses_amx": bool(getattr(fast, "uses_amx", False)),
        "workers": getattr(fast, "workers", 1),
        "values_max_abs_diff_m": float(np.abs(d_fast - d_eager).max()),
        # max over samples of |J_fast - J_autograd| / |J_autograd|, norms over all
        # links and inputs of a sample (the acceptance criterion)
        "dd_dq_max_rel_diff": _relative(got.dd_dq, ref.dd_dq),
        "dd_dp_max_rel_diff": _relative(got.dd_dp, ref.dd_dp),
        # the same per (sample, link): dominated by links whose dd/dq is nearly
        # zero (the base link's is exactly zero), where float32 rounding is all
        # there is; float32 autograd against float64 shows that floor
        "dd_dq_max_rel_diff_per_link": _relative(got.dd_dq, ref.dd_dq, per_link=True),
        "autograd_fp32_vs_fp64_dd_dq_max_rel_diff_per_link": _relative(
            ref.dd_dq.double(), exact.dd_dq, per_link=True
        ),
        "fast_vs_fp64_dd_dq_max_rel_diff": _relative(got.dd_dq.double(), exact.dd_dq),
        "jacobian_samples": n_jac,
    }


def _relative(got, want, per_link: bool = False) -> float:
    """max over samples (or over (sample, link) pairs) of |got - want| / |want|."""
    if got.shape[0] == 0:
        return 0.0
    if per_link:
        diff, norm = (got - want).norm(dim=-1), want.norm(dim=-1)
    else:
        diff, norm = (got - want).flatten(1).norm(dim=1), want.flatten(1).norm(dim=1)
    return float((diff / norm.clamp_min(1e-12)).max())
