"""rndf-query and rndf-loadtest, run through their main(argv) against the fake server."""

from __future__ import annotations

import json

import grpc
import numpy as np
import pytest

from rndf_client import query_cli
from rndf_client.loadtest_cli import main as loadtest
from rndf_client.testing import FakeRndfServer, FakeRndfService

Q = ["--q", "0", "0", "0"]
POINT = ["--points", "0.5", "0", "0.5"]


@pytest.fixture(scope="module")
def server():
    with FakeRndfServer() as running:
        yield running


@pytest.fixture
def service(server) -> FakeRndfService:
    server.service.reset()
    return server.service


@pytest.fixture
def query(server, service, capsys):
    """Run rndf-query against the fake; returns (exit status, stdout, stderr)."""

    def run(*argv: str) -> tuple[int, str, str]:
        status = query_cli.main(["--address", server.address, *argv])
        out, err = capsys.readouterr()
        return status, out, err

    return run


def expected_distances(service, points) -> np.ndarray:
    return service.robot.evaluate(np.zeros((1, 3), np.float32), np.float32(points), "cloud")[0]


# --- rndf-query -------------------------------------------------------------------------------


def test_distance_table_in_metres_and_millimetres(query, service):
    status, out, _ = query("distance", *Q, *POINT, "--jacobian")
    assert status == 0
    d = expected_distances(service, [[0.5, 0, 0.5]])[0, 0]  # (L,)
    assert "paired mode, 1 configuration x 1 point" in out
    assert "distance_m" in out and "distance_mm" in out and "dd/dq" in out
    line = next(row for row in out.splitlines() if row.strip().startswith("link_2"))
    assert f"{d[2]:.5f}" in line and f"{d[2] * 1000:.2f}" in line
    closest = int(np.argmin(d))
    assert f"closest: link_{closest} at {d[closest]:.5f} m" in out


def test_distance_json(query, service):
    status, out, _ = query(
        "distance", *Q, "--points", "0.5", "0", "0.5", "0.1", "0.1", "0.1", "--json", "--jacobian"
    )
    assert status == 0
    answer = json.loads(out)
    assert answer["mode"] == "cloud" and answer["model_id"] == "fake"
    assert answer["link_names"] == ["link_0", "link_1", "link_2", "link_3"]
    d = expected_distances(service, [[0.5, 0, 0.5], [0.1, 0.1, 0.1]])
    np.testing.assert_allclose(answer["distance_m"], d, rtol=1e-5, atol=1e-6)  # (1, N, L)
    assert np.shape(answer["jacobian"]) == (1, 2, 4, 3)


def test_distance_from_input_files(query, service, tmp_path):
    points = np.array([[0.5, 0.0, 0.5], [0.0, 0.3, 0.4]])
    np.savez(tmp_path / "in.npz", q=np.zeros((2, 3)), points=points)
    status, _, err = query("distance", "--input", str(tmp_path / "in.npz"), "--json")
    assert status == 2 and "--mode paired" in err and "--mode cloud" in err  # 2 x 2: either mode
    status, out, _ = query(
        "distance", "--input", str(tmp_path / "in.npz"), "--mode", "paired", "--json", "--min-over-links"
    )
    assert status == 0
    answer = json.loads(out)
    assert answer["mode"] == "paired" and np.shape(answer["distance_m"]) == (2,)
    assert answer["closest_link"] == list(np.argmin(expected_distances(service, points)[0], axis=-1))

    (tmp_path / "in.json").write_text(json.dumps({"q": [0, 0, 0], "points": [[0.5, 0, 0.5]]}))
    assert query("distance", "--input", str(tmp_path / "in.json"))[0] == 0
    np.save(tmp_path / "points.npy", points)
    status, out, _ = query("distance", *Q, "--input", str(tmp_path / "points.npy"), "--mode", "cloud")
    assert status == 0 and "cloud mode, 1 configuration x 2 points" in out


def test_models_table_and_json(query):
    status, out, _ = query("models", "--verbose")
    assert status == 0
    assert "fake *" in out and "fake-spheres" in out and "joint_2  revolute" in out
    status, out, _ = query("models", "--json")
    listing = json.loads(out)
    assert listing["default_model_id"] == "fake"
    assert listing["models"][0]["joints"][0] == {
        "name": "joint_0",
        "type": "revolute",
        "lower": -2.5,
        "upper": 2.5,
    }


def test_collision_table_and_json(query):
    args = (
        "collision",
        *Q,
        "--obstacles",
        "0",
        "0",
        "0.1",
        "2",
        "2",
        "2",
        "--margin",
        "0.05",
        "--link-collided",
    )
    status, out, _ = query(*args)
    assert status == 0
    assert "1 of 1 configurations collide" in out and "yes" in out
    status, out, _ = query(*args, "--json")
    answer = json.loads(out)
    assert answer["collided"] == [True] and answer["closest_point"] == [0]
    assert answer["link_collided"][0][0] is True
    status, out, _ = query("collision", *Q, "--input", "/dev/null.npy")
    assert status == 2


def test_collision_takes_points_like_distance_and_its_old_flag(query):
    args = ("collision", *Q, "--margin", "0.05", "--json")
    new = json.loads(query(*args, "--points", "0", "0", "0.1", "2", "2", "2")[1])
    old = json.loads(query(*args, "--obstacles", "0", "0", "0.1", "2", "2", "2")[1])
    assert new == old and new["collided"] == [True]
    status, _, err = query("collision", *Q)
    assert status == 2 and "give points with --points" in err


