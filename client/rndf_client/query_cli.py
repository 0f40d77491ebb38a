"""``rndf-query``: ask an rndf server one question and print the answer.

    rndf-query --address localhost:50051 models
    rndf-query distance --q 0 0 0 0 0 0 0 --points 0.5 0 0.5 --jacobian
    rndf-query distance --input queries.npz --mode cloud --json
    rndf-query collision --q 0 0 0 0 0 0 0 --points 0.5 0 0.5 0.4 0 0.6 --margin 0.05
    rndf-query distance --model iiwa-rndf-k128 --q 0 0 0 0 0 0 0 --points 0.5 0 0.5

The connection flags (``--address``, ``--model``, ``--timeout`` ...) go before or after the
command. Both queries take their points as ``--points`` (``collision`` also accepts its old
spelling, ``--obstacles``). Prints a table (distances in metres and millimetres) or, with
``--json``, the full arrays. ``--input`` reads a .json or .npz file holding ``q`` (B, m) and
``points`` (``obstacle_points`` for collision), or a .npy file holding the points;
``--q``/``--points`` override what the file gives. Exit status: 0 ok, 1 server error (its
status is printed), 2 bad usage.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rndf_client import _cli
from rndf_client._client import DistanceClient
from rndf_client._errors import RndfError
from rndf_client._results import Accuracy, CollisionResult, DistanceResult, ModelInfo, ModelList

PROG = "rndf-query"
DETAILED_PAIRS = 4  # up to this many (configuration, point) pairs get a per-link table
SUMMARY_ROWS = 50  # beyond that, one summary row per pair, up to this many


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Ask an rndf server one question: its models, distances, or collisions.",
        epilog="exit status: 0 ok, 1 server error, 2 bad usage",
    )
    _cli.add_connection_arguments(parser, default_attempts=3)
    # The same flags after the command: SUPPRESS leaves the attribute alone unless the flag is
    # given there, so the top-level parser's value (or default) stands otherwise.
    connection = argparse.ArgumentParser(add_help=False)
    _cli.add_connection_arguments(connection, default_attempts=3)
    for action in connection._actions:
        action.default = argparse.SUPPRESS
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    models = commands.add_parser("models", help="list the server's models", parents=[connection])
    models.add_argument("-v", "--verbose", action="store_true", help="also list joints and links")
    models.add_argument("--json", action="store_true", help="print JSON")

    def add_query_arguments(
        sub: argparse.ArgumentParser, points_flags: tuple[str, ...], points_help: str
    ) -> None:
        sub.add_argument("--q", type=float, nargs="+", metavar="Q", help="one configuration: m joint values")
        sub.add_argument(*points_flags, dest="points", type=float, nargs="+", metavar="XYZ", help=points_help)
        sub.add_argument(
            "--input", type=Path, metavar="FILE", help=".json/.npz with q and points, or .npy points"
        )
        sub.add_argument(
            "--strict", action="store_true", help="reject configurations outside the joint limits"
        )
        sub.add_argument("--json", action="store_true", help="print JSON")

    distance = commands.add_parser(
        "distance", help="signed distance from each link to points", parents=[connection]
    )
    add_query_arguments(distance, ("--points",), "points, metres: x y z [x y z ...]")
    distance.add_argument(
        "--mode",
        choices=("paired", "cloud"),
        help="paired: point b at configuration b; cloud: every point at every configuration "
        "(needed with several configurations and several points; else the one reading)",
    )
    distance.add_argument("--jacobian", action="store_true", help="also dd/dq")
    distance.add_argument("--point-gradient", action="store_true", help="also dd/dp")
    distance.add_argument("--min-over-links", action="store_true", help="only the closest link")
    distance.add_argument("--smooth-min-temperature", type=float, default=0.0, metavar="T",
                          help="with --min-over-links: the smooth minimum -T log sum exp(-d/T) and its "
                               "gradient (metres; 0, the default: the hard minimum)")

    collision = commands.add_parser(
        "collision", help="whether q comes within a margin of obstacle points", parents=[connection]
    )
    add_query_arguments(
        collision, ("--points", "--obstacles"), "obstacle points, metres: x y z [x y z ...]"
    )
    collision.add_argument("--margin", type=float, default=0.0, metavar="M", help="safety margin, metres")
    collision.add_argument("--link-collided", action="store_true", help="also say which links collide")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``rndf-query``; returns the exit status."""
    args = _cli.parse(build_parser(), argv)
    if isinstance(args, int):
        return args
    try:
        arrays = None if args.command == "models" else _load_arrays(args)
        client = _cli.client_from_args(args)
    except (ValueError, TypeError, OSError) as exc:
        return _cli.report_usage_error(PROG, exc)
    with client:
        try:
            text = _run(client, args, arrays)
        except RndfError as exc:
            return _cli.report_server_error(PROG, exc)
        except (ValueError, TypeError) as exc:  # local checks of q and points
            return _cli.report_usage_error(PROG, exc)
    print(text)
    return _cli.EXIT_OK


