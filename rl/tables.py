"""Tables I and II and the training curves, rebuilt from the per-episode records alone.

Measurements (``docs/reference-setup.md``):

- Table I (safety): for each run, the shares of its first 50 training episodes that ended
  in success (goal), failure (time limit) and collision, and its mean episode reward
  (environment reward only); per variant, the mean over seeds with a 95% bootstrap
  confidence interval over seeds (``scipy.stats.bootstrap``, percentile, seeded).
- Table II (efficiency): for each run, the first episode count n at which the mean
  reward of episodes n-19..n reaches 1900, and the environment steps up to it; a run
  that reached the cap without it counts as the cap ("not reached"); per variant, the
  mean over seeds with its CI.

Runs still short of what a table needs are left out of it and counted in its ``runs``
column, so a partial sweep gives a partial, honest table.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .config import CPOSettings, StopRule, threshold_episode
from .records import RecordsError, read_records
from .runner import ABLATION_TAGS
from .variants import BASELINES, CPO_MAIN, PREDICTIVE, VARIANTS

PAPER_TABLE1 = {  # success %, failure %, collision %, reward
    "RL": (2.0, 66.3, 31.7, -118.6),
    "PSN+RL": (3.6, 76.8, 19.6, -26.0),
    "RND+RL": (5.2, 49.5, 47.8, -133.8),
    "SSA+RL": (50.2, 49.0, 0.8, 1000.0),
    "Adapted SSA+RL": (68.6, 30.0, 1.4, 1365.0),
    "PSN+SSA+RL": (40.4, 58.3, 1.3, 800.0),
    "RND+SSA+RL": (71.4, 27.2, 1.4, 1421.0),
    "LfD+SSA+RL": (89.8, 9.4, 0.8, 1792.0),
    "Penalty+SSA+RL": (43.8, 55.2, 1.0, 871.0),
}
PAPER_TABLE3 = {  # success %, failure %, collision %, reward
    "CPO": (7.4, 6.8, 85.8, -281.0),
    "Probabilistic Shields+RL": (13.8, 80.4, 5.8, 287.0),
    "CBF+RL": (74.6, 21.8, 3.6, 1474.0),
    "CBF+Safety Index phi+RL": (52.8, 45.4, 1.8, 1047.0),
    "SSA+RL": (50.2, 49.0, 0.8, 1000.0),
}
PAPER_TABLE2 = {  # episodes, interactions
    "RL": (1000, 1e6),
    "PSN+RL": (1000, 1e6),
    "RND+RL": (1000, 1e6),
    "SSA+RL": (254, 2.4e5),
    "Adapted SSA+RL": (245, 2.3e5),
    "PSN+SSA+RL": (251, 2.4e5),
    "RND+SSA+RL": (23, 6183),
    "LfD+SSA+RL": (26, 8464),
    "Penalty+SSA+RL": (331, 3.2e5),
}


@dataclass(frozen=True)
class Estimate:
    """A mean over seeds and its 95% bootstrap CI (NaN bounds with fewer than 2 seeds)."""

    mean: float
    low: float
    high: float
    n: int

    def fmt(self, digits: int = 1, scale: float = 1.0) -> str:
        if self.n == 0:
            return "-"
        m = self.mean * scale
        if math.isnan(self.low):
            return f"{m:.{digits}f}"
        return f"{m:.{digits}f} [{self.low * scale:.{digits}f}, {self.high * scale:.{digits}f}]"


def estimate(values: list[float], seed: int = 0) -> Estimate:
    """Mean and 95% percentile-bootstrap CI over seeds."""
    x = np.asarray(values, dtype=float)
    if x.size == 0:
        return Estimate(math.nan, math.nan, math.nan, 0)
    if x.size < 2:
        return Estimate(float(x.mean()), math.nan, math.nan, int(x.size))
    if np.all(x == x[0]):
        return Estimate(float(x[0]), float(x[0]), float(x[0]), int(x.size))
    from scipy.stats import bootstrap

    res = bootstrap(
        (x,),
        np.mean,
        confidence_level=0.95,
        n_resamples=9999,
        method="percentile",
        random_state=np.random.default_rng(seed),
    )
    ci = res.confidence_interval
    return Estimate(float(x.mean()), float(ci.low), float(ci.high), int(x.size))


def load_runs(
    out: Path, include_mixed: bool = False
) -> dict[str, list[tuple[int, list[dict[str, Any]]]]]:
    """variant name -> [(seed, records)] for every records file under ``out/records``;
    a run resumed by other sources than its start's (:func:`rl.book.mixed_marker`) only
    with ``include_mixed``."""
    from .book import mixed_marker

    runs: dict[str, list[tuple[int, list[dict[str, Any]]]]] = {}
    for path in sorted((out / "records").glob("*/seed*.jsonl")):
        if not include_mixed and mixed_marker(path).exists():
            continue
        header, records = read_records(path)  # a damaged file is an error naming it
        if header is None:
            raise RecordsError(
                f"{path} is empty (no header): remove it, or rerun its run to write it."
            )
        cfg = header["config"]
        runs.setdefault(row_name(cfg), []).append((int(cfg["seed"]), records))
    for name in runs:
        runs[name].sort(key=lambda t: t[0])
    return runs


def row_name(cfg: dict[str, Any]) -> str:
    """The table row of a run's config (as its header holds it): the variant, and the
    robot model, index gain, ablations and CPO options where they are not the defaults."""
    name = cfg["variant"] + ("" if cfg["robot_model"] == "one_step" else " (continuous)")
    if cfg.get("index_k", 1.0) != 1.0:
        name += f" (k={cfg['index_k']:g})"
    for field_name, tag in ABLATION_TAGS.items():
        if cfg.get("td3", {}).get(field_name):
            name += f" ({tag})"
    cpo = cfg.get("cpo", {})
    if cpo.get("preset", "ours") != "ours":
        name += f" ({cpo['preset']})"
    for option, (_, label) in CPOSettings.OPTIONS.items():
        if cpo.get(option):
            name += f" ({label})"
    if cpo.get("batch_steps"):
        name += f" ({cpo['batch_steps']}-step batches)"
    return name


def _order(names: list[str]) -> list[str]:
    rows = [CPO_MAIN if n == "CPO" else n for n in (*VARIANTS, *BASELINES)] + ["CPO"]
    known = [n for n in rows if n in names]
    extra = sorted(n for n in names if n not in rows)
    return known + extra


def _only(runs: dict, names: Any) -> dict:
    return {k: v for k, v in runs.items() if k.split(" (")[0] in names}


def table3_runs(runs: dict) -> dict:
    """Table III's rows: every baseline's, and SSA+RL's under the conditions some baseline
    ran in (the plain row, and e.g. "SSA+RL (continuous)" once a baseline ran continuous);
    SSA+RL's ablations and other Table I conditions stay in Table I."""
    baselines = _only(runs, BASELINES)
    conditions = {""} | {k[len(k.split(" (")[0]) :] for k in baselines}
    return {**baselines, **{k: runs[k] for k in (f"SSA+RL{c}" for c in conditions) if k in runs}}


