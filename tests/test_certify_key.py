"""The resume key is checked as strictly as the compile cache checks its libraries: a key
(or a folder) that someone else could read, write or plant would let them forge a
certificate that resumes to "proved" for a refuted claim. Each case here is refused with a
message that says why and how to fix it, and an unknown result is still returned (without
a token) when its key cannot be trusted."""

import logging
import os

import casadi as ca
import pytest

from safefilter import ControlAffineSystem, StateIndex
from verify import certify
from verify.__main__ import USAGE, main
from verify.resume import KEY_FILE, KeyFileError

NOBODY = 65534


def _claim():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)  # a claim that takes a few hundred boxes
    system = ControlAffineSystem.from_dynamics(x, u, x_dot=ca.vertcat(x[1], u), u_min=-1, u_max=1)
    return StateIndex(system, [x[0] ** 2 + x[1] - 1.0]), ([-1.0, -1.0], [1.0, 1.0])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv("SAFEFILTER_CACHE", str(folder))
    return folder


def _partial():
    index, region = _claim()
    return certify(index, region, None, eta=1.0, max_boxes=8, batch=4, compiled=False)


def _resume(partial):
    index, region = _claim()
    return certify(index, region, None, eta=1.0, resume_from=partial, compiled=False)


def test_a_fresh_key_is_private_and_resumes(cache):
    partial = _partial()
    key = cache / KEY_FILE
    assert partial.token and oct(key.stat().st_mode & 0o777) == "0o600"
    assert _resume(partial).status in ("proved", "refuted")


def _readable(key):
    key.chmod(0o644)


def _group_writable(key):
    key.chmod(0o620)


def _planted(key):
    os.chown(key, NOBODY, NOBODY)


def _linked(key):
    real = key.with_name("elsewhere.key")
    key.rename(real)
    key.symlink_to(real)


def _a_folder(key):
    key.unlink()
    key.mkdir()


def _short(key):
    key.write_bytes(b"0" * 16)


def _open_folder(key):
    key.parent.chmod(0o777)


CASES = {
    "readable by others": (_readable, "mode 0644"),
    "group-writable": (_group_writable, "mode 0620"),
    "planted by another user": (_planted, f"owned by uid {NOBODY}"),
    "a symbolic link": (_linked, "symbolic link"),
    "not a file": (_a_folder, "not a regular file"),
    "too short": (_short, "32 bytes"),
    "in a world-writable folder": (_open_folder, "writable by group or others"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_key_others_could_read_or_plant_is_refused(cache, case, caplog):
    if case == "planted by another user" and os.geteuid() != 0:
        pytest.skip("needs root to give the key to another user")
    partial = _partial()
    spoil, why = CASES[case]
    spoil(cache / KEY_FILE)
    with pytest.raises(KeyFileError, match=why) as exc:
        _resume(partial)
    assert (
        "rm " in str(exc.value) or "chmod" in str(exc.value) or "SAFEFILTER_CACHE" in str(exc.value)
    )
    with caplog.at_level(logging.WARNING, logger="verify.resume"):
        again = _partial()  # the result is still returned, without a token
    assert again.status == "unknown" and again.token == ""
    assert "cannot be resumed" in caplog.text


def test_the_cli_refuses_a_planted_key_with_a_usage_error(cache, tmp_path, capsys):
    args = ["certify", "--v-max", "0", "--max-boxes", "3000", "--json"]
    assert main(args) == 2
    saved = tmp_path / "open.json"
    saved.write_text(capsys.readouterr().out)
    (cache / KEY_FILE).chmod(0o644)
    with pytest.raises(SystemExit) as exc:
        main(["certify", "--v-max", "0", "--resume", str(saved)])
    assert exc.value.code == USAGE
    err = capsys.readouterr().err
    assert "mode 0644" in err and "forge" in err