def _load_arrays(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray]:
    """q ``(B, m)`` and points ``(N, 3)`` from ``--input`` and the flags."""
    points_key = "points" if args.command == "distance" else "obstacle_points"
    q = points = None
    if args.input is not None:
        suffix = args.input.suffix.lower()
        if suffix == ".npy":
            points = np.load(args.input, allow_pickle=False)
        elif suffix in (".npz", ".json"):
            if suffix == ".npz":
                with np.load(args.input, allow_pickle=False) as data:
                    content: dict[str, Any] = {k: data[k] for k in data.files}
            else:
                content = json.loads(args.input.read_text())
                if not isinstance(content, dict):
                    raise ValueError(f"{args.input}: expected a JSON object with 'q' and '{points_key}'")
            q = content.get("q")
            points = content.get(points_key, content.get("points"))
        else:
            raise ValueError(f"--input: expected a .json, .npz or .npy file, got {args.input}")
    if args.q is not None:
        q = args.q
    if args.points is not None:
        if len(args.points) % 3:
            raise ValueError(f"--points: expected x y z triples, got {len(args.points)} numbers")
        points = np.reshape(args.points, (-1, 3))
    if q is None:
        raise ValueError("give a configuration with --q (or 'q' in --input)")
    if points is None:
        raise ValueError(f"give points with --points (or '{points_key}' in --input)")
    return np.atleast_2d(np.asarray(q, dtype=np.float64)), np.asarray(points, dtype=np.float64)


def _run(
    client: DistanceClient, args: argparse.Namespace, arrays: tuple[np.ndarray, np.ndarray] | None
) -> str:
    if args.command == "models":
        models = client.list_models()
        return json.dumps(_models_json(models), indent=2) if args.json else _models_text(models, args.verbose)
    assert arrays is not None
    q, points = arrays
    if args.command == "distance":
        if args.mode is None and q.shape[0] > 1 and points.shape[0] > 1:
            raise ValueError(
                f"{q.shape[0]} configurations and {points.shape[0]} points: pass --mode paired "
                "(point b at configuration b) or --mode cloud (every point at every configuration)"
            )
        result = client.distance(
            q,
            points,
            mode=args.mode,
            jacobian=args.jacobian,
            point_gradient=args.point_gradient,
            min_over_links=args.min_over_links,
            smooth_min_temperature=args.smooth_min_temperature,
            strict_joint_limits=args.strict,
        )
        links = _link_names(client, result.model_id)
        if args.json:
            return json.dumps(_distance_json(result, links))
        return _distance_text(result, links, q, points)
    result_c = client.check_collision(
        q,
        points,
        safety_margin=args.margin,
        link_collided=args.link_collided,
        strict_joint_limits=args.strict,
    )
    links = _link_names(client, result_c.model_id)
    if args.json:
        return json.dumps(_collision_json(result_c, links, args.margin))
    return _collision_text(result_c, links, args.margin)


def _link_names(client: DistanceClient, model_id: str) -> tuple[str, ...] | None:
    """The answering model's link names, for labels; None if the server will not say."""
    try:
        return client.get_model(model_id or None).link_names
    except RndfError:
        return None


def _link(links: tuple[str, ...] | None, index: int) -> str:
    if index < 0:
        return "-"
    return links[index] if links is not None and index < len(links) else f"link[{index}]"


def _m_mm(value: float) -> tuple[str, str]:
    return f"{value:.5f}", f"{value * 1000:.2f}"


def _vector(values: np.ndarray) -> str:
    return "[" + ", ".join(f"{v:.4f}" for v in values) + "]"


# --- models -----------------------------------------------------------------------------------


