"""``rndf-train fit`` under torchrun: 2 CPU processes (gloo) train the weights 1 process trains with
the same seed and global batch, by the C kernel's gradients and by autograd; rank 0 alone writes
the run; a run resumes under torchrun.

This file is also torchrun's script for the gradient test (``__main__`` at the bottom)."""

from __future__ import annotations

import copy
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from rndf.checkpoint import load_checkpoint
from rndf_training.cli import main

TORCHRUN = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
FIT = ["--batch-size", "128", "--warmup-steps", "5", "--lr", "3e-3", "--val-fraction", "0.1",
       "--quiet", "--threads", "1", "--seed", "4"]
# float32 sums in another order (each rank's slice, then the all-reduce) over 135 Adam steps
WEIGHT_TOLERANCE = 1e-5
BATCH, M, L = 63, 7, 8  # the gradient test's global batch: uneven slices (32 and 31)


def _torchrun(args: list[str], timeout: float = 600) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run([*TORCHRUN, *args], capture_output=True, text=True, timeout=timeout, env=env)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


def _batch_and_network():
    """The gradient test's global batch q (B, m), p (B, 3), y (B, L), loss weights (B, L), and a
    small RNDF (the same in every process: seeded)."""
    from rndf.networks import NetworkConfig, build_network
    from rndf_training.train import loss_weights

    generator = torch.Generator().manual_seed(1)
    q = torch.rand(BATCH, M, generator=generator) * 2 - 1
    p = torch.rand(BATCH, 3, generator=generator) * 2 - 1
    y = torch.rand(BATCH, L, generator=generator) * 0.4 - 0.1
    torch.manual_seed(2)
    network = build_network(NetworkConfig(arch="rndf", n_joints=M, n_links=L, k=64))
    return q, p, y, loss_weights(y, 4.0), network


def _autograd_gradients(network, q, p, y, weights) -> tuple[list[torch.Tensor], float, float]:
    """Autograd's gradients of the (weighted) RMSE, in network.parameters()' order; (rmse, weight sum)."""
    network.zero_grad(set_to_none=True)
    sq_err = (network(q, p) - y) ** 2
    mse = sq_err.mean() if weights is None else (weights * sq_err).sum() / weights.sum()
    loss = torch.sqrt(mse)
    loss.backward()
    weight_sum = y.numel() if weights is None else float(weights.sum(dtype=torch.float64))
    return [param.grad for param in network.parameters()], float(loss.detach()), weight_sum


def _gradient_worker(out: str) -> None:
    """torchrun's process: this rank's slice of the batch, its gradients reduced to the global
    batch's by Distributed.reduce_rmse_gradients, native and autograd; rank 0 saves them."""
    import torch.distributed as dist

    from rndf_training.native_step import NativeLoss
    from rndf_training.train.distributed import Distributed

    dist.init_process_group("gloo")
    distributed = Distributed(rank=dist.get_rank(), world_size=dist.get_world_size())
    q, p, y, weights, network = _batch_and_network()
    share = distributed.share(torch.arange(BATCH))
    results = {"share": len(share)}
    for weighted in (False, True):
        w = weights[share] if weighted else None
        grads, rmse, weight_sum = _autograd_gradients(network, q[share], p[share], y[share], w)
        sse, total = distributed.reduce_rmse_gradients(grads, rmse, weight_sum)
        results[("autograd", weighted)] = ([g.clone() for g in grads], sse, total)
        native_network = copy.deepcopy(network)
        native = NativeLoss(native_network, threads=1)
        rmse = float(native(q[share], p[share], y[share], w))
        weight_sum = y[share].numel() if w is None else float(w.sum(dtype=torch.float64))
        sse, total = distributed.reduce_rmse_gradients([native.flat.grad], rmse, weight_sum)
        results[("native", weighted)] = ([param.grad.clone() for param in native_network.parameters()],
                                         sse, total)
    if distributed.is_main:
        torch.save(results, out)
    dist.destroy_process_group()


def test_reduced_gradients_are_the_global_batch_rmse_gradient(tmp_path):
    """Each rank's gradient of its own slice's RMSE, reduced, is the gradient of the whole batch's
    RMSE (not the ranks' average): native and autograd, plain and weighted, uneven slices."""
    from rndf.native import NativeForward, NativeUnavailable

    q, p, y, weights, network = _batch_and_network()
    try:
        NativeForward(copy.deepcopy(network), amx=False)
    except NativeUnavailable:
        pytest.skip("the native kernel cannot be built here")
    out = tmp_path / "gradients.pt"
    _torchrun([__file__, str(out)])
    results = torch.load(out, weights_only=False)
    assert results["share"] == 32  # rank 0's slice; rank 1's is 31
    for weighted in (False, True):
        w = weights if weighted else None
        expected, rmse, weight_sum = _autograd_gradients(network, q, p, y, w)
        for path in ("autograd", "native"):
            grads, sse, total = results[(path, weighted)]
            assert total == pytest.approx(weight_sum, rel=1e-6)
            assert sse == pytest.approx(rmse ** 2 * weight_sum, rel=1e-5)
            for got, want in zip(grads, expected, strict=True):
                torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
        # the ranks' average of their own RMSE gradients is not it (what DDP's hooks would give)
        halves = [_autograd_gradients(copy.deepcopy(network), q[s], p[s], y[s],
                                      None if w is None else w[s])[0]
                  for s in (slice(0, 32), slice(32, BATCH))]
        averaged = [(a + b) / 2 for a, b in zip(*halves, strict=True)]
        assert not all(torch.allclose(a, e, rtol=1e-4, atol=1e-6)
                       for a, e in zip(averaged, expected, strict=True))


