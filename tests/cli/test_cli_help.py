"""Every command and subcommand has a working --help, and every flag with a default shows it."""

import argparse

import pytest

from mi_lego.cli import build_parser, main


def _walk(parser, path=()):
    yield path, parser
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _walk(sub, (*path, name))


def _missing_defaults(parser):
    out = []
    for a in parser._actions:
        if a.help == argparse.SUPPRESS or not a.option_strings or isinstance(a, (argparse._HelpAction,
                                                                                  argparse._VersionAction)):
            continue
        if a.default in (None, False, argparse.SUPPRESS) or a.default == []:
            continue
        if "default" not in (a.help or ""):
            out.append(a.option_strings[-1])
    return out


def test_help_and_defaults_of_every_command(capsys):
    missing = {}
    for path, parser in _walk(build_parser()):
        with pytest.raises(SystemExit) as e:
            main([*path, "--help"])
        assert e.value.code == 0, path
        assert capsys.readouterr().out.startswith("usage: mi-lego")
        if _missing_defaults(parser):
            missing[" ".join(path)] = _missing_defaults(parser)
    assert not missing, f"flags whose help does not show their default: {missing}"