def _model_json(model: ModelInfo) -> dict[str, Any]:
    accuracy = None
    if model.accuracy is not None:
        a = model.accuracy
        accuracy = {
            "rmse_m": a.rmse,
            "mae_m": a.mae,
            "max_abs_error_m": a.max_abs_error,
            "num_samples": a.num_samples,
            "dataset": a.dataset,
            "extra": dict(a.extra),
        }
    return {
        "id": model.id,
        "version": model.version,
        "robot": model.robot_name,
        "architecture": model.architecture,
        "joints": [
            {"name": j.name, "type": j.type, "lower": j.lower, "upper": j.upper} for j in model.joints
        ],
        "link_names": list(model.link_names),
        "accuracy": accuracy,
        "compute_dtype": model.compute_dtype,
        "device": model.device,
        "trained_box": None if model.trained_box is None else
        {"lower": list(model.trained_box[0]), "upper": list(model.trained_box[1])},
    }


def _models_json(models: ModelList) -> dict[str, Any]:
    return _cli.jsonable_object(
        {"default_model_id": models.default_model_id, "models": [_model_json(m) for m in models]}
    )


def _models_text(models: ModelList, verbose: bool) -> str:
    if not len(models):
        return "no models loaded"
    rows = [
        [
            m.id + (" *" if m.id == models.default_model_id else ""),
            m.version,
            m.robot_name,
            m.num_joints,
            m.num_links,
            m.architecture or "-",
            *_rmse_columns(m.accuracy),
            m.device or "-",
        ]
        for m in models
    ]
    headers = ["id", "version", "robot", "joints", "links", "arch", *RMSE_COLUMNS, "device"]
    text = _cli.table(headers, rows)
    text += "\n(* default model)" if models.default_model_id else "\n(no default model: pass --model)"
    evaluated = [m for m in models if m.accuracy is not None]
    if evaluated:
        text += (
            "\nrmse: the signed distance's error against exact ground truth on each model's evaluation"
            "\n  set; all: over every (q, point, link) sample; close / far: the mean over links of each"
            "\n  link's RMSE where |d| <= 100 mm / > 100 mm (the figures rndf-train eval reports)"
        )
        for m in evaluated:
            a = m.accuracy
            assert a is not None
            text += f"\n  {m.id}: {a.num_samples:,} (q, point) samples of set {a.dataset[:12] or '-'}"
    if verbose:
        for m in models:
            joints = [[j.name, j.type, _limit(j.lower), _limit(j.upper)] for j in m.joints]
            text += f"\n\n{m.id} joints (columns of q):\n"
            text += _cli.table(["name", "type", "lower", "upper"], joints, indent="  ")
            text += f"\n{m.id} links (distance outputs): " + ", ".join(m.link_names)
    return text


# The table's accuracy columns: the figures of GetModel's Accuracy (rmse, and the evaluation
# record's rmse_close_m / rmse_far_m in its extra map) in mm.
RMSE_COLUMNS = ("rmse_all_mm", "rmse_close_mm", "rmse_far_mm")


def _rmse_columns(accuracy: Accuracy | None) -> list[str]:
    if accuracy is None:
        return ["-"] * len(RMSE_COLUMNS)
    close, far = accuracy.extra.get("rmse_close_m"), accuracy.extra.get("rmse_far_m")
    return [f"{x * 1000:.2f}" if x is not None else "-" for x in (accuracy.rmse, close, far)]


def _limit(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f}"


# --- distance ---------------------------------------------------------------------------------


def _distance_json(result: DistanceResult, links: tuple[str, ...] | None) -> dict[str, Any]:
    out: dict[str, Any] = {
        "model_id": result.model_id,
        "model_version": result.model_version,
        "mode": result.mode,
        "link_names": links,
        "distance_m": result.d,
    }
    for name in ("closest_link", "jacobian", "point_gradient"):
        if getattr(result, name) is not None:
            out[name] = getattr(result, name)
    return _cli.jsonable_object(out)


