"""The ``dropzone`` command line: option values with a leading minus, defaults in help, clean errors."""

from __future__ import annotations

import argparse
import re

import pytest

from mission import cli
from perception.errors import ReconstructionFailed


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


@pytest.mark.parametrize("value, expected", [
    ("-7.47,-14.31", (-7.47, -14.31, 0.0)),
    ("-7,14.5,-2e1", (-7.0, 14.5, -20.0)),
    ("-.5,3", (-0.5, 3.0, 0.0)),
])
def test_negative_coordinates_are_option_values(value: str, expected: tuple[float, ...]) -> None:
    args = cli.build_parser().parse_args(["survey", "B", "--out", "O", "--target", value])
    assert args.target == pytest.approx(expected)
    assert args.bundle == "B" and args.out == "O"


def test_unknown_dashed_word_is_still_an_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["survey", "B", "--out", "O", "--target", "-x"])
    assert "--target" in capsys.readouterr().err


def _help_entries(parser: argparse.ArgumentParser) -> dict[str, str]:
    """Each option's help entry (flags, metavar and text, whitespace collapsed), by its longest flag."""
    entries: dict[str, str] = {}
    flag = None
    for line in parser.format_help().splitlines():
        head = re.match(r"^  (-[^ ]*(?: [A-Z_{},.]+)?(?:, -[^ ]*(?: [A-Z_{},.]+)?)*)", line)
        if head:
            flag = max(re.findall(r"-{1,2}[a-zA-Z][\w-]*", head.group(1)), key=len)
            entries[flag] = line
        elif flag and line.startswith("   "):
            entries[flag] += " " + line
        else:
            flag = None
    return {k: " ".join(v.split()) for k, v in entries.items()}


def test_every_command_shows_its_defaults() -> None:
    subs = _subparsers(cli.build_parser())
    assert {"trigger", "survey", "demo", "synth"} <= subs.keys()
    checked = 0
    for name, sub in subs.items():
        entries = _help_entries(sub)
        for action in sub._actions:
            if action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
                continue
            flag = max(action.option_strings, key=len)
            assert "default" in entries[flag], f"dropzone {name} {flag}: no default in {entries[flag]!r}"
            checked += 1
    assert checked > 10
    trigger = _help_entries(subs["trigger"])
    assert "(default: 30.0)" in trigger["--duration"] and "(default: 900.0)" in trigger["--timeout"]


def test_progress_bars_close_before_the_error_line(monkeypatch: pytest.MonkeyPatch, tmp_path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    import mission.pipeline

    def failing(bundle, out, cfg, oracle=None, progress=None, target_xyz=None):
        assert progress is not None
        progress("reconstruct", 0.4)
        raise ReconstructionFailed("only 1 of 9 frames registered")

    monkeypatch.setattr(mission.pipeline, "run_survey", failing)
    code = cli.main(["-q", "survey", str(tmp_path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code != 0
    lines = err.split("\n")
    error_lines = [ln for ln in lines if "ReconstructionFailed" in ln]
    assert len(error_lines) == 1
    assert error_lines[0].startswith("dropzone survey: ReconstructionFailed: only 1 of 9"), repr(err)
    assert any("reconstruct" in ln and "40%" in ln for ln in lines[: lines.index(error_lines[0])]), repr(err)
