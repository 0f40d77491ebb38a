"""Sharded, memory-mappable ground-truth datasets with a manifest.

Layout of a dataset directory::

    DIR/manifest.json                 robot, sampler settings, seed, counts, checksums, statistics
    DIR/shards/shard-00000/q.npy      (C, m)    float32 joint values (rad)
                          points.npy  (C, P, 3) float32 base-frame points (m)
                          sdf.npy     (C, P, L) float32 exact signed distance per link (m, < 0 inside)
                          kind.npy    (C, P)    uint8 point kind (sampler.KIND_CODES)
                          source_link.npy (C, P) uint8 link each point was drawn for
                          shard.json  the shard's counts and sha256 checksums

Shard ``i`` holds configurations ``[i * shard_size, (i + 1) * shard_size)`` and is
drawn from ``SeedSequence([seed, i])``, so a dataset is the same whatever the
number of workers or the order shards finish in, and an interrupted run resumes
by generating only the shards that are missing or fail their checksums. Labels are
computed from the float32-rounded inputs, so stored inputs and labels agree exactly.

``shards=(start, stop)`` generates only shards ``[start, stop)`` of the dataset (several
processes or machines each a range, into their own directories); such a directory's manifest
says which range it holds (``shard_range``) and is not a dataset until
:func:`rndf_training.dataset_merge.merge_datasets` joins every range into one, identical to
the dataset generated in one go.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from rndf.robot import RobotDescription
from rndf_training.ground_truth import RobotDistanceField
from rndf_training.sampler import KIND_CODES, Sampler, SamplerConfig
from rndf_training.thresholds import CLOSE_M

__all__ = [
    "ARRAYS",
    "DATASET_FORMAT_VERSION",
    "Dataset",
    "DatasetError",
    "GenerationResult",
    "RobotSpec",
    "dataset_statistics",
    "generate_dataset",
    "generation_lock",
    "n_shards",
    "settings_keys",
    "shard_dir",
    "shard_is_valid",
    "write_json",
]

logger = logging.getLogger(__name__)

DATASET_FORMAT_VERSION = 1
ARRAYS = ("q", "points", "sdf", "kind", "source_link")


class DatasetError(ValueError):
    """A dataset directory is missing, inconsistent or was made with other settings."""


@dataclass(frozen=True)
class RobotSpec:
    """How to load a robot in a worker process: a preset name or URDF path."""

    robot: str
    package_map: tuple[tuple[str, str], ...] = ()
    geometry: str | None = None

    def load(self) -> RobotDescription:
        return RobotDescription.load(
            self.robot, package_map=dict(self.package_map), geometry=self.geometry
        )


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@contextlib.contextmanager
def generation_lock(out: Path) -> Iterator[None]:
    """Hold ``out``'s generation lock (an flock on out/.lock, freed with the process):
    a second ``rndf-train data`` on the same directory waits for the first, then finds its
    shards done, instead of marking the manifest incomplete under the first's readers."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".lock", "a") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            logger.info("%s: another process is generating this dataset; waiting for it", out)
            fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


_generation_lock = generation_lock  # its earlier, private name


