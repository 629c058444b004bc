"""Where a run's numbers come from: pinned snapshots of the code, and re-running a record.

- :func:`snapshot` makes (or finds) a git worktree of the repository at one commit under
  ``.snapshots/COMMIT``, so that a sweep started from it runs that commit's code whatever
  happens to the checkout meanwhile (``python -m rl.experiments ... --pin COMMIT``).
- :func:`reproduce` re-runs the first episodes of a recorded run from its config and
  compares every number with the record (``python -m rl.experiments reproduce RUN``);
  run it from a snapshot of the run's commit (the command does that by itself).
"""

from __future__ import annotations

import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
SNAPSHOTS = REPO / ".snapshots"


class ProvenanceError(RuntimeError):
    """A snapshot cannot be made or a run cannot be re-run; the message says why."""


def _git(*args: str, cwd: Path = REPO) -> str:
    try:
        out = subprocess.run(
            ["git", *args], cwd=cwd, capture_output=True, text=True, timeout=120, check=False
        )
    except (OSError, subprocess.SubprocessError) as exc:
        raise ProvenanceError(f"git {' '.join(args)} failed: {exc}") from None
    if out.returncode != 0:
        raise ProvenanceError(f"git {' '.join(args)}: {out.stderr.strip() or out.stdout.strip()}")
    return out.stdout.strip()


def snapshot(commit: str, root: Path = SNAPSHOTS) -> Path:
    """A clean worktree of ``commit`` (any name git resolves, e.g. HEAD) under ``root``."""
    full = _git("rev-parse", "--verify", f"{commit}^{{commit}}")
    where = root / full
    if where.exists():
        head = _git("rev-parse", "HEAD", cwd=where)
        dirty = _git("status", "--porcelain", "--untracked-files=no", cwd=where)
        if head != full or dirty:
            raise ProvenanceError(
                f"{where} is not a clean snapshot of {full} (HEAD {head}"
                f"{', modified files' if dirty else ''}); remove it (git worktree remove "
                f"--force {where}) and pin again."
            )
        return where
    root.mkdir(parents=True, exist_ok=True)
    _git("worktree", "add", "--detach", str(where), full)
    return where


@dataclass
class Reproduction:
    """The outcome of :func:`reproduce`: per episode, whether every number matched."""

    run: Path
    episodes: int
    mismatches: list[tuple[int, dict[str, Any], dict[str, Any]]]
    machine_note: str = ""
    """Where the run was computed on another kind of CPU (:func:`rl.book.machine_note`)."""

    @property
    def exact(self) -> bool:
        return not self.mismatches

    def report(self) -> str:
        if self.exact:
            return f"{self.run}: episodes 0-{self.episodes - 1} reproduce bit for bit"
        return self._differences() + self.machine_note

    def _differences(self) -> str:
        i, want, got = self.mismatches[0]
        diffs = ", ".join(
            f"{k}: recorded {want[k]!r}, now {got.get(k)!r}"
            for k in sorted(want)
            if want.get(k) != got.get(k)
        )
        return (
            f"{self.run}: {len(self.mismatches)} of {self.episodes} episodes differ; the first "
            f"is episode {i} ({diffs})"
        )


RERUN = """
import inspect, json, sys, tempfile
from pathlib import Path
from rl.config import RunConfig, StopRule
from rl.runner import RunPaths, run
cfg = RunConfig.from_dict(json.loads(sys.argv[1]))
stop = StopRule(min_episodes=int(sys.argv[2]))
with tempfile.TemporaryDirectory(prefix="reproduce-") as tmp:
    paths = RunPaths.of(cfg, Path(tmp), Path(tmp) / "ck")
    if getattr(cfg, "trainer", "single") == "population":
        from rl.population import run_population
        done, failed = run_population([cfg], stop, [paths], checkpoint_seconds=1e9,
                                      flush_denormal=True)
        assert not failed, failed
        records = done[0]
    else:
        flush = "flush_denormal" in inspect.signature(run).parameters  # older commits lack it
        kw = {"flush_denormal": True} if flush else {}
        records = run(cfg, stop, paths, checkpoint_seconds=1e9, **kw)
print(json.dumps(records))
"""
"""Re-runs a config's first episodes with the code of the current directory, as the
sweep workers run (one thread, subnormals flushed), and prints their records."""


def code_for(header: dict[str, Any]) -> Path:
    """The code a recorded run must be re-run with: this checkout if its sources are the
    run's (same digest), else a snapshot of the run's commit."""
    from .book import source_digest

    if header.get("source_digest") == source_digest():
        return REPO
    commit = header.get("commit")
    if not commit or commit == "unknown":
        raise ProvenanceError("the run's header names no commit to re-run it at.")
    return snapshot(commit)


def rerun(code: Path, config: dict[str, Any], episodes: int, what: str = "the run") -> list[Any]:
    """The records of the first ``episodes`` episodes of ``config`` (a header's config)
    computed by the code in ``code`` (a checkout or a snapshot), in a fresh process as the
    sweep workers run (:data:`RERUN`)."""
    import json
    import os
    import sys

    env = {**os.environ, "PYTHONPATH": str(code)}
    out = subprocess.run(
        [sys.executable, "-c", RERUN, json.dumps(config), str(episodes)],
        cwd=code, env=env, capture_output=True, text=True, check=False,
    )  # fmt: skip
    if out.returncode != 0:
        tail = out.stderr.strip().splitlines()[-1:] or ["no output"]
        raise ProvenanceError(f"re-running {what} at {code} failed: {tail[0]}")
    return list(json.loads(out.stdout.strip().splitlines()[-1]))


def reproduce(records: Path, episodes: int) -> Reproduction:
    """Re-run the first ``episodes`` episodes of the run recorded in ``records`` with the
    code that wrote it (:func:`code_for`; its trainer, its config, in a fresh process)
    and compare them with the record, bit for bit (the episode's wall time aside)."""
    from .records import read_records

    header, recorded = read_records(records)
    if header is None:
        raise ProvenanceError(f"{records} has no header: nothing to reproduce.")
    if not 1 <= episodes <= len(recorded):
        raise ProvenanceError(
            f"{records} holds {len(recorded)} episodes; ask for 1 to {len(recorded)}."
        )
    got = rerun(code_for(header), header["config"], episodes, what=str(records))
    bad = []
    for i, (want, now) in enumerate(zip(recorded[:episodes], got, strict=True)):
        w = {k: v for k, v in want.items() if k != "wall_time"}
        g = {k: v for k, v in now.items() if k != "wall_time"}
        if w != g:
            bad.append((i, w, g))
    from .book import machine_note

    return Reproduction(records, episodes, bad, machine_note(header))
