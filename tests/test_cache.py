"""The compile cache loads only what this user built, for the build asked for, and every
way it can fail is a CodegenError naming the path and the fix."""

import json
import os
import shutil
import stat
import threading
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import envs  # noqa: F401  (registers the environment)
import safefilter.cache as cache_mod
from safefilter import SSA, CodegenError
from safefilter.cache import build_library, default_cache_dir
from safefilter.codegen import build_filter_library, generate

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")


def plant(source_lib: Path, target_lib: Path) -> None:
    """Put source_lib's bytes under target_lib's key with a matching checksum file."""
    tmp = target_lib.with_suffix(".planted")
    shutil.copyfile(source_lib, tmp)
    os.chmod(tmp, 0o700)
    os.replace(tmp, target_lib)  # a new file: nothing mapped is modified
    meta = target_lib.with_suffix(".json")
    meta.write_text(json.dumps({"sha256": cache_mod._sha256(target_lib)}))


def test_planted_library_for_other_slots_is_refused(paper_index, tmp_path):
    two, _, _ = build_filter_library(generate(SSA(paper_index), 2)[0], tmp_path / "a")
    eight, _, _ = build_filter_library(generate(SSA(paper_index), 8)[0], tmp_path / "b")
    plant(two, eight)
    with pytest.raises(CodegenError, match=r"reports the build .*K=2.*not the one asked.*K=8"):
        SSA(paper_index).compile(8, cache_dir=tmp_path / "b")
    with pytest.raises(CodegenError, match=str(eight)):
        SSA(paper_index).compile(8, cache_dir=tmp_path / "b")


def test_non_library_with_matching_checksum_is_a_codegen_error(paper_index, tmp_path):
    lib, _, _ = build_filter_library(generate(SSA(paper_index), 3)[0], tmp_path)
    junk = tmp_path / "junk"
    junk.write_bytes(b"#!/bin/sh\necho not a library\n")
    plant(junk, lib)
    with pytest.raises(CodegenError, match=r"does not load.*rm "):
        SSA(paper_index).compile(3, cache_dir=tmp_path)


def test_cache_is_private_even_under_umask_002(paper_index, tmp_path):
    old = os.umask(0o002)
    try:
        fast = SSA(paper_index).compile(2, cache_dir=tmp_path / "new" / "cache")
    finally:
        os.umask(old)
    mode = lambda p: stat.S_IMODE(os.stat(p).st_mode)  # noqa: E731
    assert mode(tmp_path / "new" / "cache") == 0o700
    assert mode(fast.library_path) & 0o077 == 0
    assert mode(fast.library_path.with_suffix(".json")) & 0o077 == 0


def test_group_writable_cache_or_entry_is_refused(paper_index, tmp_path):
    SSA(paper_index).compile(2, cache_dir=tmp_path)
    os.chmod(tmp_path, 0o770)
    with pytest.raises(CodegenError, match=rf"{tmp_path} is writable by group.*chmod go-w"):
        SSA(paper_index).compile(2, cache_dir=tmp_path)
    os.chmod(tmp_path, 0o700)
    lib = next(tmp_path.glob("sf_*.so"))
    os.chmod(lib, 0o766)
    with pytest.raises(CodegenError, match="writable by group or others"):
        SSA(paper_index).compile(2, cache_dir=tmp_path)


def test_entry_owned_by_someone_else_is_refused(paper_index, tmp_path, monkeypatch):
    SSA(paper_index).compile(2, cache_dir=tmp_path)
    uid = os.geteuid()
    monkeypatch.setattr(os, "geteuid", lambda: uid + 4242)  # as if another user ran it
    with pytest.raises(CodegenError, match=rf"owned by uid {uid}, not by you"):
        SSA(paper_index).compile(2, cache_dir=tmp_path)


def test_symlinked_entry_is_refused(paper_index, tmp_path):
    lib, _, _ = build_filter_library(generate(SSA(paper_index), 2)[0], tmp_path)
    real = tmp_path / "elsewhere.so"
    os.replace(lib, real)
    lib.symlink_to(real)
    with pytest.raises(CodegenError, match="symbolic link"):
        SSA(paper_index).compile(2, cache_dir=tmp_path)


@pytest.mark.parametrize("kind", ["file", "under_file", "permission"])
def test_unusable_cache_directory_is_a_codegen_error(paper_index, tmp_path, monkeypatch, kind):
    target = tmp_path / "cache"
    if kind == "file":
        target.write_text("not a directory")
    elif kind == "under_file":
        (tmp_path / "f").write_text("x")
        target = tmp_path / "f" / "cache"
    else:

        def refuse(*args, **kwargs):
            raise PermissionError(13, "Permission denied")

        monkeypatch.setattr(Path, "mkdir", refuse)
    with pytest.raises(CodegenError, match=rf"{target}.*SAFEFILTER_CACHE"):
        SSA(paper_index).compile(2, cache_dir=target)


def test_unwritable_cache_is_a_codegen_error(paper_index, tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(cache_mod.tempfile, "mkdtemp", refuse)
    with pytest.raises(CodegenError, match=rf"cannot write to the compile cache {tmp_path}"):
        SSA(paper_index).compile(2, cache_dir=tmp_path)


def test_environment_falls_back_to_numpy_with_one_warning(tmp_path, monkeypatch):
    bad = tmp_path / "a-file"
    bad.write_text("x")
    monkeypatch.setenv("SAFEFILTER_CACHE", str(bad))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        first = gym.make("ClusteredDynamic-v0")
        second = gym.make("ClusteredDynamic-v0")
    ours = [w for w in caught if "runs on NumPy" in str(w.message)]
    assert len(ours) == 1 and str(bad) in str(ours[0].message)
    assert first.unwrapped.world.backend == second.unwrapped.world.backend == "numpy"
    first.reset(seed=0)
    first.step(np.zeros(2))


def test_cache_location(monkeypatch, tmp_path):
    monkeypatch.delenv("SAFEFILTER_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_cache_dir() == tmp_path / "safefilter"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")
    monkeypatch.delenv("HOME", raising=False)

    def no_home():
        raise RuntimeError("Could not determine home directory.")

    monkeypatch.setattr(Path, "home", no_home)
    with pytest.raises(CodegenError, match="HOME is unset.*SAFEFILTER_CACHE"):
        default_cache_dir()
    monkeypatch.setenv("SAFEFILTER_CACHE", str(tmp_path / "explicit"))
    assert default_cache_dir() == tmp_path / "explicit"


def test_failed_and_killed_builds_leave_no_temp_directories(tmp_path):
    stale = tmp_path / ".build-999999999-leftover"  # from a build whose process is gone
    stale.mkdir(parents=True)
    with pytest.raises(CodegenError, match="failed on the generated code"):
        build_library("this is not C;", tmp_path)
    assert not list(tmp_path.glob(".build-*"))


def test_concurrent_compiles_of_one_key_see_whole_entries(paper_index, tmp_path):
    source = generate(SSA(paper_index, eta=0.3), 5)[0]
    results, errors = [], []

    def work():
        try:
            results.append(build_library(source, tmp_path))
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=work) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert sorted(hit for _, hit in results) == [False, True, True, True]
    assert len({path for path, _ in results}) == 1