def write_json(path: Path, obj: dict) -> None:
    """``obj`` as indented JSON into ``path``, whole or not at all (a temporary file, then a rename)."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    os.replace(tmp, path)


# --------------------------------------------------------------------- workers
_WORKER: dict = {}


def _init_worker(spec: RobotSpec, sampler_config: dict, workspace: list, threads: int) -> None:
    import torch

    torch.set_num_threads(threads)
    # The parent process has already reported the robot's mesh problems once.
    logging.getLogger("rndf.robot").setLevel(logging.ERROR)
    robot = spec.load()
    field = RobotDistanceField(robot)
    config = SamplerConfig.from_dict({**sampler_config, "workspace": tuple(workspace)})
    _WORKER.update(robot=robot, field=field, sampler=Sampler(robot, config, field.links))


def n_shards(n_configs: int, shard_size: int) -> int:
    """How many shards a dataset of n_configs configurations has."""
    return (n_configs + shard_size - 1) // shard_size


def _generate_shard(seed: int, index: int, start: int, stop: int, shard_dir: str) -> dict:
    """Draw, label and write one shard; returns its shard.json record."""
    sampler: Sampler = _WORKER["sampler"]
    field: RobotDistanceField = _WORKER["field"]
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    block = sampler.sample(stop - start, rng)
    sdf = field.signed_distances(block.q, block.points).astype(np.float32)
    arrays = {
        "q": block.q,
        "points": block.points,
        "sdf": sdf,
        "kind": block.kind,
        "source_link": block.source_link,
    }
    final = Path(shard_dir)
    tmp = final.with_name(final.name + f".tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    files = {}
    for name, array in arrays.items():
        path = tmp / f"{name}.npy"
        np.save(path, np.ascontiguousarray(array))
        files[name] = {"shape": list(array.shape), "dtype": str(array.dtype), "sha256": _sha256(path)}
    record = {
        "index": index,
        "configs": [start, stop],
        "samples": int(sdf.shape[0] * sdf.shape[1]),
        "files": files,
    }
    write_json(tmp / "shard.json", record)
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    return record


def shard_is_valid(shard_dir: Path, start: int, stop: int, verify_checksums: bool) -> dict | None:
    try:
        record = json.loads((shard_dir / "shard.json").read_text())
    except (OSError, ValueError):
        return None
    if record.get("configs") != [start, stop] or set(record.get("files", {})) != set(ARRAYS):
        return None
    for name, meta in record["files"].items():
        path = shard_dir / f"{name}.npy"
        if not path.is_file():
            return None
        if verify_checksums and _sha256(path) != meta["sha256"]:
            return None
    return record


# ------------------------------------------------------------------ generation
@dataclass(frozen=True)
class GenerationResult:
    manifest: dict
    generated_shards: int
    reused_shards: int
    seconds: float

    @property
    def samples_per_second(self) -> float:
        """Labelled samples (one point, all links) generated per second in this run."""
        per_shard = self.manifest["points_per_config"] * self.manifest["shard_size"]
        return self.generated_shards * per_shard / self.seconds if self.seconds > 0 else 0.0


def _settings(spec: RobotSpec, robot: RobotDescription, config: SamplerConfig, workspace,
              n_configs: int, seed: int, shard_size: int) -> dict:
    return {
        "format": "rndf-dataset",
        "format_version": DATASET_FORMAT_VERSION,
        "robot": {
            "spec": spec.robot,
            "name": robot.name,
            "urdf_sha256": robot.urdf_sha256,
            "geometry": robot.geometry,
            "joint_names": list(robot.joint_names),
            "joint_limits": robot.joint_limits.tolist(),
            "link_names": list(robot.link_names),
        },
        "sampler": config.to_dict(),
        "workspace": np.asarray(workspace).reshape(-1).tolist(),
        "seed": seed,
        "n_configs": n_configs,
        "shard_size": shard_size,
        "points_per_config": config.points_per_link * robot.n_links,
        "units": "m",
        "sign": "negative inside, positive outside",
    }


def settings_keys() -> tuple[str, ...]:
    """The manifest's entries that define a dataset (what every shard range of it must share)."""
    return ("format", "format_version", "robot", "sampler", "workspace", "seed", "n_configs",
            "shard_size", "points_per_config", "units", "sign")


def generate_dataset(
    spec: RobotSpec,
    out: str | os.PathLike,
    *,
    n_configs: int,
    seed: int,
    sampler_config: SamplerConfig | None = None,
    shard_size: int = 500,
    workers: int | None = None,
    verify_checksums: bool = True,
    progress: Callable[[int], None] | None = None,
    shards: tuple[int, int] | None = None,
) -> GenerationResult:
    """Generate (or resume) a dataset of ``n_configs`` configurations in ``out``.

    progress: called with the number of configurations finished after each shard.
    shards: (start, stop) generates only those shards (a part, to merge; see the module's
    docstring); None or the whole range, the dataset.
    Raises DatasetError when ``out`` holds a dataset made with other settings.
    """
    if n_configs < 1:
        raise ValueError(f"n_configs must be >= 1, got {n_configs}")
    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    total = n_shards(n_configs, shard_size)
    if shards is not None:
        start, stop = shards
        if not 0 <= start < stop <= total:
            raise ValueError(f"shards {start}:{stop} is not a range within the dataset's {total} shards "
                             f"(0:{total}; {n_configs} configurations, {shard_size} per shard)")
        if (start, stop) == (0, total):
            shards = None  # every shard: the dataset itself
    config = sampler_config or SamplerConfig()
    robot = spec.load()
    sampler = Sampler(robot, config)
    settings = _settings(spec, robot, config, sampler.workspace, n_configs, seed, shard_size)

    out = Path(out)
    with generation_lock(out):
        return _generate_locked(spec, out, settings, config, n_configs=n_configs, seed=seed,
                                shard_size=shard_size, workers=workers, verify_checksums=verify_checksums,
                                progress=progress, shards=shards)