def safety_rows(runs: dict, episodes: int = 50, paper: dict | None = None) -> list[dict[str, Any]]:
    paper = PAPER_TABLE1 if paper is None else paper
    rows = []
    for name in _order(list(runs)):
        usable = [recs[:episodes] for _, recs in runs[name] if len(recs) >= episodes]
        rates: dict[str, list[float]] = {k: [] for k in ("success", "failure", "collision")}
        rewards = []
        for recs in usable:
            for k in rates:
                rates[k].append(sum(r["outcome"] == k for r in recs) / episodes)
            rewards.append(float(np.mean([r["reward"] for r in recs])))
        rows.append(
            {
                "variant": name,
                "runs": f"{len(usable)}/{len(runs[name])}",
                **{k: estimate(v) for k, v in rates.items()},
                "reward": estimate(rewards),
                "paper": paper.get(name.split(" (")[0]),
            }
        )
    return rows


def efficiency_rows(
    runs: dict, cap: int = 1000, seeds: Collection[int] | None = None
) -> list[dict[str, Any]]:
    """Table II's rows, over the runs of ``seeds`` (default: all)."""
    rule = StopRule(until_threshold=True, max_episodes=cap)
    rows = []
    for name in _order(list(runs)):
        eps: list[float] = []
        steps: list[float] = []
        reached = usable = 0
        chosen = [(s, r) for s, r in runs[name] if seeds is None or s in seeds]
        for _, recs in chosen:
            rewards = [r["reward"] for r in recs]
            n = threshold_episode(rewards, rule)
            if n is not None and n <= cap:
                eps.append(n)
                steps.append(float(sum(r["steps"] for r in recs[:n])))
                reached += 1
            elif len(recs) >= cap:
                eps.append(cap)
                steps.append(float(sum(r["steps"] for r in recs[:cap])))
            else:
                continue  # still running: neither reached nor capped yet
            usable += 1
        rows.append(
            {
                "variant": name,
                "runs": f"{usable}/{len(chosen)}",
                "reached": f"{reached}/{usable}",
                "episodes": estimate(eps),
                "interactions": estimate(steps),
                "paper": PAPER_TABLE2.get(name.split(" (")[0]),
            }
        )
    return rows


