"""Every ``idcmmd`` subcommand in one shape, with help written for users (issue 14).

One module per command in ``idcmm.daemon.commands`` named as the command,
``register`` and ``run``; building the parser imports no heavy library; every
option has help, and no help text shows module names or reST markup.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import re
import subprocess
import sys
from pathlib import Path

import pytest

from idcmm.daemon import commands
from idcmm.daemon.cli import COMMANDS, build_parser, main

#: Libraries that ``idcmmd --help`` must not pay for.
HEAVY = ("zenoh", "scipy", "pyigtl", "rosbags", "matplotlib")
#: What a user should never read in --help: module paths, reST roles, literals, cross references.
MARKUP = re.compile(r"``|:mod:|:func:|:class:|idcmm\.(daemon|calibration|driver)|\bcmd_|_command\b")


def _parsers(parser: argparse.ArgumentParser, name: str = "idcmmd"):
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub, p in action.choices.items():
                yield from _parsers(p, f"{name} {sub}")


def test_commands_tuple_names_exactly_the_modules_of_the_package():
    modules = {m.name for m in pkgutil.iter_modules(commands.__path__)}
    assert set(COMMANDS) == modules
    assert len(COMMANDS) == len(set(COMMANDS))
    for name in COMMANDS:
        module = importlib.import_module(f"idcmm.daemon.commands.{name}")
        assert callable(module.register) and callable(module.run), name


def test_help_lists_the_commands_in_the_tuples_order():
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    assert tuple(sub.choices) == COMMANDS


def test_every_command_and_verb_runs_through_set_defaults_run():
    parser = build_parser()
    for name, p in _parsers(parser):
        if name == "idcmmd":
            continue
        assert callable(p.get_default("run")), f"{name} sets no run"


def test_every_option_has_help_and_no_help_shows_module_names_or_markup():
    for name, p in _parsers(build_parser()):
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                for choice in action._choices_actions:
                    assert choice.help and not MARKUP.search(choice.help), (name, choice.dest)
                continue
            assert action.help, f"{name}: {action.option_strings or action.dest} has no help"
        text = p.format_help()
        bad = MARKUP.search(text)
        assert bad is None, f"{name} --help shows {bad.group(0)!r}"


def test_building_the_parser_imports_no_heavy_library():
    code = (
        "import sys\n"
        "from idcmm.daemon.cli import build_parser\n"
        "build_parser().format_help()\n"
        f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == ""


def test_no_command_prints_help_and_exits_2(capsys):
    assert main([]) == 2
    assert "usage: idcmmd" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, missing",
    [
        (["calibrate"], "--port URL"),
        (["frame"], "define"),
        (["probe"], "pivot"),
        (["probe", "pivot", "--out", "x.json"], "--port URL"),
        (["verify"], "--port URL"),
    ],
)
def test_a_command_without_what_it_needs_says_what_is_missing_and_exits_2(argv, missing, capsys):
    # issue 19, item 11: was the whole help on stdout, saying nothing of what was missing
    assert main(argv) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert out == "" and len(lines) == 1 and missing in lines[0], err
    assert lines[0].startswith(f"idcmmd {' '.join(argv[:2] if argv[0] == 'probe' else argv[:1])}")


def test_usage_errors_are_one_line_naming_the_option(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["capture", "--out", "x.csv", "--ball-radius", "nan"])
    assert exc.value.code == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "--ball-radius" in lines[0] and "finite" in lines[0], lines


def test_calibrate_help_shows_the_steps_as_alternatives_not_a_required_argument():
    parser = build_parser()
    calibrate = next(p for name, p in _parsers(parser) if name == "idcmmd calibrate")
    usage = calibrate.format_usage()
    assert "STEP ..." not in usage and "calibrate solve SESSION" in usage, usage
    for step in ("simulate", "solve"):  # a step's usage is its own, not the parent's text
        sub = next(p for name, p in _parsers(parser) if name == f"idcmmd calibrate {step}")
        assert sub.format_usage().startswith(f"usage: idcmmd calibrate {step} [-h]"), step


def test_a_guided_option_before_a_step_is_refused_not_ignored(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["calibrate", "--install", "solve", "s.jsonl", "--nominal", "n.json", "--out", "c"])
    assert exc.value.code == 2
    assert "--install belongs to the guided calibration" in capsys.readouterr().err


def test_router_offers_no_mode_but_router():
    parser = build_parser()
    router = next(p for name, p in _parsers(parser) if name == "idcmmd router")
    mode = next(a for a in router._actions if "--mode" in a.option_strings)
    assert tuple(mode.choices) == ("router",)


def test_bad_usage_exits_2():
    with pytest.raises(SystemExit) as exc:
        main(["verify", "--locations", "many"])
    assert exc.value.code == 2


def test_ctrl_c_in_a_command_exits_130(monkeypatch):
    from idcmm.daemon.commands import info

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(info, "run", interrupted)
    assert main(["info", "--port", "loop://"]) == 130


def test_rate_means_the_same_in_both_bridges():
    """Issue 19 item 11: ``--rate`` was '> 0' for igtl and '0 = every tip' for ros2."""
    parser = build_parser()
    for name in ("idcmmd igtl", "idcmmd ros2"):
        sub = next(p for n, p in _parsers(parser) if n == name)
        rate = next(a for a in sub._actions if "--rate" in a.option_strings)
        assert "0: every tip" in rate.help, (name, rate.help)
        assert rate.type("0") == 0.0 and rate.type("25") == 25.0
        for bad in ("-1", "nan", "inf"):
            with pytest.raises(argparse.ArgumentTypeError):
                rate.type(bad)


def test_the_guided_commands_defaults_are_their_options_defaults():
    """Issue 20: CLI defaults come from one place (the typed options), so the two cannot
    drift; every flag the options know has the options' default."""
    from dataclasses import fields

    from idcmm.daemon.bench.budget import DESIGN_FLAGS
    from idcmm.daemon.bench.options import (
        BenchOptions,
        CalibrateOptions,
        PivotOptions,
        VerifyOptions,
    )
    from idcmm.daemon.commands.calibrate import guided_flow

    parser = build_parser()
    emulated = parser.parse_args(["calibrate", "--emulate"])
    for name, options in (("idcmmd calibrate", CalibrateOptions()),
                          ("idcmmd verify", VerifyOptions()),
                          ("idcmmd probe pivot", PivotOptions())):  # fmt: skip
        sub = next(p for n, p in _parsers(parser) if n == name)
        dests = {a.dest for a in sub._actions}
        checked = []
        for f in (*fields(options), *fields(BenchOptions)):
            if f.name in dests and f.name not in ("bench", "install") and f.name != "seed":
                value = getattr(options.bench if f in fields(BenchOptions) else options, f.name)
                if name == "idcmmd calibrate" and f.name in DESIGN_FLAGS:
                    # None: not given, so that the bench-time budget may trim it; the
                    # command boundary fills the options' default
                    assert sub.get_default(f.name) is None, f.name
                    assert getattr(guided_flow(emulated, None).opts, f.name) == value
                    checked.append(f.name)
                elif value not in (None, ""):  # "" and None both say "not given"
                    assert sub.get_default(f.name) == value, (name, f.name)
                    checked.append(f.name)
        assert len(checked) >= 3, (name, checked)  # the counts and limits were compared


