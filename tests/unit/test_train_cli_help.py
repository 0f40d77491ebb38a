"""``rndf-train fit --help`` names every default."""

from __future__ import annotations

import argparse

from rndf_training.cli import build_parser


def _fit_parser() -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices["fit"]


def test_fit_help_shows_each_default():
    parser = _fit_parser()
    formatter = parser._get_formatter()
    helps = {a.option_strings[-1]: formatter._get_help_string(a) for a in parser._actions if a.option_strings}
    for option, default in [("--epochs", "100"), ("--batch-size", "1024"), ("--lr", "0.005"),
                            ("--warmup-steps", "500"), ("--final-lr-ratio", "0.01"), ("--arch", "rndf"),
                            ("--k", "64"), ("--patience", "15"), ("--val-fraction", "0.02"),
                            ("--seed", "0"), ("--model-version", "1.0.0"), ("--native", "auto"),
                            ("--weight-decay", "0.0")]:
        assert helps[option].endswith(f"(default: {default})"), option
    for action in parser._actions:  # every option with a value to name has it in its help, once
        text = helps.get(action.option_strings[-1], "") if action.option_strings else ""
        if action.option_strings and not isinstance(action.default, bool) and action.default not in (
            None, (), [], argparse.SUPPRESS
        ):
            assert text.count("default") == 1, action.dest
    assert helps["--clip-grad-norm"].endswith("May change on --resume")  # its help names it already
    assert "RUN the --out directory's name" in helps["--model-id"]
    rendered = " ".join(parser.format_help().split())
    assert "at most this many (early stopping may end sooner) (default: 100)" in rendered