# ------------------------------------------------------------------ whole runs
@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp") / "data"
    assert main(["data", "--configs", "200", "--points-per-link", "4", "--shard-size", "50",
                 "--seed", "3", "--out", str(out), "--workers", "1", "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def runs(tiny_data, tmp_path_factory):
    """Three epochs (45 steps each) by 1 process and by 2, with the C kernel and with autograd;
    and a run stopped after its first epoch, then resumed by 2 processes under torchrun."""
    root = tmp_path_factory.mktemp("runs")
    data = ["--data", str(tiny_data), "--epochs", "3", *FIT]
    done = {}
    for native in ("on", "off"):
        assert main(["fit", *data, "--native", native, "--out", str(root / f"one-{native}")]) == 0
        done[f"two-{native}"] = _torchrun(["-m", "rndf_training.cli", "fit", *data, "--native", native,
                                           "--out", str(root / f"two-{native}")])
    resumed = str(root / "two-resumed")
    # a time budget spent after the first epoch (checked before each), by one process; then the
    # rest with --resume under torchrun, by two
    assert main(["fit", *data, "--max-minutes", "1e-6", "--out", resumed]) == 0
    first = _rows(root / "two-resumed" / "log.csv")
    _torchrun(["-m", "rndf_training.cli", "fit", *data, "--max-minutes", "0", "--resume", "--out", resumed])
    return root, done, first


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _weights(run: Path) -> dict[str, torch.Tensor]:
    return torch.load(run / "state.pt", weights_only=False)["network"]


def _max_difference(a: Path, b: Path) -> float:
    wa, wb = _weights(a), _weights(b)
    assert wa.keys() == wb.keys()
    return max(float((wa[k] - wb[k]).abs().max()) for k in wa)


@pytest.mark.slow
@pytest.mark.parametrize("native", ["on", "off"])
def test_two_processes_train_the_weights_of_one(runs, native):
    root, _, _ = runs
    assert _max_difference(root / f"one-{native}", root / f"two-{native}") < WEIGHT_TOLERANCE
    one, two = _rows(root / f"one-{native}" / "log.csv"), _rows(root / f"two-{native}" / "log.csv")
    assert [r["epoch"] for r in two] == ["1", "2", "3"]  # one row per epoch: rank 0 alone writes
    for a, b in zip(one, two, strict=True):  # the global batch's training and the whole validation RMSE
        for key in ("train_rmse_mm", "val_rmse_mm", "val_objective_mm"):
            assert float(b[key]) == pytest.approx(float(a[key]), rel=1e-5)
    summary = json.loads((root / f"two-{native}" / "summary.json").read_text())
    assert summary["processes"] == 2
    assert summary["gradients"] == ("rndf C kernel" if native == "on" else "torch autograd")
    checkpoint = load_checkpoint(root / f"two-{native}" / "best.safetensors")
    assert checkpoint.training["processes"] == 2


@pytest.mark.slow
def test_the_c_kernel_and_autograd_train_the_same_weights_under_torchrun(runs):
    root, _, _ = runs
    assert _max_difference(root / "two-on", root / "two-off") < WEIGHT_TOLERANCE


@pytest.mark.slow
def test_rank_zero_alone_writes_and_reports(runs):
    root, done, _ = runs
    out = done["two-on"].stdout
    assert out.count("checkpoint: ") == 1 and out.count("best validation RMSE") == 1
    assert sorted(p.name for p in (root / "two-on").iterdir()) == sorted(
        p.name for p in (root / "one-on").iterdir())
    assert not list((root / "two-on").glob("*.tmp"))


@pytest.mark.slow
def test_a_run_resumes_under_torchrun(runs):
    root, _, first = runs
    assert [r["epoch"] for r in first] == ["1"]
    assert [r["epoch"] for r in _rows(root / "two-resumed" / "log.csv")] == ["1", "2", "3"]
    # every rank continued from the saved state (rank 0 read it, every rank loaded it), with
    # another number of processes than it was saved by: the weights of the uninterrupted runs
    assert _max_difference(root / "one-on", root / "two-resumed") < WEIGHT_TOLERANCE
    summary = json.loads((root / "two-resumed" / "summary.json").read_text())
    assert summary["epochs_done"] == 3 and summary["processes"] == 2


def test_a_batch_smaller_than_the_processes_is_refused(tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # refused before the (here missing) dataset is read
    done = subprocess.run([*TORCHRUN, "-m", "rndf_training.cli", "fit", "--data", str(tmp_path / "none"),
                           "--out", str(tmp_path / "r"), "--epochs", "1", "--batch-size", "1", "--quiet"],
                          capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode != 0
    assert "batch_size 1 is smaller than the 2 processes" in done.stdout + done.stderr


if __name__ == "__main__":  # torchrun's script for the gradient test
    _gradient_worker(sys.argv[1])