def test_every_option_is_in_a_document():
    """Issue 19 item 11: ``info --tip`` was in no document. Every option of every command
    is named in the README or docs/, so a user who reads them can find it."""
    root = Path(__file__).resolve().parents[2]
    text = "\n".join(
        p.read_text(encoding="utf-8") for p in [root / "README.md", *(root / "docs").rglob("*.md")]
    )
    missing = sorted(
        f"{name} {a.option_strings[-1]}"
        for name, p in _parsers(build_parser())
        for a in p._actions
        if a.option_strings and a.dest != "help"
        and not re.search(re.escape(a.option_strings[-1]) + r"(?![\w-])", text)
    )  # fmt: skip
    assert missing == [], missing


@pytest.mark.parametrize(
    ("argv", "otherwise"),
    [
        (["verify"], "--resume FILE to evaluate a complete session"),
        (["check", "--calibration", "cal.json"], "--resume FILE to evaluate a complete check"),
        (["probe", "pivot"], "--resume FILE to solve a complete session again"),
    ],
)
def test_a_guided_command_without_an_arm_says_how_to_give_one(
    argv: list[str], otherwise: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "no arm: pass --port URL (e.g. /dev/microscribe) or --emulate" in err
    assert otherwise in err and len(err.strip().splitlines()) == 1
