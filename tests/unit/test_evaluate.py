"""Evaluation metrics against hand-computed numpy, and the Jacobian check on analytic fields."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rndf_training.evaluate import (
    BAND_EDGES_MM,
    DistanceAccumulator,
    EvalConfig,
    distance_metrics,
    finite_difference_jacobian,
    jacobian_agreement,
    report_markdown,
)

# 5 samples x 2 links, metres. Link 0: close, close, far, close, far; link 1: far, close x4.
TRUE = np.array([[0.05, 0.20],
                 [-0.01, 0.02],
                 [0.15, 0.10],
                 [0.00, -0.03],
                 [0.40, 0.05]])
ERR = np.array([[0.001, -0.004],
                [0.002, 0.030],   # link 1: true 0.02 (collided) predicted 0.05 (free)
                [-0.003, 0.001],
                [0.000, 0.002],
                [0.010, -0.030]])  # link 1: true 0.05 (free) predicted 0.02 (collided)
PRED = TRUE + ERR


def _rmse_mm(e):
    return float(np.sqrt(np.mean(np.square(e))) * 1e3)


def test_close_far_split_and_averages():
    m = distance_metrics(PRED, TRUE, ["a", "b"])
    close = np.abs(TRUE) <= 0.1
    l0, l1 = m["per_link"]
    assert (l0["n_close"], l0["n_far"], l1["n_close"], l1["n_far"]) == (3, 2, 4, 1)
    assert l0["rmse_close_mm"] == pytest.approx(_rmse_mm(ERR[close[:, 0], 0]))
    assert l0["rmse_far_mm"] == pytest.approx(_rmse_mm(ERR[~close[:, 0], 0]))
    assert l1["rmse_close_mm"] == pytest.approx(_rmse_mm(ERR[close[:, 1], 1]))
    assert l1["rmse_far_mm"] == pytest.approx(4.0)
    assert l0["rmse_mm"] == pytest.approx(_rmse_mm(ERR[:, 0]))
    assert l0["bias_mm"] == pytest.approx(ERR[:, 0].mean() * 1e3)
    assert l1["mae_mm"] == pytest.approx(np.abs(ERR[:, 1]).mean() * 1e3)
    assert m["pooled"]["mae_mm"] == pytest.approx(np.abs(ERR).mean() * 1e3)
    # mean of per-link RMSEs vs one RMSE over all (sample, link) pairs: they differ here
    mean_close = (l0["rmse_close_mm"] + l1["rmse_close_mm"]) / 2
    assert m["mean_of_links"]["rmse_close_mm"] == pytest.approx(mean_close)
    assert m["pooled"]["rmse_close_mm"] == pytest.approx(_rmse_mm(ERR[close]))
    assert m["pooled"]["rmse_far_mm"] == pytest.approx(_rmse_mm(ERR[~close]))
    assert m["pooled"]["rmse_close_mm"] != pytest.approx(mean_close)
    assert m["pooled"]["n_close"] == 7 and m["n_samples"] == 5


def test_max_error_accuracy_and_min_over_links():
    m = distance_metrics(PRED, TRUE)
    l0, l1 = m["per_link"]
    assert l0["max_abs_error_mm"] == pytest.approx(10.0)
    assert l0["max_abs_error_close_mm"] == pytest.approx(2.0)
    assert l1["max_abs_error_mm"] == pytest.approx(30.0)
    assert m["max_abs_error_mm"] == pytest.approx(30.0)
    assert l0["link"] == "link_0"
    # link 0: true collided (d < 30 mm) at rows 1, 3; predictions agree everywhere
    assert (l0["accuracy"], l0["collided_true"], l0["false_free"], l0["false_collided"]) == (1.0, 2, 0, 0)
    # link 1: rows 1 and 3 truly collided; row 1 predicted free, row 4 wrongly collided
    assert (l1["collided_true"], l1["false_free"], l1["false_collided"]) == (2, 1, 1)
    assert l1["accuracy"] == pytest.approx(3 / 5)
    assert m["mean_of_links"]["accuracy"] == pytest.approx(0.8)
    assert m["pooled"]["accuracy"] == pytest.approx(0.8)
    # min over links: true mins 0.05, -0.01, 0.10, -0.03, 0.05; predicted 0.051, -0.008, 0.101,
    # -0.028, 0.02 -> only row 4 is misclassified (predicted collided)
    mn = m["min_over_links"]
    t_min, p_min = TRUE.min(1), PRED.min(1)
    expected_acc = np.mean((t_min < 0.03) == (p_min < 0.03))
    assert mn["accuracy"] == pytest.approx(expected_acc) == pytest.approx(0.8)
    assert (mn["collided_true"], mn["false_free"], mn["false_collided"]) == (2, 0, 1)
    assert mn["rmse_close_mm"] == pytest.approx(_rmse_mm(p_min - t_min))


def test_ratio_and_perfect_predictions():
    m = distance_metrics(PRED, TRUE, ["a", "b"])
    ratio = m["close_rmse_ratio"]
    l0, l1 = m["per_link"]
    assert ratio["value"] == pytest.approx(l1["rmse_close_mm"] / l0["rmse_close_mm"])
    assert ratio["worst_link"] == "b" and ratio["first_link"] == "a"
    assert ratio["met"] is (ratio["value"] <= 1.5)
    perfect = distance_metrics(TRUE, TRUE)
    assert perfect["pooled"]["rmse_close_mm"] == 0 and perfect["pooled"]["rmse_far_mm"] == 0
    assert perfect["max_abs_error_mm"] == 0 and perfect["pooled"]["accuracy"] == 1.0
    assert perfect["min_over_links"]["accuracy"] == 1.0
    assert perfect["close_rmse_ratio"]["value"] is None  # 0 / 0


def test_batching_does_not_change_the_result():
    acc = DistanceAccumulator(2)
    acc.update(PRED[:2], TRUE[:2])
    acc.update(PRED[2:2], TRUE[2:2])  # empty batch
    acc.update(PRED[2:], TRUE[2:])
    streamed, whole = acc.result(), distance_metrics(PRED, TRUE)
    for a, b in zip(streamed["per_link"], whole["per_link"]):
        assert a == pytest.approx(b)
    assert streamed["pooled"] == pytest.approx(whole["pooled"])


def test_rmse_by_band_of_true_distance():
    # one link; true distances on both sides of every band edge (mm): a band's edge is its own
    true_mm = np.array([-50.0, -30.0, -29.0, -10.0, -5.0, 0.0, 5.0, 10.0, 20.0, 30.0, 60.0, 100.0, 250.0,
                        300.0, 500.0, 800.0, 950.0])
    err_mm = np.arange(1.0, len(true_mm) + 1)
    true = (true_mm / 1e3)[:, None]
    bands = distance_metrics(true + (err_mm / 1e3)[:, None], true)["by_band"]
    assert bands["edges_mm"] == list(BAND_EDGES_MM)
    assert bands["labels"][0] == "<= -30" and bands["labels"][-1] == "> 800"
    expected_members = [[0, 1], [2, 3], [4, 5], [6, 7], [8, 9], [10, 11], [12, 13], [14, 15], [16]]
    link = bands["per_link"][0]
    assert link["n"] == [len(m) for m in expected_members] == bands["pooled"]["n"]
    for got, members in zip(link["rmse_mm"], expected_members):
        assert got == pytest.approx(float(np.sqrt(np.mean(err_mm[members] ** 2))))
    # a band without samples is None, and pooled is one RMSE over the links' pairs of the band
    m = distance_metrics(PRED, TRUE)["by_band"]
    assert m["per_link"][0]["rmse_mm"][0] is None and m["pooled"]["n"][0] == 1  # link 1's -0.03
    assert m["pooled"]["rmse_mm"][0] == pytest.approx(2.0)
    close = (np.abs(TRUE) <= 0.1) & (TRUE > 0.03)
    assert m["pooled"]["rmse_mm"][5] == pytest.approx(_rmse_mm(ERR[close]))


def test_a_link_without_close_points_is_none_and_skipped_in_the_mean():
    true = np.array([[0.5, 0.05], [0.6, 0.02]])
    m = distance_metrics(true + 0.001, true)
    assert m["per_link"][0]["rmse_close_mm"] is None
    assert m["per_link"][0]["max_abs_error_close_mm"] is None
    assert m["mean_of_links"]["rmse_close_mm"] == pytest.approx(1.0)
    assert m["close_rmse_ratio"]["value"] is None


def test_shape_and_config_errors():
    with pytest.raises(ValueError, match="shape"):
        distance_metrics(PRED, TRUE[:, :1])
    with pytest.raises(ValueError, match="iso-resolution"):
        EvalConfig(iso_resolution=2)
    with pytest.raises(ValueError, match="jacobian-samples"):
        EvalConfig(jacobian_samples=-1)


# ------------------------------------------------------------------------ Jacobians
A = np.array([[0.0, 0.0, 0.0],    # link 0 does not move with q
              [0.3, -0.2, 0.0],
              [0.1, 0.5, -0.4]])  # (L, m)


def _analytic(q, p):
    """d_l = sum_j A_lj sin(q_j) + 0.5 |p|^2 + 0.05 (numpy or torch)."""
    if isinstance(q, torch.Tensor):
        a = torch.as_tensor(A, dtype=q.dtype)
        return torch.sin(q) @ a.T + 0.5 * (p**2).sum(-1, keepdim=True) + 0.05
    return np.sin(q) @ A.T + 0.5 * (p**2).sum(-1, keepdims=True) + 0.05


class AnalyticNet(torch.nn.Module):
    n_joints, n_links = 3, 3

    def __init__(self, sign: float = 1.0):
        super().__init__()
        self.sign = sign

    def forward(self, q, p):
        return self.sign * _analytic(q, p)


class AnalyticField:
    """Ground-truth stub with the interface of RobotDistanceField.signed_distances."""

    def signed_distances(self, q, points):  # (C, m), (C, P, 3) -> (C, P, L)
        return _analytic(q[:, None, :], points)


def _samples(n=40, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    p = rng.uniform(-0.2, 0.2, (n, 3)).astype(np.float32)
    return q, p, _analytic(q.astype(np.float64), p.astype(np.float64))


def test_finite_difference_jacobian_matches_the_analytic_gradient():
    q, p, _ = _samples(10)
    jac = finite_difference_jacobian(AnalyticField(), q, p, h=1e-4)
    expected = A[None, :, :] * np.cos(q.astype(np.float64))[:, None, :]  # (N, L, m)
    assert jac.shape == (10, 3, 3)
    np.testing.assert_allclose(jac, expected, atol=1e-8)


def test_jacobian_agreement_cosine_one_for_the_true_gradient():
    q, p, sdf = _samples()
    sdf = np.clip(sdf, -0.09, 0.09)  # keep every pair in the 2 < |d| <= 100 mm band ...
    sdf[np.abs(sdf) <= 0.002] = 0.05  # ... whatever the analytic values are
    r = jacobian_agreement(AnalyticNet(), AnalyticField(), q, p, sdf, ["base", "l1", "l2"])
    assert r["per_link"][0]["pairs"] == 0 and r["per_link"][0]["static_pairs"] == 40
    assert r["static_pairs"] == 40 and r["pairs"] == 80
    assert r["overall"]["cosine"]["p10"] == pytest.approx(1.0, abs=1e-6)
    assert r["overall"]["cosine"]["median"] == pytest.approx(1.0, abs=1e-6)
    assert r["overall"]["relative_error"]["median"] < 1e-5
    assert r["per_link"][2]["cosine"]["mean"] == pytest.approx(1.0, abs=1e-6)
    assert r["per_link"][0]["cosine"]["median"] is None

    flipped = jacobian_agreement(AnalyticNet(-1.0), AnalyticField(), q, p, sdf)
    assert flipped["overall"]["cosine"]["median"] == pytest.approx(-1.0, abs=1e-6)
    assert flipped["overall"]["relative_error"]["median"] == pytest.approx(2.0, abs=1e-4)


def test_jacobian_band_selects_pairs():
    q, p, _ = _samples(4)
    sdf = np.array([[0.05, 0.001, 0.2]] * 4)  # link 1 too close, link 2 too far
    r = jacobian_agreement(AnalyticNet(), AnalyticField(), q, p, sdf)
    assert [x["pairs"] for x in r["per_link"]] == [0, 0, 0]
    assert r["static_pairs"] == 4 and r["overall"]["cosine"]["n"] == 0


def test_report_markdown_handles_missing_sections():
    results = {
        "model": {"model_id": "m", "model_version": "1", "path": "m.safetensors", "parameters": 10,
                  "robot": "r", "urdf_sha256": "0" * 64, "network": {"arch": "njsdf", "k": 64}},
        "dataset": {"path": "d", "manifest_sha256": "1" * 64, "seed": 1, "n_configs": 1,
                    "points_per_config": 5, "n_samples": 5, "held_out": False},
        "device": "cpu", "hardware": "x", "dtype": "float32", "settings": {"chunk_size": 4},
        "timing": {"inference_seconds": 0.0, "samples_per_s": None, "total_seconds": 0.1},
        "distance": distance_metrics(PRED, TRUE, ["a", "b"]),
        "jacobian": None, "isosurface": [], "paper_table_i": None,
    }
    text = report_markdown(results)
    assert "| a | 3 |" in text and "**pooled**" in text and "THE TRAINING SET" in text
    assert "Jacobian" not in text and "Isosurface" not in text
    # the band table: link a has no sample at d <= -30 mm
    assert "### RMSE by true distance" in text and "| a | n/a | 2.00 |" in text
    del results["distance"]["by_band"]  # a report written before the band table
    assert "RMSE by true distance" not in report_markdown(results)


def _report_results(pred):
    return {
        "model": {"model_id": "m", "model_version": "1", "path": "m.safetensors", "parameters": 10,
                  "robot": "r", "urdf_sha256": "0" * 64, "network": {"arch": "rndf", "k": 64}},
        "dataset": {"path": "d", "manifest_sha256": "1" * 64, "seed": 1, "n_configs": 1,
                    "points_per_config": 5, "n_samples": 5, "held_out": True},
        "device": "cpu", "hardware": "x", "dtype": "float32", "settings": {"chunk_size": 4},
        "timing": {"inference_seconds": 0.0, "samples_per_s": None, "total_seconds": 0.1},
        "distance": distance_metrics(pred, TRUE, ["a", "b"]),
        "jacobian": None, "isosurface": [], "paper_table_i": None,
    }


def test_the_ratio_is_shown_without_a_verdict_and_judged_only_with_targets():
    even = _report_results(TRUE + np.array([0.001, 0.0012]))  # every error 1 / 1.2 mm: ratio 1.2
    text = report_markdown(even)
    assert "Worst / first link close RMSE: b / a = 1.20" in text
    assert "target" not in text.lower() and "met" not in text.split()
    judged = report_markdown(even, targets=True)
    assert judged.startswith(text.rstrip("\n"))
    assert "## This project's targets (--targets)" in judged
    assert "- worst / first link close RMSE <= 1.5 (uniform accuracy over the links): 1.20: met" in judged
    uneven = report_markdown(_report_results(TRUE + np.array([0.001, 0.002])), targets=True)
    assert "= 2.00" in uneven and "2.00: NOT met" in uneven


def test_a_model_far_off_gets_no_ratio_and_no_verdict():
    off = _report_results(TRUE + 0.2)  # a 1-epoch model, 200 mm off on every link: ratio 1.00
    assert off["distance"]["close_rmse_ratio"]["value"] == pytest.approx(1.0)
    text = report_markdown(off)
    assert ("Worst / first link close RMSE: not shown: the close RMSE (mean of links) is 200.00 mm, "
            "above 10 mm, where a ratio of the links' errors says nothing") in text
    assert "1.00" not in text and "met" not in text.split()
    judged = report_markdown(off, targets=True)
    assert "1.5 (uniform accuracy over the links): not judged: the close RMSE" in judged
    assert " met" not in judged
