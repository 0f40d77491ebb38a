"""The console scripts that need an extra say which one when it is missing (rndf.entry_points)."""

from __future__ import annotations

import importlib
import importlib.util
from pathlib import Path

import pytest
import tomllib

from rndf import entry_points

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def test_pyproject_points_the_extras_scripts_at_the_launcher():
    scripts = tomllib.loads(PYPROJECT.read_text())["project"]["scripts"]
    for name, command in entry_points.COMMANDS.items():
        assert scripts[name] == f"rndf.entry_points:{name.removeprefix('rndf-')}"
        module, function = command.target.split(":")
        assert callable(getattr(importlib.import_module(module), function))
    extras = tomllib.loads(PYPROJECT.read_text())["project"]["optional-dependencies"]
    assert {c.extra for c in entry_points.COMMANDS.values()} <= set(extras)


@pytest.mark.parametrize("name", sorted(entry_points.COMMANDS))
def test_a_missing_module_of_the_extra_exits_2_naming_the_extra(name, monkeypatch, capsys):
    real_find_spec = importlib.util.find_spec

    def find_spec(module, *args):
        return None if module in ("torch", "igl") else real_find_spec(module, *args)

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)
    called = []
    monkeypatch.setattr(importlib, "import_module", lambda module: called.append(module))
    assert entry_points.launch(name) == 2
    err = capsys.readouterr().err
    extra = entry_points.COMMANDS[name].extra
    assert f"{name} needs the {extra} extra" in err and f"pip install 'rndf[{extra}]'" in err
    assert "missing: torch" in err and ("igl" in err) == (extra != "server")
    assert called == []  # nothing of the command was imported


def test_with_the_extra_installed_the_command_runs(monkeypatch):
    monkeypatch.setitem(
        entry_points.COMMANDS,
        "rndf-train",
        entry_points.Command("rndf-train", "train", ("json",), f"{__name__}:_answer"),
    )
    assert entry_points.train() == 7
    monkeypatch.setitem(
        entry_points.COMMANDS,
        "rndf-train",
        entry_points.Command("rndf-train", "train", ("json",), f"{__name__}:_nothing"),
    )
    assert entry_points.train() == 0  # a main that returns None (rndf_server.main.run) is success


def test_missing_modules_looks_up_without_importing():
    assert entry_points.missing_modules(["json", "no_such_module_here", "os.path"]) == ["no_such_module_here"]


def _answer() -> int:
    return 7


def _nothing() -> None:
    return None
