"""rndf_grasp scenes: files refused with a message naming the item, the generator's scenes
reproducible from their seed and readable back from YAML."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

from rndf_grasp import SceneError, generate_scenes, load_scene, scene_from_dict
from rndf_grasp.cli import main

SPHERE = {"shape": "sphere", "radius": 0.04, "position": [0.6, 0.0, 0.04]}


def _error(data) -> str:
    with pytest.raises(SceneError) as info:
        scene_from_dict(data)
    return str(info.value)


def test_a_scene_file_reads_back(tmp_path):
    path = tmp_path / "s.yaml"
    data = {
        "units": "m",
        "object": SPHERE,
        "obstacles": [
            {"shape": "box", "size": [0.05, 0.05, 0.2], "position": [0.6, 0.2, 0.1]},
            {"shape": "points", "points": [[0.5, -0.2, 0.3], [0.5, -0.2, 0.31]]},
        ],
        "table": {"height": 0.0, "center": [0.65, 0.0], "size": [0.7, 1.0]},
    }
    path.write_text(yaml.safe_dump(data))
    scene = load_scene(path)
    assert scene.object.shape == "sphere" and scene.object.radius == 0.04
    np.testing.assert_allclose(scene.object.centre, [0.6, 0.0, 0.04], atol=1e-12)
    assert len(scene.obstacles) == 1 and scene.obstacle_points.shape == (2, 3)
    (tmp_path / "s.json").write_text(json.dumps(data))
    assert load_scene(tmp_path / "s.json").object.radius == 0.04


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"object": {**SPHERE, "colour": "red"}}, r"^object\.colour: unknown key"),
        ({"object": SPHERE, "lights": 1}, r"^scene\.lights: unknown key"),
        ({"units": "mm", "object": SPHERE}, r"^units: 'mm' is not supported"),
        ({"object": {**SPHERE, "position": [600, 0, 40]}}, r"^object\.position: .*millimetres"),
        ({"object": {"shape": "cone", "position": [0.6, 0, 0]}}, r"^object\.shape: unknown shape 'cone'"),
        (
            {"object": {"shape": "box", "size": [0.1, -0.1, 0.1], "position": [0.6, 0, 0]}},
            r"^object\.size: must be > 0",
        ),
        ({"object": {"shape": "sphere", "position": [0.6, 0, 0]}}, r"^object\.radius: required"),
        (
            {"object": SPHERE, "obstacles": [{"shape": "box", "size": [1, 1, 1]}]},
            r"^obstacles\[0\]\.position: required",
        ),
        ({"object": SPHERE, "table": {"hieght": 0}}, r"^table\.hieght: unknown key"),
        ({"obstacles": []}, r"^object: required"),
    ],
)
def test_bad_scenes_name_the_item(data, message):
    import re

    assert re.search(message, _error(data)), _error(data)


def test_missing_and_unreadable_meshes(tmp_path):
    missing = {"object": {"shape": "mesh", "mesh": "nowhere.obj", "position": [0.6, 0, 0]}}
    with pytest.raises(SceneError, match=r"^object\.mesh: mesh file .*nowhere\.obj.* does not exist"):
        scene_from_dict(missing, base_dir=tmp_path)
    (tmp_path / "junk.obj").write_text("v 1 2 x\nf 1 2 3\n")
    junk = {"object": {"shape": "mesh", "mesh": "junk.obj", "position": [0.6, 0, 0]}}
    with pytest.raises(SceneError, match=r"^object\.mesh: .*junk\.obj.* is not a readable OBJ mesh"):
        scene_from_dict(junk, base_dir=tmp_path)
    (tmp_path / "empty.obj").write_text("# nothing\n")
    with pytest.raises(SceneError, match="holds no triangles"):
        scene_from_dict({"object": {**junk["object"], "mesh": "empty.obj"}}, base_dir=tmp_path)
    big = {"object": {"shape": "mesh", "mesh": "pybullet:duck.obj", "position": [0.6, 0, 0]}}  # 1.6 units
    assert scene_from_dict(big).object.shape == "mesh"
    with pytest.raises(SceneError, match=r"^object\.scale: the mesh is .* m across"):
        scene_from_dict({"object": {**big["object"], "scale": 10.0}})


def test_command_line_errors_are_one_line(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"object": {**SPHERE, "weight": 1}}))
    assert main(["plan", str(path), "--backend", "exact"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rndf-grasp: error: object.weight: unknown key") and "Traceback" not in err
    assert main(["plan", str(tmp_path / "none.yaml")]) == 2
    assert "scene: file" in capsys.readouterr().err


def test_generated_scenes_are_reproducible_and_round_trip():
    first = generate_scenes("power", 6, seed=3)
    again = generate_scenes("power", 6, seed=3)
    other = generate_scenes("power", 6, seed=4)
    assert [s.to_dict() for s in first] == [s.to_dict() for s in again]
    assert [s.to_dict() for s in first] != [s.to_dict() for s in other]
    for scene in first:
        assert 1 <= len(scene.obstacles) <= 3
        low = scene.object.mesh().bounds[0]
        assert abs(low[2] - 0.001) < 1e-5  # resting on the table
        extent = np.ptp(scene.object.local_mesh.vertices, axis=0).max()  # in its own frame
        assert 0.07 - 1e-4 <= extent <= 0.09 + 1e-4
        back = scene_from_dict(yaml.safe_load(yaml.safe_dump(scene.to_dict())))
        np.testing.assert_allclose(back.object.mesh().vertices, scene.object.mesh().vertices, atol=1e-9)
    sizes = {
        t: np.mean([np.ptp(s.object.local_mesh.vertices, 0).max() for s in generate_scenes(t, 8, 0)])
        for t in ("pinch", "power", "wrap")
    }
    assert sizes["pinch"] < sizes["power"] < sizes["wrap"]


def test_the_planner_imports_no_torch():
    code = (
        "import sys, rndf_grasp, rndf_grasp.backend, rndf_grasp.planner, rndf_grasp.cli;"
        "import rndf_grasp.evaluation, rndf_grasp.generator;"
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
