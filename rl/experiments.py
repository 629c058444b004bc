"""The paper's experiments from the command line: sweeps, tables and plots.

Protocols (``docs/reference-setup.md``):

- ``safety`` (Table I): every run trains 50 episodes; success, failure (time limit) and
  collision rates and the mean episode reward over those 50.
- ``efficiency`` (Table II): the same runs continue until the mean reward of their last
  20 episodes reaches 1900 (episodes and environment steps until then), at most ``--cap``
  episodes; a run that hits the cap is "not reached within cap".
- ``table`` rebuilds both tables from the records alone; ``plot`` draws Fig. 4's curves.

One run is one variant and one seed; a sweep runs its runs in parallel (local processes,
one per core, or a Ray cluster with ``--ray``), skips finished runs and resumes
unfinished ones from their checkpoints. Records go to ``OUT/records/VARIANT/seedN.jsonl``
(commit them), checkpoints to ``--checkpoints`` (do not).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from .config import CPOSettings, RunConfig, StopRule, TD3Config
from .processes import run_all
from .records import RecordsError, read_records
from .runner import RunPaths, run
from .variants import BASELINES, VARIANTS, variant

QUICK_VARIANTS = ("RL", "SSA+RL", "LfD+SSA+RL")
QUICK_EPISODES, QUICK_STEPS = 3, 600
"""--quick's episodes per run and time limit: every part runs (environment, filter, TD3's
updates, which start after 1,024 of a run's 1,800 steps, the runner's records and
checkpoints, the tables), in 40 s on a 2-core AMD EPYC with AVX2."""


MAX_SEED = 2**32 - 1
MAX_SEEDS = 10_000


def parse_seeds(text: str) -> list[int]:
    """ "0-9" -> 0..9, "0,3,5" -> [0, 3, 5], "4" -> [4]; each in [0, 2**32), at most
    10,000 of them, none twice."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if "-" in part[1:]:
                lo, hi = (int(v) for v in part.split("-", 1))
                if hi < lo:
                    raise argparse.ArgumentTypeError(
                        f"the range {part!r} is empty (write LOW-HIGH)"
                    )
                if hi - lo + 1 > MAX_SEEDS:
                    raise argparse.ArgumentTypeError(
                        f"{part!r} is {hi - lo + 1:,} seeds; at most {MAX_SEEDS:,} per sweep"
                    )
                seeds.extend(range(lo, hi + 1))
            elif part:
                seeds.append(int(part))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"seeds must be integers like 0-9 or 0,2,4; got {text!r}"
        ) from None
    if not seeds:
        raise argparse.ArgumentTypeError(f"no seeds in {text!r}")
    if min(seeds) < 0 or max(seeds) > MAX_SEED:
        raise argparse.ArgumentTypeError(f"seeds must lie in 0..{MAX_SEED}; got {text!r}")
    if len(seeds) > MAX_SEEDS:
        raise argparse.ArgumentTypeError(f"{len(seeds):,} seeds; at most {MAX_SEEDS:,} per sweep")
    if len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"a seed is given twice in {text!r}")
    return seeds


def _checked(convert: Any, ok: Any, what: str) -> Any:
    """An argparse type: ``convert(text)`` that must pass ``ok``, else "must be <what>"."""

    def parse(text: str) -> Any:
        try:
            value = convert(text)
        except ValueError:
            value = None
        if value is None or not ok(value):
            raise argparse.ArgumentTypeError(f"must be {what}; got {text!r}")
        return value

    return parse