def _distance_text(
    result: DistanceResult, links: tuple[str, ...] | None, q: np.ndarray, points: np.ndarray
) -> str:
    # Flatten the leading axes to (configuration b, point n) pairs: d (B, L) paired, (B, N, L) cloud.
    num_configs = q.shape[0]
    cloud = result.mode == "cloud"
    pairs = [(b, n) for b in range(num_configs) for n in (range(points.shape[0]) if cloud else [b])]
    noun = "point" if points.shape[0] == 1 else "points"
    lines = [
        f"model {result.model_id} {result.model_version}, {result.mode} mode, "
        f"{num_configs} configuration{'s' if num_configs != 1 else ''} x {points.shape[0]} {noun}"
    ]

    def at(array: np.ndarray, b: int, n: int) -> Any:  # an array, or a numpy scalar
        return array[b, n] if cloud else array[b]

    closest = result.closest_link
    min_only = closest is not None
    if len(pairs) > DETAILED_PAIRS:  # one summary row per pair
        rows = []
        for b, n in pairs[:SUMMARY_ROWS]:
            d = at(result.d, b, n)
            index = int(at(closest, b, n)) if closest is not None else int(np.argmin(d))
            value = float(d) if min_only else float(d[index])
            rows.append([b, n, _link(links, index), *_m_mm(value)])
        lines.append(_cli.table(["q", "point", "closest_link", "distance_m", "distance_mm"], rows))
        if len(pairs) > SUMMARY_ROWS:
            lines.append(f"... {len(pairs) - SUMMARY_ROWS} more pairs (use --json for all)")
        return "\n".join(lines)

    for b, n in pairs:
        lines.append(f"\nq[{b}] = {_vector(q[b])}  point[{n}] = {_vector(points[n])}")
        d = at(result.d, b, n)
        jac = None if result.jacobian is None else at(result.jacobian, b, n)
        grad = None if result.point_gradient is None else at(result.point_gradient, b, n)
        if closest is not None:
            index = int(at(closest, b, n))
            lines.append(f"  closest: {_link(links, index)} at {float(d):.5f} m ({float(d) * 1000:.2f} mm)")
            if jac is not None:
                lines.append(f"  dd/dq = {_vector(jac)}")
            if grad is not None:
                lines.append(f"  dd/dp = {_vector(grad)}")
            continue
        headers = ["link", "distance_m", "distance_mm"]
        headers += ["dd/dq"] if jac is not None else []
        headers += ["dd/dp"] if grad is not None else []
        rows = []
        for i, value in enumerate(d):
            row: list[object] = [_link(links, i), *_m_mm(float(value))]
            row += [_vector(jac[i])] if jac is not None else []
            row += [_vector(grad[i])] if grad is not None else []
            rows.append(row)
        lines.append(_cli.table(headers, rows, indent="  "))
        index = int(np.argmin(d))
        lines.append(
            f"  closest: {_link(links, index)} at {float(d[index]):.5f} m ({float(d[index]) * 1000:.2f} mm)"
        )
    return "\n".join(lines)


# --- collision --------------------------------------------------------------------------------


def _collision_json(result: CollisionResult, links: tuple[str, ...] | None, margin: float) -> dict[str, Any]:
    out: dict[str, Any] = {
        "model_id": result.model_id,
        "model_version": result.model_version,
        "safety_margin_m": margin,
        "link_names": links,
        "collided": result.collided,
        "min_distance_m": result.min_distance,  # null where there were no obstacle points (+inf)
        "closest_link": result.closest_link,
        "closest_point": result.closest_point,
    }
    if result.link_collided is not None:
        out["link_collided"] = result.link_collided
    return _cli.jsonable_object(out)


def _collision_text(result: CollisionResult, links: tuple[str, ...] | None, margin: float) -> str:
    headers = ["q", "collided", "min_distance_m", "min_distance_mm", "closest_link", "closest_point"]
    if result.link_collided is not None:
        headers.append("links_within_margin")
    rows = []
    for b in range(result.collided.shape[0]):
        d = float(result.min_distance[b])
        row = [
            b,
            "yes" if result.collided[b] else "no",
            *(_m_mm(d) if np.isfinite(d) else ("-", "-")),
            _link(links, int(result.closest_link[b])),
            int(result.closest_point[b]) if result.closest_point[b] >= 0 else "-",
        ]
        if result.link_collided is not None:
            hit = [_link(links, int(i)) for i in np.flatnonzero(result.link_collided[b])]
            row.append(", ".join(hit) or "-")
        rows.append(row)
    collided = int(np.count_nonzero(result.collided))
    head = (
        f"model {result.model_id} {result.model_version}, safety margin {margin:.4f} m: "
        f"{collided} of {len(rows)} configurations collide"
    )
    return head + "\n" + _cli.table(headers, rows)


if __name__ == "__main__":
    sys.exit(main())
