"""Training speed as a user meets it: whole ``python -m rl.experiments safety`` processes
on one core, the single-run trainer against a population, steps counted from the records.

Each repeat runs, one after the other (so that drift of the machine hits both), the same
``--seeds`` SSA+RL seeds (0..N-1) twice: with the single-run trainer (one run after the
other), then as one population (the CPU's default precision unless ``--dtype``), each run
``--episodes`` episodes, into a fresh results folder, ``--workers 1``. A row's rate is the
environment steps its records count (the 1024-step warm-ups included: the same seeds on
both rows, so that they weigh about the same) over the process's wall time (start-up and
compilation included); the table gives the medians over the repeats and the ratio of the
medians.

Run: python benchmarks/cli_speed.py [--episodes 4] [--repeats 2] [--seeds 8]
[--dtype portable]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rl.records import read_records

ROOT = Path(__file__).resolve().parents[1]


def run(trainer: list[str], seeds: int, episodes: int, steps: int | None) -> float:
    """Env steps per second of one ``safety`` process (``trainer``: its trainer options);
    prints its steps and seconds."""
    with tempfile.TemporaryDirectory() as out:
        cmd = [
            sys.executable, "-m", "rl.experiments", "safety", "--out", out,
            "--variants", "SSA+RL", "--seeds", f"0-{seeds - 1}", "--episodes", str(episodes),
            "--workers", "1", "--no-progress", *trainer,
        ]  # fmt: skip
        if steps is not None:
            cmd += ["--max-episode-steps", str(steps)]
        start = time.perf_counter()
        subprocess.run(cmd, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
        elapsed = time.perf_counter() - start
        files = sorted(Path(out, "records").rglob("seed*.jsonl"))
        if len(files) != seeds:
            raise RuntimeError(f"{cmd} left {len(files)} records files, not {seeds}")
        total = sum(read_records(f)[1][-1]["total_steps"] for f in files)
    print(f"{' '.join(trainer)}: {total} steps in {elapsed:.1f} s", flush=True)
    return total / elapsed


def main(
    episodes: int = 4, repeats: int = 2, seeds: int = 8, dtype: str | None = None,
    max_episode_steps: int | None = None,
) -> dict[str, float]:  # fmt: skip
    population = ["--trainer", "population", "--members", str(seeds)]
    if dtype is not None:
        population += ["--dtype", dtype]
    rates: dict[str, list[float]] = {"single": [], "population": []}
    for _ in range(repeats):
        rates["single"].append(run(["--trainer", "single"], seeds, episodes, max_episode_steps))
        rates["population"].append(run(population, seeds, episodes, max_episode_steps))
    single, pop = (float(np.median(rates[k])) for k in ("single", "population"))
    what = f"P={seeds}, " + (dtype or "the CPU's default precision")
    print(f"\nSSA+RL from the command line, seeds 0-{seeds - 1}, {episodes} episodes a run, "
          f"one core, median of {repeats}\n")  # fmt: skip
    print("| trainer | env steps per second per core | vs single |")
    print("| --- | ---: | ---: |")
    print(f"| single-run Trainer (`--trainer single`, a run at a time) | {single:.1f} | 1.00x |")
    print(f"| population ({what}) | {pop:.1f} | {pop / single:.2f}x |")
    return {"single": single, "population": pop}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4, help="episodes a run (default 4)")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each row (default 2)")
    parser.add_argument("--seeds", type=int, default=8, help="seeds, and members (default 8)")
    parser.add_argument(
        "--dtype", choices=("portable", "float32", "bfloat16"), default=None,
        help="the population's precision (default: the CPU's)",
    )  # fmt: skip
    args = parser.parse_args()
    main(args.episodes, args.repeats, args.seeds, args.dtype)
