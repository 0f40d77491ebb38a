"""``rndf-train data --shards`` and ``rndf-train merge-data``: a dataset generated in parts and
merged is the dataset generated in one go; overlapping, mismatched, damaged and missing parts
are refused."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from rndf_training.cli import main
from rndf_training.dataset import ARRAYS, Dataset, DatasetError
from rndf_training.dataset_merge import merge_datasets

# 90 configurations in 5 shards of 20 (the last one 10): shards 0..4
DATA = ["--configs", "90", "--points-per-link", "3", "--shard-size", "20", "--seed", "5",
        "--workers", "1", "--quiet"]


def _data(out, *extra):
    return main(["data", *DATA, "--out", str(out), *extra])


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """The dataset in one go, and in three parts: shards 0:2, 2:3 and 3:5."""
    root = tmp_path_factory.mktemp("shards")
    assert _data(root / "one") == 0
    for name, shards in (("a", "0:2"), ("b", "2:3"), ("c", "3:5")):
        assert _data(root / name, "--shards", shards) == 0
    return root


def test_merged_parts_equal_the_dataset_made_in_one_go(made, tmp_path, capsys):
    out = tmp_path / "merged"
    assert main(["merge-data", str(out), str(made / "c"), str(made / "a"), str(made / "b")]) == 0
    assert "5 shards of 3 parts, 90 configurations" in capsys.readouterr().out
    # the same manifest, text and all (counts, every shard's checksums, statistics)
    assert (out / "manifest.json").read_text() == (made / "one" / "manifest.json").read_text()
    one, merged = Dataset(made / "one"), Dataset(out)
    assert merged.manifest_sha256 == one.manifest_sha256  # a run trained on one resumes on the other
    for index in range(5):
        for name in (*ARRAYS, "shard"):
            suffix = "json" if name == "shard" else "npy"
            path = f"shards/shard-{index:05d}/{name}.{suffix}"
            assert (out / path).read_bytes() == (made / "one" / path).read_bytes(), path
    arrays = merged.load()
    assert arrays["q"].shape == (90, 7) and arrays["sdf"].shape == (90, 24, 8)


@pytest.mark.slow
def test_a_part_is_not_a_dataset_and_resumes_as_a_part(made, tmp_path, capsys):
    with pytest.raises(DatasetError, match=r"holds shards 0:2 of a dataset of 5 .*merge-data"):
        Dataset(made / "a")
    manifest = json.loads((made / "a" / "manifest.json").read_text())
    assert manifest["shard_range"] == [0, 2] and [r["index"] for r in manifest["shards"]] == [0, 1]
    assert "statistics" not in manifest and not manifest["complete"]
    # the same command again finds its shards done; a shard removed is generated again, the same
    part = tmp_path / "a"
    shutil.copytree(made / "a", part)
    shutil.rmtree(part / "shards" / "shard-00001")
    capsys.readouterr()
    assert _data(part, "--shards", "0:2") == 0
    assert "1 generated, 1 reused" in capsys.readouterr().out
    assert (part / "manifest.json").read_text() == (made / "a" / "manifest.json").read_text()
    # another range into the same directory, or the whole dataset, is refused
    assert _data(part, "--shards", "1:3") == 2
    assert "holds shards 0:2 of this dataset, not shards 1:3" in capsys.readouterr().err
    assert _data(part) == 2
    assert "not all of it" in capsys.readouterr().err


@pytest.mark.slow
def test_shards_zero_to_all_is_the_whole_dataset(made, tmp_path):
    assert _data(tmp_path / "all", "--shards", "0:5") == 0
    assert (tmp_path / "all" / "manifest.json").read_text() == (made / "one" / "manifest.json").read_text()


@pytest.mark.parametrize(("shards", "message"), [
    ("2:6", "not a range within the dataset's 5 shards (0:5; 90 configurations, 20 per shard)"),
    ("3:3", "shards 3:3 is not a range within"),
])
def test_shard_ranges_outside_the_dataset_are_refused(shards, message, tmp_path, capsys):
    assert _data(tmp_path / "x", "--shards", shards) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("shards", ["3", "a:b", "1:"])
def test_shard_ranges_that_are_not_start_stop_are_refused(shards, tmp_path, capsys):
    with pytest.raises(SystemExit):
        _data(tmp_path / "x", "--shards", shards)
    assert "takes START:STOP" in capsys.readouterr().err


def test_overlapping_parts_are_refused(made, tmp_path):
    assert _data(tmp_path / "d", "--shards", "1:3") == 0
    with pytest.raises(DatasetError, match=r"shard 1 is in both .*a and .*d \(overlapping ranges: "
                                           r"shards 0:2 and shards 1:3\)"):
        merge_datasets(tmp_path / "out", [made / "a", tmp_path / "d", made / "c"])
    with pytest.raises(DatasetError, match="shard 0 is in both"):  # a part twice
        merge_datasets(tmp_path / "out", [made / "a", made / "a", made / "b", made / "c"])
    with pytest.raises(DatasetError, match="shard 2 is in both"):  # the whole dataset and a part
        merge_datasets(tmp_path / "out", [made / "one", made / "b"])
    assert not (tmp_path / "out").exists()  # nothing is written before every check passes


def test_missing_shards_are_refused(made, tmp_path, capsys):
    assert main(["merge-data", str(tmp_path / "out"), str(made / "a"), str(made / "c")]) == 2
    err = capsys.readouterr().err
    assert "shards 2:3 of the dataset's 5 are in none of the parts" in err
    assert "--shards START:STOP" in err
    assert not (tmp_path / "out").exists()


def _edited_copy(source, target, edit):
    shutil.copytree(source, target)
    manifest = json.loads((target / "manifest.json").read_text())
    edit(manifest)
    (target / "manifest.json").write_text(json.dumps(manifest))
    return target


@pytest.mark.parametrize(("edit", "setting"), [
    (lambda m: m["robot"].update(name="other", urdf_sha256="0" * 64), "robot"),
    (lambda m: m["sampler"].update(surface_band=0.02), "sampler"),
    (lambda m: m.update(seed=6), "seed"),
    (lambda m: m.update(format_version=2), "format_version"),
    (lambda m: m.update(n_configs=100), "n_configs"),
])
def test_mismatched_settings_are_refused(made, tmp_path, edit, setting):
    other = _edited_copy(made / "b", tmp_path / "b", edit)
    with pytest.raises(DatasetError, match=rf"b was made with other settings than .*a \({setting}\)"):
        merge_datasets(tmp_path / "out", [made / "a", other, made / "c"])


@pytest.mark.slow
def test_a_part_made_with_another_seed_is_refused(made, tmp_path, capsys):
    assert main(["data", *[("6" if a == "5" else a) for a in DATA], "--out", str(tmp_path / "b"),
                 "--shards", "2:3"]) == 0
    assert main(["merge-data", str(tmp_path / "out"), str(made / "a"), str(tmp_path / "b"),
                 str(made / "c")]) == 2
    assert "other settings than" in capsys.readouterr().err


def test_damaged_or_unfinished_parts_are_refused(made, tmp_path):
    damaged = tmp_path / "damaged"
    shutil.copytree(made / "b", damaged)
    sdf = damaged / "shards" / "shard-00002" / "sdf.npy"
    array = np.load(sdf)
    array[0, 0, 0] += 1.0
    np.save(sdf, array)
    with pytest.raises(DatasetError, match="damaged: shard 2 is missing, incomplete or fails its checksums"):
        merge_datasets(tmp_path / "out", [made / "a", damaged, made / "c"])
    unfinished = _edited_copy(made / "b", tmp_path / "unfinished", lambda m: m.pop("shards"))
    with pytest.raises(DatasetError, match="unfinished: its generation did not finish"):
        merge_datasets(tmp_path / "out", [made / "a", unfinished, made / "c"])
    with pytest.raises(DatasetError, match="is not a dataset part"):
        merge_datasets(tmp_path / "out", [made / "a", tmp_path / "nothing"])


def test_merging_into_a_non_empty_directory_is_refused(made, tmp_path):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "something").write_text("x")
    with pytest.raises(DatasetError, match="is not empty"):
        merge_datasets(tmp_path / "out", [made / "a", made / "b", made / "c"])
