"""``rndf-grasp replay``: the PyBullet lift test again on recorded plans. A recorded plan
replayed under the protocol it was recorded with gives the recorded result (the scene is
generated again from its name, the simulation is deterministic); the record keeps its
plan and says which protocol it was tested with; bad records and options are one-line
errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rndf_grasp.cli import main
from rndf_grasp.errors import GraspError
from rndf_grasp.evaluation import replay
from rndf_grasp.physics import SQUEEZE_RAD, PhysicsProtocol

pytestmark = pytest.mark.slow

RECORDS = Path(__file__).resolve().parents[2] / "docs" / "grasp" / "results"
# recorded on 21 December 2026 with the protocol then: 0.15 rad, 3 N m, 0.5 s
BEFORE = PhysicsProtocol(squeeze=0.15, grip_torque=3.0, settle_s=0.5)


def _records(name: str, n: int) -> list[dict]:
    lines = (RECORDS / name).read_text().splitlines()[:n]
    return [json.loads(line) for line in lines]


def test_a_recorded_plan_replays_to_its_recorded_result(tmp_path):
    records = _records("power-service-k32-table.jsonl", 2)  # one held, one dropped
    assert [r["held"] for r in records] == [True, False]
    out = tmp_path / "replayed.jsonl"
    summary = replay(records, protocol=BEFORE, out=out)
    again = [json.loads(line) for line in out.read_text().splitlines()]
    for old, new in zip(records, again):
        assert new["plan"] == old["plan"] and new["exact"] == old["exact"]
        assert new["held"] == old["held"]
        assert new["physics"]["max_gap_m"] == pytest.approx(old["physics"]["max_gap_m"], abs=1e-9)
        assert (new["physics"]["squeeze"], new["physics"]["grip_torque"]) == (0.15, 3.0)
    assert summary["held"] == 0.5 and summary["scenes"] == 2


def test_the_default_protocol_closes_a_power_grasp_further_than_a_wrap():
    default = PhysicsProtocol()
    assert default.squeeze_for("power") == SQUEEZE_RAD["power"] > default.squeeze_for("wrap")
    assert PhysicsProtocol(squeeze=0.3).squeeze_for("power") == 0.3


def test_bad_records_and_options_are_one_line_errors(tmp_path, capsys):
    with pytest.raises(GraspError, match=r"record 'my-scene': not a generated scene's name"):
        replay([{"scene": "my-scene", "planned": True}])
    junk = tmp_path / "junk.jsonl"
    junk.write_text("{not json\n")
    assert main(["replay", str(junk)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rndf-grasp: error: records ") and "Traceback" not in err
    good = tmp_path / "one.jsonl"
    good.write_text(json.dumps(_records("power-service-k32-table.jsonl", 1)[0]) + "\n")
    assert main(["replay", str(good), "--grip-torque", "-1"]) == 2
    assert "--grip-torque: -1.0 is not a number in [0, 100)" in capsys.readouterr().err
    assert main(["replay", str(good), "--squeeze", "nan"]) == 2
    assert "--squeeze: nan" in capsys.readouterr().err
