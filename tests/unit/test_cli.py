"""The `hil` parser: every option explained, every command with an example, the same
--json/--quiet everywhere, a version."""

from __future__ import annotations

import argparse
import json
import math
from importlib.metadata import version

import numpy as np
import pytest

import hil
from hil.cli import build_parser, main
from hil.commands.common import json_text


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


@pytest.mark.parametrize("name", sorted(_subparsers()))
def test_every_option_has_help_and_every_command_an_example(name: str) -> None:
    p = _subparsers()[name]
    missing = [a.dest for a in p._actions if not a.help or a.help == argparse.SUPPRESS]
    assert not missing, f"hil {name}: options without help: {missing}"
    text = p.format_help()
    # the README: every --help ends with an example (the epilog, after the options)
    assert p.epilog and p.epilog.lower().startswith("example"), \
        f"hil {name} --help does not end with an example"
    assert "--json" in text and "--quiet" in text


@pytest.mark.parametrize("name", ["run", "plant", "ecu"])
def test_bus_commands_take_python_cans_options(name: str) -> None:
    text = _subparsers()[name].format_help()
    for option in ("--bus SPEC", "-i INTERFACE, --interface INTERFACE",
                   "-c CHANNEL, --channel CHANNEL", "-b BITRATE, --bitrate BITRATE"):
        assert option in text, (name, option)


def test_version(capsys) -> None:
    assert hil.__version__ == version("railbrake-hil")
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.split()[:2] == ["hil", hil.__version__]


def test_exit_codes_are_in_the_help() -> None:
    text = build_parser().format_help()
    assert "exit codes: 0 success; 1" in text and "2 bad input" in text and "130" in text


def test_json_text_is_strict_json() -> None:
    text = json_text({"a": math.nan, "b": [np.float64(1.5), np.int64(2), math.inf],
                      "c": (1, 2)})  # hil.results.jsonio's rules
    assert json.loads(text) == {"a": None, "b": [1.5, 2, None], "c": [1, 2]}


def test_a_usage_error_is_one_json_object_with_json(capsys) -> None:
    assert main(["plant", "case1", "--bus", "virtual:x", "--json"]) == 2
    out = capsys.readouterr()
    data = json.loads(out.out)
    assert data["exit_code"] == 2 and data["error"]["type"] == "UsageError"
    assert "no other node can join" in data["error"]["message"]
    assert "hil: error:" in out.err


def test_a_command_line_builds_only_its_commands_parser() -> None:
    """`hil analyze ...` imports hil.commands.analyze alone; its parser is the one the
    whole parser has, and every listed command's module registers that command."""
    from hil.cli import COMMANDS, _command_of

    assert sorted(COMMANDS) == sorted(_subparsers())
    for name in COMMANDS:
        parser = build_parser(name)
        action = next(a for a in parser._actions
                      if isinstance(a, argparse._SubParsersAction))
        assert list(action.choices) == [name]
        assert action.choices[name].format_help() == _subparsers()[name].format_help()
    assert _command_of(["--debug", "analyze", "x.log"]) == "analyze"
    assert _command_of(["--version"]) is None
    assert build_parser(None).format_help() == build_parser("bogus").format_help()


def test_quiet_silences_the_nodes_warnings_too(caplog, monkeypatch):
    """-q: no notes on stderr, and a node's logged warning (a frame dropped as
    undecodable, which a fault campaign provokes on purpose) is a note; errors stay."""
    import logging

    import hil.commands.scenarios as command
    from hil.cli import main

    def logs(args) -> int:  # what a node does during the command
        logging.getLogger("bus.network").warning("PLANT: dropping undecodable frame")
        logging.getLogger("bus.network").error("an error still prints")
        return 0

    monkeypatch.setattr(command, "run", logs)
    # (not caplog.at_level: it lifts logging.disable for its level)
    assert main(["scenarios", "-q"]) == 0
    assert [r.getMessage() for r in caplog.records] == ["an error still prints"]
    assert logging.root.manager.disable == logging.NOTSET  # given back after the command


def test_a_reader_that_leaves_early_is_no_internal_error() -> None:
    """`hil ... | head`: stdout's reader gone is exit 141 (as a shell reports SIGPIPE),
    without the 'internal error, please report it' of a bug."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "hil", "scenarios", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # before hil has imported anything, let alone written
    stderr = proc.stderr.read()
    assert proc.wait(timeout=60) == 141, stderr
    assert "internal error" not in stderr and "Traceback" not in stderr


def test_scenarios_prints_a_builtin_file_that_loads_as_it(tmp_path, capsys) -> None:
    """`hil scenarios case2 > my.toml`: the shipped text, comments and all, which loads as
    the built-in case does; an unknown name lists the known ones."""
    from hil.scenario import load_scenario

    assert main(["scenarios", "case2"]) == 0
    text = capsys.readouterr().out
    assert text.startswith("# Case 2 of the paper")
    (tmp_path / "my.toml").write_text(text)
    mine, shipped = load_scenario(str(tmp_path / "my.toml")), load_scenario("case2")
    assert (mine.n, mine.dt, mine.events, mine.gains) == (shipped.n, shipped.dt,
                                                           shipped.events, shipped.gains)
    assert main(["scenarios", "case9"]) == 2
    assert "case1, case1-dry-rail" in capsys.readouterr().err
