"""Where the same accuracy figure appears, it is the same number under the same name: a bundled
checkpoint's evaluation record, GetModel's Accuracy, rndf-query models, the bench's table of
recorded figures and the README."""

from __future__ import annotations

from pathlib import Path

import pytest

from rndf.bundled import bundled_model_dir
from rndf.checkpoint import read_metadata
from rndf_client import query_cli
from rndf_client._gen.rndf.v1 import model_pb2
from rndf_client._messages import parse_model
from rndf_server.codec import _accuracy
from rndf_training.bench.in_process import _accuracy_line, recorded_figures
from rndf_training.bench.report import _recorded_lines
from rndf_training.bench.settings import Settings

README = Path(__file__).resolve().parents[2] / "README.md"
BUNDLED = sorted(bundled_model_dir().glob("*.safetensors"))


def _mm(x: float) -> str:
    return f"{x * 1e3:.2f}"


@pytest.mark.parametrize("path", BUNDLED, ids=lambda p: p.stem)
def test_the_record_getmodel_and_rndf_query_agree(path):
    evaluation = read_metadata(path)["evaluation"]
    message = model_pb2.Model(id=path.stem, version="1", robot=model_pb2.Robot(name="iiwa"))
    message.accuracy.CopyFrom(_accuracy(evaluation))
    accuracy = parse_model(message).accuracy
    assert accuracy is not None
    expected = [_mm(evaluation[k]) for k in ("rmse_m", "rmse_close_m", "rmse_far_m")]
    assert query_cli._rmse_columns(accuracy) == expected
    assert query_cli.RMSE_COLUMNS == ("rmse_all_mm", "rmse_close_mm", "rmse_far_mm")

    results = {"meta": {"dataset_manifest_sha256": evaluation["dataset"]},
               "models": {"models": [{"model_id": path.stem,
                                      "recorded_evaluation": recorded_figures(evaluation)}]}}
    table = "\n".join(_recorded_lines(results))
    assert "rmse_all_mm / rmse_close_mm / rmse_far_mm" in table
    assert (f"| {path.stem} | {evaluation['num_samples']:,} | {evaluation['dataset'][:12]} (this run's "
            f"data set) | {' | '.join(expected)} |") in table


def test_the_readme_quotes_the_recorded_figures_with_their_names():
    ev = {p.stem: read_metadata(p)["evaluation"] for p in BUNDLED}
    k128, k64 = ev["iiwa-rndf-k128"], ev["iiwa-rndf-k64"]
    sentence = (f"{_mm(k128['rmse_close_m'])} against {_mm(k64['rmse_close_m'])} mm close RMSE, "
                f"{_mm(k128['rmse_m'])} against {_mm(k64['rmse_m'])} mm over all samples")
    assert sentence in " ".join(README.read_text().split())


def test_the_bench_line_names_its_sample_and_the_record(tmp_path):
    settings = Settings(data=Path("data/iiwa-test"), models=(), out=tmp_path, quick=True, batches=(1,),
                        devices=("cpu",), threads=1, exact_samples=1, min_time_s=0.1, grpc=False,
                        exact=False, seed=0, latency_requests=1, server_args=(), fast_workers=0)
    acc = {"samples": 2000, "rmse_m": 0.00152, "rmse_close_m": 0.0016}
    evaluation = {"rmse_m": 0.00122, "rmse_close_m": 0.0013, "num_samples": 200000, "dataset": "ab"}
    line = _accuracy_line("k64", "cpu", acc, evaluation, settings)
    assert line == ("k64 cpu fast: RMSE on the 2,000 samples drawn from data/iiwa-test: all 1.52 mm, "
                    "close 1.60 mm (pooled over links); its evaluation record (200,000 samples of its "
                    "set): all 1.22 mm, close 1.30 mm (mean of links)")
    assert _accuracy_line("k64", "cpu", acc, {}, settings).endswith("(pooled over links)")
    assert recorded_figures({}) is None