def _generate_locked(
    spec: RobotSpec,
    out: Path,
    settings: dict,
    config: SamplerConfig,
    *,
    n_configs: int,
    seed: int,
    shard_size: int,
    workers: int | None,
    verify_checksums: bool,
    progress: Callable[[int], None] | None,
    shards: tuple[int, int] | None,
) -> GenerationResult:
    """generate_dataset's work, under the directory's lock."""
    manifest_path = out / "manifest.json"
    previous = None
    if manifest_path.exists():
        try:
            previous = json.loads(manifest_path.read_text())
        except ValueError as exc:
            raise DatasetError(f"{manifest_path} is not valid JSON: {exc}") from exc
        differing = sorted(k for k in settings if previous.get(k) != settings[k])
        if differing:
            raise DatasetError(
                f"{out} holds a dataset made with other settings ({', '.join(differing)}); "
                "choose another --out or delete it"
            )
        held = previous.get("shard_range")
        if held != (None if shards is None else list(shards)):
            what = "the whole dataset" if held is None else f"shards {held[0]}:{held[1]}"
            raise DatasetError(f"{out} holds {what} of this dataset, not "
                               + ("all of it" if shards is None else f"shards {shards[0]}:{shards[1]}")
                               + "; choose another --out")
    (out / "shards").mkdir(exist_ok=True)

    first, last = (0, n_shards(n_configs, shard_size)) if shards is None else shards
    bounds = [(i, i * shard_size, min((i + 1) * shard_size, n_configs)) for i in range(first, last)]
    records: dict[int, dict] = {}
    pending = []
    for index, start, stop in bounds:
        record = shard_is_valid(shard_dir(out, index), start, stop, verify_checksums)
        if record is None:
            pending.append((index, start, stop))
        else:
            records[index] = record
            if progress:
                progress(stop - start)
    reused = len(records)
    logger.info("%s: %d shards to generate, %d reused", out, len(pending), reused)
    found = [records.get(i) for i, _, _ in bounds]
    part = {} if shards is None else {"shard_range": list(shards)}  # a part's manifest says which
    finished = (previous is not None and (bool(previous.get("complete")) or bool(part))
                and previous.get("shards") == found)
    if not pending and finished:
        return GenerationResult(previous, 0, reused, 0.0)  # complete already: the manifest stays as it is
    write_json(manifest_path, {**settings, "complete": False, **part})

    workers = max(1, min(workers or os.cpu_count() or 1, len(pending) or 1))
    initargs = (spec, config.to_dict(), settings["workspace"], 1)
    started = time.perf_counter()
    if pending:
        if workers == 1:
            _init_worker(*initargs)
            for index, start, stop in pending:
                records[index] = _generate_shard(seed, index, start, stop, str(shard_dir(out, index)))
                if progress:
                    progress(stop - start)
        else:
            with ProcessPoolExecutor(workers, mp_context=get_context("spawn"),
                                     initializer=_init_worker, initargs=initargs) as pool:
                futures = {
                    pool.submit(_generate_shard, seed, i, a, b, str(shard_dir(out, i))): (i, a, b)
                    for i, a, b in pending
                }
                for future in as_completed(futures):
                    index, start, stop = futures[future]
                    records[index] = future.result()
                    if progress:
                        progress(stop - start)
    seconds = time.perf_counter() - started

    if shards is not None:  # a part: its shards' records, no statistics (the merged dataset's)
        n_samples = int(sum(r["samples"] for r in records.values()))
        manifest = {**settings, "complete": False, **part, "n_samples": n_samples,
                    "shards": [records[i] for i, _, _ in bounds]}
        write_json(manifest_path, manifest)
        return GenerationResult(manifest, len(pending), reused, seconds)
    manifest = {
        **settings,
        "complete": True,
        "n_samples": int(sum(r["samples"] for r in records.values())),
        "shards": [records[i] for i, _, _ in bounds],
    }
    manifest["statistics"] = dataset_statistics(Dataset(out, manifest))
    write_json(manifest_path, manifest)
    return GenerationResult(manifest, len(pending), reused, seconds)


def shard_dir(out: Path, index: int) -> Path:
    """Shard ``index``'s directory in the dataset directory ``out``."""
    return out / "shards" / f"shard-{index:05d}"


