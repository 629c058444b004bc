"""The parser a command line's ``main`` builds, caught just before it parses (for the
tests that read every option's help and parse every documented command)."""

import argparse
import importlib

import pytest

COMMANDS = {
    "safefilter": "safefilter.__main__",
    "envs": "envs.__main__",
    "verify": "verify.__main__",
    "rl.experiments": "rl.experiments",
    "rl.verdicts": "rl.verdicts",
    "rl.stats": "rl.stats",
    "rl.oracle": "rl.oracle",
    "rl.lookahead": "rl.lookahead",
}
"""Each ``python -m NAME`` and the module whose ``main`` builds its parser."""


class _Caught(BaseException):  # not Exception: a main may catch those
    def __init__(self, parser):
        self.parser = parser


def parser_of(module_name: str, monkeypatch) -> argparse.ArgumentParser:
    module = importlib.import_module(module_name)

    def catch(self, *args, **kwargs):
        raise _Caught(self)

    with monkeypatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", catch)
        with pytest.raises(_Caught) as caught:
            module.main([]) if "argv" in module.main.__code__.co_varnames else module.main()
    return caught.value.parser
