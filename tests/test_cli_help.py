"""Every option of every command line says what it does: the parser each ``main`` builds
is caught before it parses, and each of its options (and its subcommands') must carry
help text."""

import argparse
import importlib

import pytest

COMMANDS = ["safefilter.__main__", "envs.__main__", "verify.__main__", "rl.experiments",
            "rl.verdicts", "rl.stats"]  # fmt: skip


class _Caught(BaseException):  # not Exception: a main may catch those
    def __init__(self, parser):
        self.parser = parser


def _parser_of(module_name, monkeypatch):
    module = importlib.import_module(module_name)

    def catch(self, *args, **kwargs):
        raise _Caught(self)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", catch)
    with pytest.raises(_Caught) as caught:
        module.main([]) if "argv" in module.main.__code__.co_varnames else module.main()
    return caught.value.parser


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


@pytest.mark.parametrize("module_name", COMMANDS)
def test_every_option_has_help(module_name, monkeypatch):
    parser = _parser_of(module_name, monkeypatch)
    assert _silent(parser, f"python -m {module_name.removesuffix('.__main__')}") == []
