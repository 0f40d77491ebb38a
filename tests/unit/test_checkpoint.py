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