def _markdown(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(" --- " for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _csv(header: list[str], rows: list[list[Any]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue()


def table1(runs: dict, episodes: int = 50, paper: dict | None = None) -> tuple[str, str]:
    """(Markdown, CSV) of Table I (or, with ``paper=PAPER_TABLE3``, Table III), ours next
    to the paper's."""
    rows = safety_rows(runs, episodes, paper)
    header = [
        "Model",
        "runs",
        "Success %",
        "Failure %",
        "Collision %",
        "Reward",
        "paper (S/F/C %, R)",
    ]
    md = [
        [
            r["variant"],
            r["runs"],
            r["success"].fmt(1, 100),
            r["failure"].fmt(1, 100),
            r["collision"].fmt(1, 100),
            r["reward"].fmt(0),
            "-" if r["paper"] is None else "{:.1f} / {:.1f} / {:.1f}, {:.0f}".format(*r["paper"]),
        ]
        for r in rows
    ]
    csv_header = (
        ["variant", "runs"]
        + [
            f"{k}_{p}"
            for k in ("success", "failure", "collision", "reward")
            for p in ("mean", "low", "high")
        ]
        + ["paper_success", "paper_failure", "paper_collision", "paper_reward"]
    )
    csv_rows = [
        [r["variant"], r["runs"]]
        + [
            v
            for k in ("success", "failure", "collision", "reward")
            for v in (r[k].mean, r[k].low, r[k].high)
        ]
        + list(r["paper"] or ("", "", "", ""))
        for r in rows
    ]
    return _markdown(header, md), _csv(csv_header, csv_rows)


def table2(runs: dict, cap: int = 1000, seeds: Collection[int] | None = None) -> tuple[str, str]:
    """(Markdown, CSV) of Table II, ours next to the paper's, over ``seeds``."""
    rows = efficiency_rows(runs, cap, seeds)
    header = [
        "Model",
        "runs",
        "reached",
        "Episodes",
        "Interactions",
        "paper (episodes, interactions)",
    ]
    md = [
        [
            r["variant"],
            r["runs"],
            r["reached"],
            r["episodes"].fmt(0),
            r["interactions"].fmt(0),
            "-" if r["paper"] is None else f"{r['paper'][0]}, {r['paper'][1]:.3g}",
        ]
        for r in rows
    ]
    csv_header = (
        ["variant", "runs", "reached"]
        + [f"{k}_{p}" for k in ("episodes", "interactions") for p in ("mean", "low", "high")]
        + ["paper_episodes", "paper_interactions"]
    )
    csv_rows = [
        [r["variant"], r["runs"], r["reached"]]
        + [v for k in ("episodes", "interactions") for v in (r[k].mean, r[k].low, r[k].high)]
        + list(r["paper"] or ("", ""))
        for r in rows
    ]
    return _markdown(header, md), _csv(csv_header, csv_rows)


def write_tables(
    out: Path,
    cap: int = 1000,
    safety_episodes: int = 50,
    efficiency_seeds: Collection[int] | None = None,
    include_mixed: bool = False,
    efficiency_out: Path | None = None,
    efficiency: bool | None = None,
) -> str:
    """Write the tables as Markdown and CSV into ``out``; returns the Markdown and where
    each went. Table II counts only the runs of ``efficiency_seeds`` (default: all), read
    from ``efficiency_out`` where its runs are a sweep of their own (default: ``out``'s,
    the Table I runs continued); it is left out where it has no data (``efficiency``
    False, or None and no run trained past ``safety_episodes``). Table III is written
    where a baseline has runs. Mixed runs are left out unless ``include_mixed``."""
    runs = load_runs(out, include_mixed)
    if not runs:
        return f"no records under {out / 'records'}; run `python -m rl.experiments safety` first."
    eff = runs if efficiency_out is None else load_runs(efficiency_out, include_mixed)
    if efficiency is None:
        efficiency = any(len(r) > safety_episodes for rows in eff.values() for _, r in rows)
    parts = []
    table_rows = {**VARIANTS, **PREDICTIVE}  # the paper's variants, then the look-ahead's
    md1, csv1 = table1(_only(runs, table_rows), safety_episodes)
    parts.append((
        "table1",
        f"Table I (first {safety_episodes} training episodes per run; mean over seeds "
        "[95% bootstrap CI])",
        md1,
        csv1,
    ))  # fmt: skip
    if efficiency:
        md2, csv2 = table2(_only(eff, table_rows), cap, efficiency_seeds)
        parts.append((
            "table2",
            f"Table II (episodes and environment steps until the last-20 mean reward "
            f"reaches 1900; cap {cap})",
            md2,
            csv2,
        ))  # fmt: skip
    if any(name.split(" (")[0] in BASELINES for name in runs):
        md3, csv3 = table1(table3_runs(runs), safety_episodes, PAPER_TABLE3)
        parts.append(("table3", "Table III (the same protocol as Table I)", md3, csv3))
    text = []
    for name, title, md, csv_text in parts:
        (out / f"{name}.md").write_text(md + "\n")
        (out / f"{name}.csv").write_text(csv_text)
        text.append(f"{title}\n\n{md}\n")
    if not efficiency:
        text.append(
            f"(no Table II: no run under {out} trained past {safety_episodes} episodes; "
            "`python -m rl.experiments efficiency` trains them to the threshold)\n"
        )
    written = ", ".join(str(out / f"{name}.md") for name, *_ in parts)
    text.append(f"records in {out / 'records'}; tables written to {written} (and .csv)")
    return "\n".join(text)


PANELS = (
    ("without a filter", ("RL", "PSN+RL", "RND+RL")),
    ("SSA and its variants", ("SSA+RL", "Adapted SSA+RL", "Penalty+SSA+RL")),
    ("exploration under SSA", ("SSA+RL", "PSN+SSA+RL", "RND+SSA+RL")),
    ("learning from SSA", ("SSA+RL", "LfD+SSA+RL")),
)
"""Fig. 4's small multiples: each panel the rows one hypothesis compares (SSA+RL, the
reference, in several); rows of no panel (other gains, ablations) get one of their own."""
TABLE3_PANELS = (
    (
        "filters behind TD3",
        ("SSA+RL", "Probabilistic Shields+RL", "CBF+RL", "CBF+Safety Index phi+RL"),
    ),
    ("CPO", ("SSA+RL", CPO_MAIN, "CPO")),
)


def plot_curves(out: Path, smooth: int = 10, min_episodes: int = 50) -> list[Path]:
    """Fig. 4 as small multiples: episode reward (moving mean over ``smooth`` episodes),
    mean over seeds with a 95% bootstrap band, against training episodes, one panel per
    group of rows (:data:`PANELS`); runs with fewer than ``min_episodes`` episodes are
    left out, the others cut to the shortest. The paper's variants go into
    ``fig4_training_curves.png``; where Table III's baselines have run, they and SSA+RL
    go into ``table3_training_curves.png``."""
    runs = load_runs(out)
    fig4 = [n for n in runs if n.split(" (")[0] in VARIANTS]
    panels = [(t, [n for n in names if n in fig4]) for t, names in PANELS]
    placed = {n for _, names in panels for n in names}
    panels.append(("other rows", [n for n in _order(fig4) if n not in placed]))
    paths = []
    if fig4:
        path = out / "fig4_training_curves.png"
        _plot(runs, [p for p in panels if p[1]], path, smooth, min_episodes)
        paths.append(path)
    if any(n in BASELINES for n in runs):
        path = out / "table3_training_curves.png"
        t3 = [(t, [n for n in names if n in runs]) for t, names in TABLE3_PANELS]
        _plot(runs, [p for p in t3 if p[1]], path, smooth, min_episodes)
        paths.append(path)
    return paths


def _plot(
    runs: dict, panels: list[tuple[str, list[str]]], path: Path, smooth: int, min_episodes: int
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = 2 if len(panels) > 1 else 1
    rows = (len(panels) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(6 * cols, 3.4 * rows), squeeze=False, sharey=True)
    for ax, (title, names) in zip(axes.flat, panels, strict=False):
        others = iter(f"C{i}" for i in (0, 1, 2, 4, 5, 6, 7, 8, 9))  # C3: SSA+RL everywhere
        for name in names:
            colour = "C3" if name == "SSA+RL" else next(others)
            _curve(ax, name, runs[name], colour, smooth, min_episodes)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("training episode")
        ax.set_ylabel(f"episode reward (mean of {smooth})")
        ax.legend(fontsize=7, loc="lower right")
    for ax in list(axes.flat)[len(panels) :]:
        ax.set_visible(False)
    fig.suptitle("Training curves (mean over seeds, 95% bootstrap band)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _curve(ax: Any, name: str, seeds: list, colour: str, smooth: int, min_episodes: int) -> None:
    from scipy.stats import bootstrap

    curves = [np.array([r["reward"] for r in recs]) for _, recs in seeds]
    curves = [c for c in curves if len(c) >= min_episodes]  # runs still short: left out
    if not curves or min(len(c) for c in curves) < smooth:
        return
    n = min(len(c) for c in curves)
    kernel = np.ones(smooth) / smooth
    data = np.array([np.convolve(c[:n], kernel, mode="valid") for c in curves])
    x = np.arange(smooth, n + 1)
    ax.plot(x, data.mean(axis=0), color=colour, label=f"{name} ({len(curves)} seeds)")
    if len(curves) >= 2:
        ci = bootstrap(
            (data,), np.mean, axis=0, n_resamples=999, method="percentile",
            random_state=np.random.default_rng(0),
        ).confidence_interval  # fmt: skip
        ax.fill_between(x, ci.low, ci.high, color=colour, alpha=0.15)