_positive_int = _checked(int, lambda v: v >= 1, "a positive integer")
_nonnegative_int = _checked(int, lambda v: v >= 0, "an integer >= 0")
_nonnegative_float = _checked(float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")
_finite_float = _checked(float, math.isfinite, "a finite number")
_positive_float = _checked(float, lambda v: math.isfinite(v) and v > 0, "a positive number")


class _Parser(argparse.ArgumentParser):
    """Bad values are one line on stderr and exit status 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message}\n")


def _writable(folder: Path, what: str) -> str | None:
    """None if ``folder`` can be created and written, else the one-line reason."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        return f"{what} {folder} is not writable ({exc.strerror or exc}); choose another folder"
    return None


def _variants(names: list[str] | None) -> list[str]:
    try:
        out = [variant(n).name for n in names] if names else list(VARIANTS)
    except ValueError as exc:
        print(f"python -m rl.experiments: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    if len(set(out)) != len(out):
        twice = sorted({n for n in out if out.count(n) > 1})
        print(f"python -m rl.experiments: error: --variants names {twice} twice", file=sys.stderr)
        raise SystemExit(2)
    return out


def _one(
    cfg: RunConfig, stop: StopRule, paths: RunPaths, checkpoint_seconds: float,
    allow_mixed: bool = False,
) -> int:  # fmt: skip
    """A worker's job: one run to completion; returns its episode count."""
    logging.basicConfig(level=logging.WARNING)
    records = run(
        cfg, stop, paths, checkpoint_seconds=checkpoint_seconds, flush_denormal=True,
        allow_mixed=allow_mixed,
    )  # fmt: skip
    return len(records)


def _population(
    cfgs: list[RunConfig],
    stop: StopRule,
    paths: list[RunPaths],
    members: int,
    checkpoint_seconds: float,
    allow_mixed: bool = False,
) -> list[str]:
    """A worker's job: a population through its queue of runs; returns one line per run
    that could not start (the others are not affected)."""
    from .population import run_population

    logging.basicConfig(level=logging.WARNING)
    _, failed = run_population(
        cfgs, stop, paths, members=members, checkpoint_seconds=checkpoint_seconds,
        flush_denormal=True, allow_mixed=allow_mixed,
    )  # fmt: skip
    return [f"{cfgs[i].variant} seed {cfgs[i].seed}: {why}" for i, why in sorted(failed.items())]


def _jobs(
    todo: list[tuple[RunConfig, RunPaths]], stop: StopRule, workers: int, members: int,
    checkpoint_seconds: float, allow_mixed: bool = False,
) -> list[tuple[Any, tuple, list[str]]]:  # fmt: skip
    """The sweep's jobs: (function, arguments, labels of its runs). A single-trainer run
    is a job of its own; population runs of one learner config and dtype are dealt round
    the ``workers`` populations in the sweep's (seed-major) order: as few populations as
    ``members`` allows, but no fewer than the group's share of the workers (so a sweep's
    last few runs do not leave cores idle)."""
    jobs: list[tuple[Any, tuple, list[str]]] = []
    groups: dict[tuple, list[tuple[RunConfig, RunPaths]]] = {}
    for cfg, paths in todo:
        if cfg.trainer == "population":
            groups.setdefault((cfg.td3, cfg.dtype), []).append((cfg, paths))
        else:
            one = (cfg, stop, paths, checkpoint_seconds, allow_mixed)
            jobs.append((_one, one, [_label(cfg)]))
    share = max(1, workers // max(1, len(groups)))
    for group in groups.values():
        n = min(len(group), workers, max(share, math.ceil(len(group) / members)))
        for w in range(n):
            part = group[w::n]
            cfgs, where = [c for c, _ in part], [p for _, p in part]
            args = (cfgs, stop, where, members, checkpoint_seconds, allow_mixed)
            jobs.append((_population, args, [_label(c) for c in cfgs]))
    return jobs


def _call(fn: Any, *args: Any) -> Any:
    """``fn(*args)``: one job function for :func:`rl.processes.run_all`."""
    return fn(*args)


def _label(cfg: RunConfig) -> str:
    return f"{cfg.variant} seed {cfg.seed}"


def sweep(
    configs: list[RunConfig],
    stop: StopRule,
    results: Path,
    checkpoints: Path,
    workers: int,
    ray_address: str | None = None,
    checkpoint_seconds: float = 60.0,
    progress: bool = True,
    members: int = 8,
    allow_mixed: bool = False,
) -> list[str]:
    """Run every config under ``stop`` (finished ones are skipped, others resumed): a
    single-trainer run in a fresh process (:mod:`rl.processes`) or a Ray task of its own,
    population runs (``trainer="population"``) ``members`` at a time in one process or
    task per population. Returns one line per run that failed (empty when all finished);
    the other runs are not affected by a failure."""
    from tqdm import tqdm

    jobs = [(cfg, RunPaths.of(cfg, results, checkpoints)) for cfg in configs]

    def episodes(paths: RunPaths) -> list[float]:
        try:
            return [r["reward"] for r in read_records(paths.records)[1]]
        except RecordsError:  # damaged: its run reports it (and moves the file aside)
            return []

    def finished(cfg: RunConfig, paths: RunPaths) -> bool:
        try:
            header, records = read_records(paths.records)
        except RecordsError:
            return False
        same = header is not None and header.get("config_hash") == cfg.config_hash()
        return same and stop.done([r["reward"] for r in records])  # else its run says why

    todo = [(c, p) for c, p in jobs if not finished(c, p)]
    target = stop.max_episodes if stop.until_threshold else stop.min_episodes

    def count() -> int:
        total = 0
        for _, p in jobs:
            eps = episodes(p)
            total += target if stop.done(eps) else min(len(eps), target)
        return total

    # episodes recorded before this start are the bar's initial value, not progress: the
    # rate and the ETA count this start's episodes only (averaged over the whole start)
    desc = f"{len(jobs) - len(todo)}/{len(jobs)} runs done"
    bar: Any
    if progress and not sys.stderr.isatty():  # a log file or a pipe: lines, not redraws
        bar = _LineProgress(len(jobs) * target, count(), desc)
    else:
        bar = tqdm(
            total=len(jobs) * target,
            initial=count(),
            desc=desc,
            unit="ep",
            disable=not progress,
            dynamic_ncols=True,
            smoothing=0,
        )
    if not todo:
        bar.close()
        return []
    work = _jobs(todo, stop, workers, members, checkpoint_seconds, allow_mixed)
    failures: list[str] = []

    def runs_done() -> int:
        return sum(finished(c, p) for c, p in jobs)

    try:
        if ray_address is not None:
            futures = _submit_ray(work, ray_address)
            while True:
                ready = _ray_finished(futures)
                _progress(bar, count(), runs_done(), len(jobs))
                if ready == len(futures):
                    break
                time.sleep(2.0)
            failures = _ray_failures(futures, work)
        else:

            def on_poll(_: int) -> None:
                _progress(bar, count(), runs_done(), len(jobs))

            calls = [(fn, *args) for fn, args, _ in work]
            for o in run_all(_call, calls, workers, on_poll=on_poll):
                failures += _failures(work[o.index], o.error, o.value)
    finally:
        bar.close()
    return failures


def _failures(job: tuple[Any, tuple, list[str]], error: str | None, value: Any) -> list[str]:
    """A job's failed runs, one line each: all of its runs if the job itself failed."""
    fn, _, labels = job
    if error is not None:
        return [f"{label}: {error}" for label in labels]
    return list(value) if fn is _population else []


class _LineProgress:
    """Progress as an occasional line on stderr (where it is not a terminal, a redrawn bar
    fills a log with control characters): at the start, every ``every`` seconds, when a
    run finishes, and at the end."""

    def __init__(self, total: int, n: int, desc: str, every: float = 30.0) -> None:
        self.total, self.n, self.desc, self.every = total, n, desc, every
        self._start = self._last = time.monotonic()
        self._said = ""
        self.refresh(force=True)

    def set_description(self, desc: str) -> None:
        self.desc = desc

    def refresh(self, force: bool = False) -> None:
        now = time.monotonic()
        line = f"{self.desc}, {self.n}/{self.total} episodes"
        if (
            force
            or line.split(",")[0] != self._said.split(",")[0]
            or now - self._last >= self.every
        ):
            print(f"{line}, {now - self._start:.0f} s", file=sys.stderr, flush=True)
            self._said, self._last = line, now

    def close(self) -> None:
        self.refresh(force=True)


def _progress(bar, episodes: int, done_runs: int, total: int) -> None:  # type: ignore[no-untyped-def]
    bar.n = episodes
    bar.set_description(f"{done_runs}/{total} runs done")
    bar.refresh()


def _submit_ray(work, address):  # type: ignore[no-untyped-def]
    try:
        import ray
    except ImportError:
        raise SystemExit(
            "error: --ray needs Ray: pip install -e '.[ray]' (or pip install ray)."
        ) from None
    if not ray.is_initialized():
        if address == "local":  # a throwaway instance on this machine
            ray.init(include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    remote = {fn: ray.remote(num_cpus=1)(fn) for fn in {job[0] for job in work}}
    return [remote[fn].remote(*args) for fn, args, _ in work]  # one run or one population


def _ray_finished(futures) -> int:  # type: ignore[no-untyped-def]
    import ray

    ready, _ = ray.wait(futures, num_returns=len(futures), timeout=0)
    return len(ready)


def _ray_failures(futures, work) -> list[str]:  # type: ignore[no-untyped-def]
    import ray

    failures = []
    for future, job in zip(futures, work, strict=True):
        try:
            value = ray.get(future)
        except Exception as exc:  # a failed run fails itself, not the sweep
            cause = getattr(exc, "cause", None) or exc
            text = f"{type(cause).__name__}: {cause}".replace("\n", " ")
            failures += _failures(job, text[:500], None)
        else:
            failures += _failures(job, None, value)
    return failures


def _started_dtype(cfg: RunConfig, args: argparse.Namespace) -> str | None:
    """The precision a run already recorded under ``--out`` started with: without
    ``--dtype`` a run resumes in its own precision, whatever this CPU would choose."""
    try:
        header, _ = read_records(RunPaths.of(cfg, args.out, args.out / "checkpoints").records)
    except (RecordsError, OSError):
        return None
    recorded = (header or {}).get("config")
    if not recorded:
        return None
    dtype = recorded.get("dtype", "float32")  # the default is not written (nor hashed)
    return dtype if dtype in RunConfig.DTYPES else None


def _configs(args: argparse.Namespace) -> list[RunConfig]:
    names = _variants(args.variants)
    seeds = args.seeds
    td3 = TD3Config(
        bootstrap_terminal=args.bootstrap_terminal,
        absolute_target_noise=args.absolute_target_noise,
    )
    base = RunConfig(
        robot_model=args.robot_model, max_episode_steps=args.max_episode_steps or 1000,
        index_k=args.index_k, td3=td3,
        cpo=CPOSettings(
            preset=args.cpo_preset, obs_normalize=args.cpo_obs_normalize,
            episode_constraint=args.cpo_episode_constraint, batch_steps=args.cpo_batch_steps,
        ),
    )  # fmt: skip
    from dataclasses import replace

    def one(name: str, seed: int) -> RunConfig:
        if args.trainer == "single" or variant(name).algo == "cpo":  # CPO: one per process
            return replace(base, variant=name, seed=seed)
        cfg = replace(base, variant=name, seed=seed, trainer="population")
        return replace(cfg, dtype=args.dtype or _started_dtype(cfg, args) or default_dtype(name))

    from .fused import default_dtype

    # seed-major order: a partial sweep already holds every variant on its first seeds
    return [one(n, s) for s in seeds for n in names]


def build_parser() -> argparse.ArgumentParser:
    """The command line (every option with its help)."""
    parser = _Parser(
        prog="python -m rl.experiments",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "examples:\n"
            "  python -m rl.experiments safety --quick          # about a minute\n"
            "  python -m rl.experiments safety --seeds 0-9      # Table I's runs\n"
            "  python -m rl.experiments efficiency --seeds 0-2 --cap 100\n"
            "  python -m rl.experiments table --cap 100 --efficiency-seeds 0-2\n"
            "  python -m rl.experiments plot"
        ),
    )
    sub = parser.add_subparsers(dest="command", required=True)
    common = _Parser(add_help=False)
    common.add_argument(
        "--out",
        type=Path,
        default=Path("results"),
        help="results directory: records under OUT/records, tables and plots in OUT "
        "(default: results)",
    )
    runs = _Parser(add_help=False)
    runs.add_argument(
        "--variants",
        nargs="+",
        metavar="NAME",
        help=f"variants to run (default: all nine; compare: its baselines and SSA+RL): "
        f"{', '.join(VARIANTS)}, {', '.join(BASELINES)}",
    )
    runs.add_argument(
        "--seeds",
        type=parse_seeds,
        default=list(range(10)),
        help="seeds, e.g. 0-9 or 0,2,4 (default: 0-9)",
    )
    runs.add_argument(
        "--workers",
        type=_positive_int,
        default=os.cpu_count() or 1,
        help="parallel local runs, one process each (default: one per core)",
    )
    runs.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=None,
        help="run on a Ray cluster at ADDRESS ('local' starts one here) instead of local "
        "processes; the results and checkpoint directories must be shared with the workers",
    )
    runs.add_argument(
        "--checkpoints",
        type=Path,
        default=None,
        help="checkpoint directory, not committed (default: OUT/checkpoints, so that two "
        "--out folders never share one; a checkpoint is bound to its records file)",
    )
    runs.add_argument(
        "--checkpoint-seconds",
        type=_nonnegative_float,
        default=60.0,
        help="checkpoint a run at most this often, at episode ends (default: 60)",
    )
    runs.add_argument(
        "--robot-model",
        choices=("one_step", "continuous"),
        default="one_step",
        help="the filter's robot model: the authors' one-step model (default) or the "
        "continuous double integrator",
    )
    runs.add_argument(
        "--index-k",
        type=_positive_float,
        default=1.0,
        help="the distance index's gain k behind the phi-based filters (default: the "
        "paper's 1); runs with another k get their own records folder and table row",
    )
    runs.add_argument(
        "--max-episode-steps",
        type=_positive_int,
        default=None,
        help=f"the environment's time limit (default: the paper's 1000; {QUICK_STEPS} with "
        "--quick)",
    )
    runs.add_argument(
        "--quick",
        action="store_true",
        help=f"a smoke test: variants {', '.join(QUICK_VARIANTS)}, seeds 0-1, "
        f"{QUICK_EPISODES} episodes of at most {QUICK_STEPS} steps, into OUT/quick; about "
        "a minute on 2 cores",
    )
    runs.add_argument(
        "--bootstrap-terminal",
        action="store_true",
        help="ablation: the TD target bootstraps through collisions and the goal, as the "
        "authors' code does (own records folder and table row)",
    )
    runs.add_argument(
        "--absolute-target-noise",
        action="store_true",
        help="ablation: target smoothing noise 0.2 in the environment's units, as the "
        "authors' code has it (own records folder and table row)",
    )
    runs.add_argument(
        "--trainer",
        choices=("population", "single"),
        default="population",
        help="population (default): TD3 runs train --members at a time in one process, "
        "their networks stacked (rl.population); single: one run per process, the "
        "reference trainer (the committed records of results/records used it). CPO "
        "always trains one run per process. The two give different numbers: a run is "
        "resumed by the trainer it started with",
    )
    runs.add_argument(
        "--members",
        type=_positive_int,
        default=8,
        help="runs per population (default: 8; --workers populations run at once)",
    )
    runs.add_argument(
        "--dtype",
        choices=("portable", "float32", "bfloat16"),
        default=None,
        help="the population's precision (default: rl.fused.default_dtype, the faster for "
        "this CPU: bfloat16, the hidden layers' matmuls in bfloat16, where the CPU "
        "multiplies bfloat16 natively (AVX-512 or AMX), portable elsewhere). portable: "
        "float32 in the toolkit's own kernels, whose records are the same bit for bit on "
        "every x86-64 CPU (rl.portable); float32: torch's kernels (the bits depend on the "
        "CPU); a run resumes with the precision it started with",
    )
    runs.add_argument(
        "--pin",
        metavar="COMMIT",
        default=None,
        help="run the sweep with the code of COMMIT (e.g. HEAD): a git worktree of it under "
        ".snapshots/, so that editing the checkout cannot change a running sweep; resume "
        "it with the same --pin (a run refuses other sources)",
    )
    runs.add_argument(
        "--cpo-preset",
        choices=("ours", "omnisafe"),
        default="ours",
        help="CPO's constants: ours (default) or the reference library's where they differ "
        "(initial std 1, standardised cost advantages, GAE lambda 0.95, 15 CG iterations; "
        "see rl.config.CPOSettings); own records folder and table row",
    )
    runs.add_argument(
        "--cpo-episode-constraint",
        action="store_true",
        help="CPO's constraint in per-episode units against its per-step surrogate, as the "
        "reference library computes it (default: per step); own records folder and row",
    )
    runs.add_argument(
        "--cpo-obs-normalize",
        action="store_true",
        help="CPO standardises its observations by their running statistics, as the "
        "reference library does by default (with --cpo-preset omnisafe: its defaults, as "
        "near as this project comes); own records folder and table row",
    )
    runs.add_argument(
        "--cpo-batch-steps",
        type=_nonnegative_int,
        default=0,
        metavar="N",
        help="CPO updates once its batch of whole episodes has N environment steps, as the "
        "reference library counts its batch (steps_per_epoch, 20000 by default) instead of "
        "every 5 episodes (default 0: every 5 episodes); own records folder and table row",
    )
    runs.add_argument(
        "--allow-mixed",
        action="store_true",
        help="resume runs that other sources started (refused by default); such a run is "
        "marked mixed (RECORDS.mixed) and left out of the tables unless table "
        "--include-mixed",
    )
    runs.add_argument("--no-progress", action="store_true", help="no progress bar")
    p_safety = sub.add_parser(
        "safety", parents=[common, runs], help="Table I: train every run for 50 episodes"
    )
    p_safety.add_argument(
        "--episodes",
        type=_positive_int,
        default=50,
        help="episodes per run (default: the paper's 50)",
    )
    p_eff = sub.add_parser(
        "efficiency",
        parents=[common, runs],
        help="Table II: train until the last-20 mean reward reaches 1900, at most --cap",
    )
    p_eff.add_argument(
        "--cap", type=_positive_int, default=1000, help="episode cap (default: 1000)"
    )
    p_cmp = sub.add_parser(
        "compare",
        parents=[common, runs],
        help="Table III: CPO and the filter baselines (shield, linear CBF, CBF with phi) "
        "next to SSA+RL, 50 episodes each",
    )
    p_cmp.add_argument(
        "--episodes", type=_positive_int, default=50, help="episodes per run (default: 50)"
    )
    p_eff.add_argument("--threshold", type=_finite_float, default=1900.0, help="(default: 1900)")
    p_table = sub.add_parser(
        "table", parents=[common], help="Tables I, II (and III) from the records"
    )
    p_table.add_argument(
        "--cap",
        type=_positive_int,
        default=1000,
        help="the efficiency cap the runs used (default: 1000)",
    )
    p_table.add_argument(
        "--safety-episodes", type=_positive_int, default=50, help="episodes per run in Table I"
    )
    p_table.add_argument(
        "--efficiency-seeds", type=parse_seeds, default=None, metavar="SEEDS",
        help="the seeds that ran the efficiency protocol, e.g. 0-2: Table II counts only "
        "these (default: every seed; a run neither capped nor at the threshold is left out "
        "as unfinished, so give the seeds to keep the runs that have not reached it yet "
        "from leaving only the fast ones in)",
    )  # fmt: skip
    p_table.add_argument(
        "--efficiency-out", type=Path, default=None, metavar="DIR",
        help="Table II's runs are under DIR/records, a sweep of their own (default: OUT's, "
        "Table I's runs continued by `efficiency`)",
    )  # fmt: skip
    p_table.add_argument(
        "--include-mixed",
        action="store_true",
        help="keep runs resumed by other sources than their start's (see --allow-mixed)",
    )
    sub.add_parser("plot", parents=[common], help="training curves like the paper's Fig. 4")
    p_status = sub.add_parser(
        "status",
        parents=[common],
        help="where a sweep stands: runs per row, finished for Tables I and II, being "
        "written now, episodes and steps, commits and machines (reads the records only)",
    )
    p_status.add_argument(
        "--episodes", type=_positive_int, default=50, help="Table I's episodes (default: 50)"
    )
    p_status.add_argument(
        "--cap", type=_positive_int, default=300, help="Table II's cap (default: 300)"
    )
    p_rep = sub.add_parser(
        "reproduce",
        help="re-run the first episodes of recorded runs with the code that wrote them "
        "(a snapshot of their commit) and say whether every number matches bit for bit",
    )
    p_rep.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="records files")
    p_rep.add_argument(
        "--episodes", type=_positive_int, default=3, help="episodes to re-run (default: 3)"
    )
    return parser


def main(argv: list[str] | None = None) -> None:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    if getattr(args, "pin", None):
        raise SystemExit(_pinned(parser, args, argv))
    if args.command == "reproduce":
        raise SystemExit(_reproduce(args))
    try:
        _main(parser, args)
    except RecordsError as exc:  # a damaged records file met while writing the tables
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        raise SystemExit(1) from None


def _pinned(parser: argparse.ArgumentParser, args: argparse.Namespace, argv: list[str]) -> int:
    """Re-run this command, without --pin, in a snapshot of the pinned commit."""
    import subprocess

    from .provenance import ProvenanceError, snapshot

    try:
        where = snapshot(args.pin)
    except ProvenanceError as exc:
        parser.error(str(exc))
    rest, skip = [], False
    for token in argv:
        if skip:
            skip = False
        elif token == "--pin":
            skip = True
        elif not token.startswith("--pin="):
            rest.append(token)
    rest += ["--out", str(args.out.resolve())]  # the last one wins: paths from here
    if args.checkpoints is not None:
        rest += ["--checkpoints", str(args.checkpoints.resolve())]
    print(f"pinned: running the code of {where.name[:12]} from {where}", file=sys.stderr)
    if getattr(args, "dtype", None) == "bfloat16":
        _warn_slow_bfloat16(where)
    env = {**os.environ, "PYTHONPATH": str(where)}
    cmd = [sys.executable, "-m", "rl.experiments", *rest]
    return subprocess.run(cmd, cwd=where, env=env, check=False).returncode


def _warn_bfloat16_here() -> None:
    """Say so where bfloat16 populations are slower than float32's (no oneDNN bfloat16)."""
    from .fused import native_bf16

    if not native_bf16():
        print(
            "warning: this CPU has no oneDNN bfloat16 (no AVX-512 or AMX), so bfloat16 "
            "populations run slower than float32 ones here (benchmarks/train_speed.py on an "
            "AVX2 CPU: 0.72x the single trainer against float32's 1.05x); --dtype float32 "
            "is faster (its runs are other runs, with their own hashes).",
            file=sys.stderr,
        )


def _warn_slow_bfloat16(code: Path) -> None:
    """Say so where pinned code older than :func:`rl.fused.bmm16` would run its bfloat16
    matmuls in torch's own kernel, on a CPU where torch has no oneDNN bfloat16."""
    from .fused import native_bf16

    fused = code / "rl" / "fused.py"
    if native_bf16() or not fused.exists() or "def bmm16" in fused.read_text():
        return
    print(
        f"warning: the pinned code ({code.name[:12]}) multiplies bfloat16 matrices with "
        "torch's own kernel, and this CPU has no oneDNN bfloat16 (no AVX-512 or AMX): about "
        "40x slower than float32's, so its bfloat16 populations crawl here. Run it on a CPU "
        "with AVX-512 or AMX, or pin a commit that has rl.fused.bmm16 (other bits than "
        "this pin's).",
        file=sys.stderr,
    )


def _reproduce(args: argparse.Namespace) -> int:
    from .provenance import ProvenanceError, reproduce

    status = 0
    for path in args.runs:
        try:
            outcome = reproduce(path, args.episodes)
        except (ProvenanceError, RecordsError, OSError) as exc:
            print(f"{path}: cannot reproduce: {exc}", file=sys.stderr)
            status = 1
            continue
        print(outcome.report())
        status |= 0 if outcome.exact else 1
    return status


def _main(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:

    if args.command == "compare" and not args.variants:
        args.variants = [*BASELINES, "SSA+RL"]
    if args.command in ("safety", "efficiency", "compare"):
        if args.quick:
            args.variants = args.variants or list(QUICK_VARIANTS)
            args.seeds = [0, 1]
            args.max_episode_steps = args.max_episode_steps or QUICK_STEPS
            args.out = args.out / "quick"
            if args.checkpoints is not None:
                args.checkpoints = args.checkpoints / "quick"
        if args.checkpoints is None:
            args.checkpoints = args.out / "checkpoints"
        for folder, what in ((args.out / "records", "--out"), (args.checkpoints, "--checkpoints")):
            problem = _writable(folder, what)
            if problem:
                parser.error(problem)
        if args.command in ("safety", "compare"):
            stop = StopRule(min_episodes=QUICK_EPISODES if args.quick else args.episodes)
        else:
            stop = StopRule(
                min_episodes=QUICK_EPISODES if args.quick else 50,
                until_threshold=True,
                threshold=args.threshold,
                max_episodes=5 if args.quick else args.cap,
            )
        configs = _configs(args)  # bad values stop here, before anything else is said
        if any(c.dtype == "bfloat16" for c in configs):
            _warn_bfloat16_here()
        failures = sweep(
            configs,
            stop,
            args.out,
            args.checkpoints,
            workers=args.workers,
            ray_address=args.ray,
            checkpoint_seconds=args.checkpoint_seconds,
            progress=not args.no_progress,
            members=args.members,
            allow_mixed=args.allow_mixed,
        )
        from .tables import write_tables

        print(
            write_tables(
                args.out,
                cap=stop.max_episodes if args.command == "efficiency" else 1000,
                safety_episodes=stop.min_episodes,
                efficiency=args.command == "efficiency",
            )
        )
        if failures:
            print(
                f"{len(failures)} run(s) failed (the tables hold what finished):", file=sys.stderr
            )
            for line in failures:
                print(f"  {line}", file=sys.stderr)
            raise SystemExit(1)
    elif args.command == "table":
        from .tables import write_tables

        print(
            write_tables(
                args.out,
                cap=args.cap,
                safety_episodes=args.safety_episodes,
                efficiency_seeds=args.efficiency_seeds,
                include_mixed=args.include_mixed,
                efficiency_out=args.efficiency_out,
            )  # fmt: skip
        )
    elif args.command == "status":
        from .status import status

        print(status(args.out, args.episodes, args.cap), end="")
    elif args.command == "plot":
        from .tables import plot_curves

        for path in plot_curves(args.out):
            print(f"wrote {path}")


if __name__ == "__main__":
    main(sys.argv[1:])
