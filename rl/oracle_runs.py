"""The oracle on a recorded training run: replay the run, and at each of its collisions
and first states without a safe control, ask :func:`rl.oracle.search` whether any
controller could have done better.

A run is replayed with this checkout's code from its config (its trainer and precision,
a population run as a population of one, which gives a portable member the same numbers
as among others), and every replayed episode is checked against its record, bit for bit
(``wall_time`` and fields added to records later aside): a run that does not replay here
(another CPU kind's bfloat16, say) is refused at its first differing episode, so the
queries are always about the episodes the record describes. Copies of the environment
are kept only in the episodes whose record has a collision or a step without a safe
control, and taking them changes no number of the run.

``python -m rl.oracle --records RUN.jsonl...`` prints each run's report (as for the
reference policy) and the share of its steps spent in the strips no obstacle enters.
"""

from __future__ import annotations

import copy
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .oracle import HORIZONS, Report, Snapshot, in_strips, query


class ReplayError(RuntimeError):
    """The run cannot be replayed here, or its replay differs from its record."""


def _interesting(rec: dict[str, Any]) -> bool:
    """Whether an episode's record says it collided or had a step without a safe control."""
    infeasible = rec.get("one_step_infeasible_steps", rec.get("infeasible_steps", 0))
    return rec["outcome"] == "collision" or infeasible > 0


def query_run(
    records: Path,
    episodes: int | None = None,
    filt: Any = None,
    lookahead: int = 100,
    forbid_strips: bool = False,
    samples: int = 40,
    progress: Callable[[str], None] | None = None,
) -> Report:
    """Replay the first ``episodes`` episodes (default: all) of the run in ``records`` and
    query the oracle at each collision and each episode's first state where the run's
    one-step filter (a predictive filter's own) had no safe control. ``filt`` is the
    search's filter: by default the run's own one-step filter; a run without a filter
    needs one (its collisions are queried, not its feasibility)."""
    import torch

    from .config import RunConfig
    from .records import read_records
    from .variants import variant

    header, recorded = read_records(records)
    if header is None:
        raise ReplayError(f"{records} has no header: nothing to replay.")
    n = len(recorded) if episodes is None else episodes
    if not 1 <= n <= len(recorded):
        have = len(recorded)
        raise ReplayError(f"{records} holds {have} episodes; ask for 1 to {have}.")
    cfg = RunConfig.from_dict(header["config"])
    if variant(cfg.variant).algo != "td3":
        raise ReplayError(f"{records}: CPO runs are not replayed by the oracle (TD3 runs only).")
    threads = torch.get_num_threads()
    flushing = bool(np.float64(5e-324) * np.float64(1.0) == 0.0)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as the sweep's workers run
    try:
        return _replay(records, header, recorded, n, cfg, filt, lookahead, forbid_strips,
                       samples, progress)  # fmt: skip
    finally:  # the process's own floating-point mode and threads back
        torch.set_flush_denormal(flushing)
        torch.set_num_threads(threads)


def _replay(
    records: Path,
    header: dict[str, Any],
    recorded: list[dict[str, Any]],
    n: int,
    cfg: Any,
    filt: Any,
    lookahead: int,
    forbid_strips: bool,
    samples: int,
    progress: Callable[[str], None] | None,
) -> Report:
    from .population import Population
    from .records import same_episode
    from .runner import Trainer

    population = getattr(cfg, "trainer", "single") == "population"
    trainer = Trainer(cfg)
    pop = None
    if population:
        trainer.own_torch_stream()
        pop = Population([trainer], cfg.dtype)
    env = trainer.env
    own = getattr(env, "filter", None)
    search_filter = filt if filt is not None else getattr(own, "one_step", own)
    if search_filter is None:
        raise ReplayError(
            f"{records}: the run ({cfg.variant}) has no filter; name one for the search "
            "(--filter ssa, say)."
        )
    base = env.unwrapped
    report = Report()
    state: dict[str, Any] = {"past": deque(maxlen=max(HORIZONS) + 1), "strips": 0, "steps": 0}
    reset, step = env.reset, env.step

    def hooked_reset(**kwargs: Any) -> Any:
        obs, info = reset(**kwargs)
        state.update(info=dict(info), infeasible=False)
        state["past"].clear()
        return obs, info

    def hooked_step(action: Any) -> Any:
        watch = _interesting(recorded[trainer.episode])
        if watch:
            state["past"].append(Snapshot(copy.deepcopy(base), state["info"]))
        out = step(action)
        info = out[4]
        state["info"] = dict(info)
        state["steps"] += 1
        state["strips"] += in_strips(info["robot_state"], base.cfg)
        if not watch:
            return out
        ask = (lookahead, forbid_strips, samples, cfg.seed)
        if info.get("one_step_status") == "infeasible" and not state["infeasible"]:
            state["infeasible"] = True  # past[-1]: the state it had no safe control at
            report.infeasible_episodes += 1
            query(report, state["past"], search_filter, "infeasible", *ask)
        if info["collision"]:
            report.collisions += 1
            query(report, state["past"], search_filter, "collision", *ask)
        return out

    env.reset, env.step = hooked_reset, hooked_step
    for i in range(n):
        if pop is None:
            got = trainer.run_episode()
        else:
            trainer.begin_episode()
            while not pop.step():
                pass
            got = trainer.end_episode()
        if not same_episode(recorded[i], got):
            raise ReplayError(
                f"{records}: episode {i} replays differently here than recorded (its "
                f"machine: {header.get('machine', {}).get('cpu', '?')}, precision "
                f"{cfg.dtype}); the oracle queries only runs that replay bit for bit."
            )
        report.episodes += 1
        if progress is not None and _interesting(recorded[i]):
            progress(
                f"{records.name} episode {i}: {report.collisions} collisions, "
                f"{report.infeasible_episodes} episodes without a safe control so far"
            )
    report.strips_share = state["strips"] / max(state["steps"], 1)
    return report