# --------------------------------------------------------------------- reading
class Dataset:
    """A generated dataset; arrays are memory-mapped shard by shard."""

    def __init__(self, root: str | os.PathLike, manifest: dict | None = None) -> None:
        self.root = Path(root)
        if manifest is None:
            path = self.root / "manifest.json"
            if not path.is_file():
                raise DatasetError(f"{self.root} is not a dataset: {path} is missing")
            try:
                manifest = json.loads(path.read_text())
            except ValueError as exc:
                raise DatasetError(f"{path} is not valid JSON: {exc}") from exc
        if manifest.get("format") != "rndf-dataset":
            raise DatasetError(f"{self.root}: not an rndf dataset manifest")
        if manifest.get("format_version") != DATASET_FORMAT_VERSION:
            raise DatasetError(
                f"{self.root}: dataset format version {manifest.get('format_version')} "
                f"is not supported (this rndf reads version {DATASET_FORMAT_VERSION})"
            )
        if manifest.get("shard_range") is not None:
            start, stop = manifest["shard_range"]
            raise DatasetError(f"{self.root} holds shards {start}:{stop} of a dataset of "
                               f"{n_shards(manifest['n_configs'], manifest['shard_size'])} (rndf-train data "
                               "--shards), not a dataset: join every range with rndf-train merge-data")
        if not manifest.get("complete"):
            raise DatasetError(f"{self.root}: generation did not finish; run the same "
                               "`rndf-train data` command again to resume it")
        self.manifest = manifest

    @property
    def link_names(self) -> list[str]:
        return self.manifest["robot"]["link_names"]

    @property
    def joint_names(self) -> list[str]:
        return self.manifest["robot"]["joint_names"]

    @property
    def n_samples(self) -> int:
        return int(self.manifest["n_samples"])

    @property
    def manifest_sha256(self) -> str:
        """Identifies this dataset (its manifest, which holds every shard checksum)."""
        text = json.dumps({k: v for k, v in self.manifest.items() if k != "statistics"},
                          sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()

    def shards(self) -> Iterator[dict[str, np.ndarray]]:
        """Yield each shard's arrays (memory-mapped, read-only)."""
        for record in self.manifest["shards"]:
            shard = shard_dir(self.root, record["index"])
            arrays = {}
            for name in ARRAYS:
                path = shard / f"{name}.npy"
                try:
                    arrays[name] = np.load(path, mmap_mode="r")
                except (OSError, ValueError) as exc:
                    raise DatasetError(f"cannot read {path}: {exc}") from exc
                expected = record["files"][name]["shape"]
                if list(arrays[name].shape) != expected:
                    raise DatasetError(f"{path} has shape {arrays[name].shape}, "
                                       f"the manifest says {expected}")
            yield arrays

    def load(self, names: tuple[str, ...] = ARRAYS) -> dict[str, np.ndarray]:
        """All shards concatenated in memory along the configuration axis."""
        parts: dict[str, list[np.ndarray]] = {n: [] for n in names}
        for arrays in self.shards():
            for n in names:
                parts[n].append(np.asarray(arrays[n]))
        return {n: np.concatenate(p) for n, p in parts.items()}


# ------------------------------------------------------------------ statistics
def dataset_statistics(dataset: Dataset, bins: int = 10) -> dict:
    """Inside fraction, near-surface fractions, per-link and per-kind counts, joint coverage."""
    a = dataset.load()
    sdf, q = a["sdf"].astype(np.float64), a["q"].astype(np.float64)
    L = sdf.shape[-1]
    d_min = sdf.min(axis=-1).reshape(-1)
    link_names = dataset.link_names
    limits = np.asarray(dataset.manifest["robot"]["joint_limits"], dtype=np.float64).reshape(-1, 2)
    expansion = dataset.manifest["sampler"]["limit_expansion"]
    pad = 0.5 * expansion * (limits[:, 1] - limits[:, 0])
    lo, hi = limits[:, 0] - pad, limits[:, 1] + pad
    coverage = []
    for j, name in enumerate(dataset.joint_names):
        hist, _ = np.histogram(q[:, j], bins=bins, range=(lo[j], hi[j]))
        share = hist / max(hist.sum(), 1)
        coverage.append({
            "joint": name,
            "min": float(q[:, j].min()),
            "max": float(q[:, j].max()),
            "sampled_range": [float(lo[j]), float(hi[j])],
            "bin_share_min": float(share.min()),
            "bin_share_max": float(share.max()),
        })
    kinds = {k: int((a["kind"] == code).sum()) for k, code in KIND_CODES.items()}
    per_link = []
    for index, name in enumerate(link_names):
        d = sdf[..., index].reshape(-1)
        per_link.append({
            "link": name,
            "drawn_for_link": int((a["source_link"] == index).sum()),
            "closest_link": int((sdf.argmin(axis=-1) == index).sum()),
            "inside": int((d < 0).sum()),
            "close_100mm": int((np.abs(d) <= CLOSE_M).sum()),
        })
    return {
        "n_configs": int(q.shape[0]),
        "n_samples": int(d_min.size),
        "n_links": L,
        "inside_fraction": float((d_min < 0).mean()),
        "within_30mm_fraction": float((np.abs(d_min) <= 0.03).mean()),
        "within_100mm_fraction": float((np.abs(d_min) <= CLOSE_M).mean()),
        "kinds": kinds,
        "per_link": per_link,
        "joint_coverage": coverage,
        "sdf_range_m": [float(sdf.min()), float(sdf.max())],
    }