@pytest.mark.parametrize("command", ["models", "distance", "collision"])
def test_connection_flags_go_before_or_after_the_command(query, command):
    argv = [] if command == "models" else [*Q, *POINT]
    before = query("--model", "fake", command, *argv, "--json")
    after = query(command, *argv, "--model", "fake", "--json")
    assert before[0] == after[0] == 0 and before[1] == after[1]
    if command != "models":
        assert json.loads(after[1])["model_id"] == "fake"
        status, _, err = query(command, *argv, "--model", "nope")
        assert status == 1 and "NOT_FOUND" in err and "nope" in err
    status, _, err = query(command, *argv, "--attempts", "0")
    assert status == 2 and "attempts" in err  # a bad connection flag after the command is read


def test_flags_after_the_command_win_and_unset_ones_keep_their_defaults(server, capsys):
    args = query_cli.build_parser().parse_args(["--timeout", "3", "models", "--address", server.address])
    assert (args.timeout, args.address, args.attempts, args.model) == (3.0, [server.address], 3, None)
    args = query_cli.build_parser().parse_args(["--model", "a", "models", "--model", "b"])
    assert args.model == "b"


def test_models_table_names_each_rmse(query):
    from rndf_client import Accuracy, ModelInfo, ModelList

    accuracy = Accuracy(rmse=0.0012, mae=0.0007, max_abs_error=0.05, num_samples=200000,
                        dataset="a9b6c97ceab8d86e", extra={"rmse_close_m": 0.0011, "rmse_far_m": 0.001})
    model = ModelInfo(id="m", version="1.0.0", robot_name="r", joints=(), link_names=("a",),
                      accuracy=accuracy)
    text = query_cli._models_text(ModelList((model, ModelInfo("n", "1", "r", (), ("a",))), "m"), False)
    header, row_m, row_n = text.splitlines()[:3]
    assert header.split()[6:10] == ["rmse_all_mm", "rmse_close_mm", "rmse_far_mm", "device"]
    assert row_m.split()[7:10] == ["1.20", "1.10", "1.00"]
    assert row_n.split()[6:9] == ["-", "-", "-"]
    assert "all: over every (q, point, link) sample" in text and "where |d| <= 100 mm / > 100 mm" in text
    assert "  m: 200,000 (q, point) samples of set a9b6c97ceab8" in text and "  n:" not in text


def test_server_errors_exit_1_with_the_status(query, service):
    status, out, err = query("--model", "nope", "distance", *Q, *POINT)
    assert status == 1 and out == ""
    assert "NOT_FOUND" in err and "nope" in err
    service.fail(grpc.StatusCode.UNAVAILABLE, "draining", times=5)
    status, _, err = query("--attempts", "1", "models")
    assert status == 1 and "UNAVAILABLE: draining" in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["distance", *Q, "--points", "0.5", "0"], "x y z triples"),
        (["distance", "--points", "0.5", "0", "0.5"], "--q"),
        (["distance", *Q], "--points"),
        (["distance", "--q", "0", "nan", "0", *POINT], "q: every value must be finite"),
        (["distance", *Q, *POINT, "--input", "x.txt"], "expected a .json, .npz or .npy"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_usage_exits_2(query, service, argv, message):
    status, _, err = query(*argv)
    assert status == 2 and message in err
    assert service.count("Distance") == 0


def test_help_exits_0(capsys):
    assert query_cli.main(["--help"]) == 0
    assert "distance" in capsys.readouterr().out


# --- rndf-loadtest ----------------------------------------------------------------------------


def test_loadtest_json_report(server, service, tmp_path, capsys):
    report_path = tmp_path / "report.json"
    argv = ["--address", server.address, "--concurrency", "2", "--duration", "0.3", "--warmup", "0.05"]
    argv += ["--configs", "3", "--points", "5", "--mode", "cloud", "--jacobian", "--json", str(report_path)]
    assert loadtest(argv) == 0
    report = json.loads(report_path.read_text())
    assert set(report) >= {
        "spec",
        "duration_s",
        "requests",
        "ok",
        "errors",
        "requests_per_s",
        "ok_requests_per_s",
        "samples_per_request",
        "samples_per_s",
        "latency_ms",
    }
    assert report["ok"] > 0 and report["errors"] == {}
    assert report["samples_per_request"] == 15  # B * N in cloud mode
    assert report["samples_per_s"] == pytest.approx(report["ok"] * 15 / report["duration_s"])
    lat = report["latency_ms"]
    assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
    assert 0.25 < report["duration_s"] < 2.0
    assert report["spec"]["jacobian"] is True and report["spec"]["concurrency"] == 2
    assert "req/s" in capsys.readouterr().out
    assert service.count("Distance") > report["ok"]  # the warmup's requests are not counted


def test_loadtest_counts_errors_by_status_and_stops_at_n_requests(server, service, capsys):
    service.fail(grpc.StatusCode.UNAVAILABLE, times=2, method="Distance")
    argv = ["--address", server.address, "--requests", "8", "--rate", "200", "--concurrency", "2"]
    assert loadtest([*argv, "--mode", "paired", "--configs", "4", "--json", "-"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["requests"] == 8 and report["ok"] == 6
    assert report["errors"] == {"UNAVAILABLE": 2}  # not retried: --attempts defaults to 1 here
    assert report["samples_per_request"] == 4  # B in paired mode
    assert report["spec"]["rate"] == 200


def test_loadtest_exit_codes(server, service, capsys):
    assert loadtest(["--address", server.address, "--concurrency", "0"]) == 2
    service.fail(grpc.StatusCode.UNAVAILABLE, times=100)
    assert loadtest(["--address", server.address, "--requests", "3"]) == 1  # cannot even describe the model
    assert loadtest(["--address", server.address, "--requests", "3", "--joints", "3"]) == 1  # all failed
    assert "UNAVAILABLE" in capsys.readouterr().err
