"""Where a sweep stands, read from its records alone (nothing is locked or written): per
table row, how many runs there are, how many have their Table I episodes, how many have
finished Table II's protocol (the threshold reached, or the cap), how many are being
written now, and the episodes and environment steps recorded; then which commits and
which machines computed them, and when the newest episode was written; then the same for
the sweep's Table II runs where they are runs of their own, in ``OUT/table2``.

    python -m rl.experiments status --out results/final [--episodes 50] [--cap 300]
"""

from __future__ import annotations

import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from .book import mixed_marker
from .config import StopRule, threshold_episode
from .records import read_records
from .tables import _order, row_name

TABLE2 = "table2"
"""Where a sweep keeps Table II's runs when they are runs of their own (``OUT/table2``, as
``results/*/sweep.sh`` has them): the status of a sweep shows theirs after its own."""


@dataclass
class Row:
    runs: int = 0
    table1: int = 0
    table2: int = 0
    writing: int = 0
    mixed: int = 0
    episodes: int = 0
    steps: int = 0
    seeds: list[int] = field(default_factory=list)


def held_locks() -> set[str] | None:
    """The files some process holds an flock on, as "major:minor:inode" (``/proc/locks``,
    Linux); None where that cannot be read."""
    try:
        text = Path("/proc/locks").read_text()
    except OSError:
        return None
    return {
        f[5] for f in (ln.split() for ln in text.splitlines()) if len(f) > 5 and f[1] == "FLOCK"
    }


def being_written(records: Path, held: set[str] | None) -> bool | None:
    """Whether a run's lock is held now, read from ``held`` (:func:`held_locks`): the lock
    itself is not touched, since a probe of it could make a run starting at that moment
    fail to take it. None where it cannot be told."""
    if held is None:
        return None
    try:
        st = records.with_name(records.name + ".lock").stat()
    except OSError:
        return False
    return f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}" in held


def status(out: Path, episodes: int = 50, cap: int = 300) -> str:
    """The sweep under ``out`` as markdown (see the module docstring)."""
    rule = StopRule()  # Table II's threshold and window
    rows: dict[str, Row] = {}
    commits: Counter[str] = Counter()
    machines: Counter[str] = Counter()
    newest = 0.0
    held = held_locks()
    paths = sorted((out / "records").glob("*/seed*.jsonl"))
    for path in paths:
        header, records = read_records(path)  # a damaged file is an error naming it
        if header is None:
            continue  # created, its header not written yet
        row = rows.setdefault(row_name(header["config"]), Row())
        n = len(records)
        row.runs += 1
        row.seeds.append(int(header["config"]["seed"]))
        row.episodes += n
        row.steps += sum(int(r["steps"]) for r in records)
        row.table1 += n >= episodes
        reached = threshold_episode([r["reward"] for r in records], rule)
        row.table2 += n >= cap or (n >= episodes and reached is not None)
        row.writing += bool(being_written(path, held))
        row.mixed += mixed_marker(path).exists()
        commits[str(header.get("commit", "unknown"))[:7]] += 1
        m = header.get("machine")
        machines[f"{m['cpu']} ({m['isa']}, kind {m['kind'][:8]})" if m else "not recorded"] += 1
        if records:
            newest = max(newest, path.stat().st_mtime)
    if not rows:
        return f"{out}: no runs under {out / 'records'} yet.\n"
    total_steps = sum(r.steps for r in rows.values())
    lines = [
        f"{out}: {sum(r.runs for r in rows.values())} runs in {len(rows)} rows, "
        f"{sum(r.episodes for r in rows.values()):,} episodes and {total_steps:,} "
        "environment steps recorded"
        + (f"; the newest episode written {_ago(time.time() - newest)} ago." if newest else "."),
        "",
        f"| row | runs | seeds | Table I ({episodes} episodes) | Table II (threshold or "
        f"cap {cap}) | {'being written' if held is not None else 'being written (unknown)'} "
        "| episodes | steps |",
        "| --- | ---: | --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name in _order(list(rows)):
        r = rows[name]
        mixed = f" ({r.mixed} mixed)" if r.mixed else ""
        lines.append(
            f"| {name}{mixed} | {r.runs} | {_seeds(r.seeds)} | {r.table1} | {r.table2} "
            f"| {r.writing} | {r.episodes:,} | {r.steps:,} |"
        )
    lines += ["", "commits: " + _counts(commits), "machines: " + _counts(machines)]
    text = "\n".join(lines) + "\n"
    if (out / TABLE2 / "records").is_dir():  # the sweep's Table II, runs of their own
        text += "\nTable II's runs:\n\n" + status(out / TABLE2, episodes, cap)
    return text


def _counts(counter: Counter[str]) -> str:
    return "; ".join(f"{k} ({v} runs)" for k, v in counter.most_common())


def _seeds(seeds: list[int]) -> str:
    """Seeds as ranges: 0-9, 12, 20-21."""
    ranges: list[list[int]] = []
    for s in sorted(set(seeds)):
        if ranges and ranges[-1][1] == s - 1:
            ranges[-1][1] = s
        else:
            ranges.append([s, s])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in ranges)


def _ago(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
