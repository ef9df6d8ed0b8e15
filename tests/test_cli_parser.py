"""The command line as a mature tool: a version, and a help line for every option of every
command (a walk of the parser, so that a new option without one fails here)."""

import argparse
import re

from lucidgames.services.cli.parsers import build_parser


def _walk(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _walk(sub, path + (name,))
        else:
            yield path, action


def test_every_option_of_every_command_has_a_help_line():
    seen, missing = 0, []
    for path, action in _walk(build_parser()):
        if isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            continue
        seen += 1
        if not (action.help or "").strip():
            missing.append(" ".join(path + (action.option_strings[0] if action.option_strings else action.dest,)))
    assert seen > 100  # the walk reached every sub-command's options
    assert missing == []


def test_the_help_shows_defaults_and_the_version_its_package(capsys):
    from importlib.metadata import version

    p = build_parser()
    try:
        p.parse_args(["--version"])
    except SystemExit as e:
        assert e.code == 0
    assert capsys.readouterr().out.strip() == f"lucidgames {version('lucidgames')}"
    run = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices["run"]
    text = re.sub(r"\s+", " ", run.format_help())
    assert "episode length [s] (default: 8.0)" in text and "(default: robust)" in text
