"""Checkpoint format: round trip and every rejected case."""

from __future__ import annotations

import json
import struct

import pytest
import torch

from rndf.checkpoint import (
    Checkpoint,
    CheckpointError,
    RobotInfo,
    load_checkpoint,
    read_metadata,
    save_checkpoint,
)
from rndf.networks import NetworkConfig, build_network


@pytest.fixture(scope="module")
def robot_info(iiwa) -> RobotInfo:
    return RobotInfo.from_description(iiwa)


def _checkpoint(robot_info, arch="rndf", k=64) -> Checkpoint:
    torch.manual_seed(0)
    net = build_network(NetworkConfig(arch=arch, n_joints=7, n_links=8, k=k))
    return Checkpoint(network=net, model_id=f"iiwa-{arch}", model_version="1.2.3", robot=robot_info,
                      dataset={"manifest_sha256": "abc"}, evaluation={"rmse_mm": 1.5})


@pytest.mark.parametrize("arch, k", [("rndf", 64), ("rndf", 128), ("multihead", 64), ("njsdf", 64)])
def test_round_trip(tmp_path, robot_info, arch, k):
    ckpt = _checkpoint(robot_info, arch, k)
    path = save_checkpoint(ckpt, tmp_path / "m.safetensors")
    loaded = load_checkpoint(path, expect_robot="iiwa", expect_urdf_sha256=robot_info.urdf_sha256)
    assert loaded.model_id == f"iiwa-{arch}" and loaded.model_version == "1.2.3"
    assert loaded.config == ckpt.config and loaded.robot == robot_info
    assert loaded.evaluation == {"rmse_mm": 1.5} and not loaded.network.training
    q, p = torch.randn(16, 7), torch.randn(16, 3)
    with torch.no_grad():
        torch.testing.assert_close(loaded.network(q, p), ckpt.network.eval()(q, p), rtol=0, atol=0)
    meta = read_metadata(path)
    assert meta["units"] == {"length": "m", "angle": "rad"} and meta["sign"] == "negative inside"
    assert meta["robot"]["link_names"][7] == "lbr_iiwa_link_7"


def test_float64_load(tmp_path, robot_info):
    path = save_checkpoint(_checkpoint(robot_info), tmp_path / "m.safetensors")
    net = load_checkpoint(path, dtype=torch.float64).network
    assert next(net.parameters()).dtype == torch.float64


def _rewrite_metadata(src, dst, edit):
    """Copy a safetensors file with its rndf metadata changed by ``edit(dict)``."""
    from safetensors.torch import load_file, save_file

    meta = read_metadata(src)
    edit(meta)
    save_file(load_file(str(src)), str(dst), metadata={"rndf": json.dumps(meta)})
    return dst


@pytest.mark.parametrize("edit, message", [
    (lambda m: m.update(format_version=99), "format version 99 is not supported"),
    (lambda m: m.update(format="other"), "not an rndf checkpoint"),
    (lambda m: m.pop("robot"), "metadata lacks"),
    (lambda m: m.update(sign="positive inside"), "sign convention"),
    (lambda m: m["network"].update(arch="transformer"), "bad network config"),
    (lambda m: m["network"].update(k=128), "weight .* has shape"),
    (lambda m: m["network"].update(arch="njsdf"), "do not match a njsdf network"),
    (lambda m: m.update(parameters=5), "metadata says 5 parameters"),
    (lambda m: m["robot"].update(link_names=["a", "b"]), "gives 8 links"),
    (lambda m: m["robot"].update(urdf_text="<robot/>"), "urdf_text does not match"),
    (lambda m: m.update(domain={"frame": "base", "lower": [0, 0, 0], "upper": [1, -1, 1]}), "bad domain"),
])
def test_rejects_inconsistent_metadata(tmp_path, robot_info, edit, message):
    good = save_checkpoint(_checkpoint(robot_info), tmp_path / "good.safetensors")
    bad = _rewrite_metadata(good, tmp_path / "bad.safetensors", edit)
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(bad)


def test_rejects_wrong_robot(tmp_path, robot_info):
    path = save_checkpoint(_checkpoint(robot_info), tmp_path / "m.safetensors")
    with pytest.raises(CheckpointError, match="for robot 'iiwa', not 'allegro'"):
        load_checkpoint(path, expect_robot="allegro")
    with pytest.raises(CheckpointError, match="another URDF"):
        load_checkpoint(path, expect_urdf_sha256="0" * 64)


