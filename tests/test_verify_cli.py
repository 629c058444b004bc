"""``python -m verify``: exit codes scripts can trust, bad values refused clearly."""

import subprocess
import sys

import pytest

import verify
from verify.__main__ import PROVED, REFUTED, UNKNOWN, USAGE, main


def test_exit_codes(capsys):
    assert main(["certify"]) == REFUTED  # the paper's index with its velocity bound
    fast_proof = ["--v-max", "0", "--u-max", "0.2", "--robot-speed", "0.005"]
    assert main(["certify", *fast_proof, "--obstacle-speed", "0.005"]) == PROVED
    assert main(["certify", "--v-max", "0", "--max-boxes", "10"]) == UNKNOWN
    out = capsys.readouterr().out
    assert "refuted after" in out and "proved after" in out and "unknown after" in out


@pytest.mark.parametrize(
    "args, message",
    [
        (["--d-low", "0.2", "--d-high", "0.1"], "distance range is empty"),
        (["--d-high", "nan"], "--d-high must be a finite number"),
        (["--k", "-1"], "--k must be >= 0"),
        (["--eta", "0"], "--eta must be positive"),
        (["--max-boxes", "0"], "--max-boxes must be positive"),
        (["--eta", "abc"], "invalid float value"),
    ],
)
def test_bad_values_are_usage_errors(args, message, capsys):
    with pytest.raises(SystemExit) as info:
        main(["certify", *args])
    assert info.value.code == USAGE
    assert message in capsys.readouterr().err


def test_relative_coordinates_are_said_so():
    proc = subprocess.run(
        [sys.executable, "-m", "verify", "certify", "--v-max", "0", "--k", "0.05"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == REFUTED
    assert "relative coordinates" in proc.stdout


def test_public_functions():
    assert callable(verify.certify) and callable(verify.falsify)
