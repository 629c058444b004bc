"""Every option of every command line says what it does: the parser each ``main`` builds
is caught before it parses, and each of its options (and its subcommands') must carry
help text."""

import argparse

import pytest
from cli_helpers import COMMANDS, parser_of


def _silent(parser, where):
    """The options of ``parser`` (and its subcommands) without help text."""
    missing = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                missing += _silent(sub, f"{where} {name}")
        elif isinstance(action, argparse._HelpAction):
            continue
        elif not (action.help and action.help.strip()) or action.help == argparse.SUPPRESS:
            missing.append(f"{where} {'/'.join(action.option_strings) or action.dest}")
    return missing


@pytest.mark.parametrize("module_name", sorted(COMMANDS.values()))
def test_every_option_has_help(module_name, monkeypatch):
    parser = parser_of(module_name, monkeypatch)
    assert _silent(parser, f"python -m {module_name.removesuffix('.__main__')}") == []
