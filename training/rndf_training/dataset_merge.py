"""Join the shard ranges of one dataset, generated apart (``rndf-train data --shards``), into the
dataset: the same manifest and shard files as generating it in one go.

    rndf-train data --configs 100000 --seed 0 --shards 0:100 --out part-a      # machine A
    rndf-train data --configs 100000 --seed 0 --shards 100:200 --out part-b    # machine B
    rndf-train merge-data data/iiwa-train part-a part-b

Every part must come from the same definition (robot and its URDF, sampler settings, seed,
counts, format: :func:`rndf_training.dataset.settings_keys`), hold only finished shards whose
files match their checksums, and no shard may be in two parts; together they must hold every
shard. Anything else is refused before OUT is written. Shard files are hard-linked where OUT is
on the parts' file system, else copied.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

from rndf_training.dataset import (
    Dataset,
    DatasetError,
    dataset_statistics,
    generation_lock,
    n_shards,
    settings_keys,
    shard_dir,
    shard_is_valid,
    write_json,
)

__all__ = ["merge_datasets"]

logger = logging.getLogger(__name__)


def merge_datasets(out: str | os.PathLike, parts: list[str | os.PathLike]) -> dict:
    """Merge the dataset parts in ``parts`` into ``out`` (a new or empty directory); returns the
    merged manifest. Raises DatasetError (with what is wrong) for mismatched settings,
    overlapping, damaged or missing shards."""
    if not parts:
        raise DatasetError("merge-data needs at least one dataset part")
    out = Path(out)
    if out.exists() and any(p.name != ".lock" for p in out.iterdir()):
        raise DatasetError(f"{out} is not empty; merge into a new directory")
    manifests = [(Path(part), _read_manifest(Path(part))) for part in parts]
    settings = _common_settings(manifests)
    owner = _shard_owners(manifests, n_shards(settings["n_configs"], settings["shard_size"]))
    manifest_of = dict(manifests)
    records = [_checked_record(owner[index], manifest_of, index, settings) for index in sorted(owner)]
    with generation_lock(out):
        (out / "shards").mkdir(exist_ok=True)
        write_json(out / "manifest.json", {**settings, "complete": False})
        for record in records:
            _place_shard(shard_dir(owner[record["index"]], record["index"]), shard_dir(out, record["index"]))
        manifest = {  # in generate_dataset's order, so the two manifests are the same text
            **settings,
            "complete": True,
            "n_samples": int(sum(r["samples"] for r in records)),
            "shards": records,
        }
        manifest["statistics"] = dataset_statistics(Dataset(out, manifest))
        write_json(out / "manifest.json", manifest)
    logger.info("merged %d shards of %d parts into %s", len(records), len(parts), out)
    return manifest


def _read_manifest(part: Path) -> dict:
    path = part / "manifest.json"
    if not path.is_file():
        raise DatasetError(f"{part} is not a dataset part: {path} is missing")
    try:
        manifest = json.loads(path.read_text())
    except ValueError as exc:
        raise DatasetError(f"{path} is not valid JSON: {exc}") from exc
    if manifest.get("format") != "rndf-dataset":
        raise DatasetError(f"{part}: not an rndf dataset manifest")
    if "shards" not in manifest:
        raise DatasetError(f"{part}: its generation did not finish; run the same `rndf-train data` "
                           "command again to complete it")
    return manifest


def _common_settings(manifests: list[tuple[Path, dict]]) -> dict:
    """The definition every part shares (settings_keys' entries, in the first part's order)."""
    first_part, first = manifests[0]
    settings = {key: first.get(key) for key in settings_keys()}
    for part, manifest in manifests[1:]:
        differing = [key for key in settings_keys() if manifest.get(key) != settings[key]]
        if differing:
            raise DatasetError(f"{part} was made with other settings than {first_part} "
                               f"({', '.join(differing)}); the parts of one dataset come from the "
                               "same `rndf-train data` command, with only --shards and --out changed")
    return settings


def _range_name(manifest: dict) -> str:
    held = manifest.get("shard_range")
    return "all shards" if held is None else f"shards {held[0]}:{held[1]}"


def _shard_owners(manifests: list[tuple[Path, dict]], total: int) -> dict[int, Path]:
    """Which part holds each shard index; refuses a shard in two parts or in none."""
    owner: dict[int, Path] = {}
    for part, manifest in manifests:
        for record in manifest["shards"]:
            index = record["index"]
            if index in owner:
                raise DatasetError(f"shard {index} is in both {owner[index]} and {part} (overlapping "
                                   f"ranges: {_range_name(dict(manifests)[owner[index]])} and "
                                   f"{_range_name(manifest)}); merge each shard from one part only")
            owner[index] = part
    missing = [i for i in range(total) if i not in owner]
    if missing:
        raise DatasetError(f"shards {_ranges(missing)} of the dataset's {total} are in none of the parts; "
                           "generate them with `rndf-train data --shards START:STOP` and merge again")
    extra = sorted(i for i in owner if i >= total)
    if extra:
        raise DatasetError(f"shards {_ranges(extra)} are beyond the dataset's {total}")
    return owner


def _checked_record(part: Path, manifests: dict[Path, dict], index: int, settings: dict) -> dict:
    """Shard ``index``'s record in ``part``, checked against its files' checksums."""
    shard_size, n_configs = settings["shard_size"], settings["n_configs"]
    start, stop = index * shard_size, min((index + 1) * shard_size, n_configs)
    record = shard_is_valid(shard_dir(part, index), start, stop, verify_checksums=True)
    listed = next(r for r in manifests[part]["shards"] if r["index"] == index)
    if record is None or record != listed:
        raise DatasetError(f"{part}: shard {index} is missing, incomplete or fails its checksums; run "
                           "its `rndf-train data` command again to regenerate it")
    return record


def _place_shard(source: Path, target: Path) -> None:
    """``source``'s files into ``target`` (hard links, else copies), whole or not at all."""
    tmp = target.with_name(target.name + ".tmp-merge")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for path in sorted(source.iterdir()):
        if not path.is_file():
            continue
        try:
            os.link(path, tmp / path.name)
        except OSError:
            shutil.copy2(path, tmp / path.name)
    os.replace(tmp, target)


def _ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5] -> "0:3, 5:6" (START:STOP, as --shards takes them)."""
    spans: list[list[int]] = []
    for i in indices:
        if spans and spans[-1][1] == i:
            spans[-1][1] = i + 1
        else:
            spans.append([i, i + 1])
    return ", ".join(f"{a}:{b}" for a, b in spans)