def test_rejects_truncated_missing_and_foreign_files(tmp_path, robot_info):
    path = save_checkpoint(_checkpoint(robot_info), tmp_path / "m.safetensors")
    data = path.read_bytes()
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(truncated)
    with pytest.raises(CheckpointError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "absent.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="not a readable safetensors"):
        load_checkpoint(junk)
    from safetensors.torch import save_file

    plain = tmp_path / "plain.safetensors"
    save_file({"w": torch.zeros(2)}, str(plain))
    with pytest.raises(CheckpointError, match="no rndf metadata"):
        load_checkpoint(plain)
    header = struct.unpack("<Q", data[:8])[0]
    assert header > 0  # sanity: the file starts with a safetensors header length


def test_rejects_non_finite_weights(tmp_path, robot_info):
    ckpt = _checkpoint(robot_info)
    with torch.no_grad():
        next(ckpt.network.parameters())[0, 0] = float("nan")
    path = save_checkpoint(ckpt, tmp_path / "nan.safetensors")
    with pytest.raises(CheckpointError, match="NaN or infinite"):
        load_checkpoint(path)


def test_domain_round_trip_and_record(tmp_path, robot_info):
    """A checkpoint's training box survives saving; one without it loads with None, and
    record_domain adds it to the file without touching the weights."""
    import dataclasses

    from rndf.checkpoint import record_domain
    from rndf.domain import Domain

    box = Domain((-1.0, -1.0, -0.5), (1.0, 1.0, 1.5))
    with_box = dataclasses.replace(_checkpoint(robot_info), domain=box)
    assert load_checkpoint(save_checkpoint(with_box, tmp_path / "a.safetensors")).domain == box
    path = save_checkpoint(_checkpoint(robot_info), tmp_path / "b.safetensors")
    before = load_checkpoint(path)
    assert before.domain is None and "domain" not in read_metadata(path)
    record_domain(path, box)
    after = load_checkpoint(path)
    assert after.domain == box and after.evaluation == before.evaluation
    for name, tensor in before.network.state_dict().items():
        assert torch.equal(after.network.state_dict()[name], tensor)


# --- integrity digests -------------------------------------------------------------------


def _flip_weight_byte(src, dst, offset_from_end=5):
    """Copy a checkpoint with one byte of its weight data altered (the header untouched)."""
    data = bytearray(src.read_bytes())
    data[-offset_from_end] ^= 0x40
    dst.write_bytes(bytes(data))
    return dst


def test_flipped_weight_byte_is_refused_naming_the_tensor(tmp_path, robot_info):
    good = save_checkpoint(_checkpoint(robot_info), tmp_path / "good.safetensors")
    bad = _flip_weight_byte(good, tmp_path / "bad.safetensors")
    with pytest.raises(CheckpointError, match=r"weight '.*' does not match its recorded sha256"):
        load_checkpoint(bad)


@pytest.mark.parametrize("edit, field", [
    (lambda m: m.update(model_version="9.9.9"), "model_version"),
    (lambda m: m.update(evaluation={"rmse_mm": 0.1}), "evaluation"),
    (lambda m: m["robot"]["joint_limits"][0].__setitem__(1, 3.5), "robot"),
    (lambda m: m.update(domain={"frame": "base", "lower": [-9, -9, -9], "upper": [9, 9, 9]}), "domain"),
    (lambda m: m.update(model_id="other"), "model_id"),
])
def test_tampered_metadata_is_refused_naming_the_field(tmp_path, robot_info, edit, field):
    ckpt = _checkpoint(robot_info)
    from rndf.domain import Domain

    ckpt = Checkpoint(**{**ckpt.__dict__, "domain": Domain((-1, -1, -1), (1, 1, 1))})
    good = save_checkpoint(ckpt, tmp_path / "good.safetensors")
    bad = _rewrite_metadata(good, tmp_path / "bad.safetensors", edit)
    with pytest.raises(CheckpointError, match=f"metadata field '{field}' does not match"):
        load_checkpoint(bad)


def test_added_or_removed_metadata_is_refused(tmp_path, robot_info):
    good = save_checkpoint(_checkpoint(robot_info), tmp_path / "good.safetensors")
    added = _rewrite_metadata(good, tmp_path / "added.safetensors", lambda m: m.update(extra=1))
    with pytest.raises(CheckpointError, match="'extra' was added after"):
        load_checkpoint(added)
    unsealed = _rewrite_metadata(good, tmp_path / "unsealed.safetensors", lambda m: m.pop("integrity"))
    with pytest.raises(CheckpointError, match="integrity record is missing"):
        load_checkpoint(unsealed)


def test_version_1_needs_sealing(tmp_path, robot_info):
    from rndf.checkpoint import seal_checkpoint

    good = save_checkpoint(_checkpoint(robot_info), tmp_path / "good.safetensors")

    def as_version_1(m):
        m.pop("integrity")
        m["format_version"] = 1

    old = _rewrite_metadata(good, tmp_path / "old.safetensors", as_version_1)
    with pytest.raises(CheckpointError, match="version 1 has no integrity digests"):
        load_checkpoint(old)
    assert load_checkpoint(old, require_integrity=False).model_version == "1.2.3"
    seal_checkpoint(old)
    assert read_metadata(old)["format_version"] == 2
    assert load_checkpoint(old).model_version == "1.2.3"
    assert (old.stat().st_mode & 0o777) == 0o644


def test_record_evaluation_renews_the_digests(tmp_path, robot_info):
    from rndf.checkpoint import record_evaluation

    path = save_checkpoint(_checkpoint(robot_info), tmp_path / "m.safetensors")
    record_evaluation(path, {"rmse_m": 0.001})
    assert load_checkpoint(path).evaluation == {"rmse_m": 0.001}
