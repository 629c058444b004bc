"""Comparing filters: control-space pictures (the paper's Fig. 5) and seeded statistics."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from .render import Episode, figure_axes
from .wrappers import SafetyFilterWrapper

if TYPE_CHECKING:
    from matplotlib.figure import Figure

Policy = Callable[[NDArray[np.float64]], NDArray[np.float64]]
MARKERS = ("o", "s", "^", "D", "v", "P", "X")


def goal_seeking_policy(obs: NDArray[np.float64]) -> NDArray[np.float64]:
    """A fixed reference policy: hold x still, drive up at full speed (policy range 0.005)."""
    return np.clip([-0.2 * obs[2], 0.02 - obs[3]], -0.005, 0.005)


def clip_polygon(
    poly: NDArray[np.float64], a: NDArray[np.float64], b: float
) -> NDArray[np.float64]:
    """The part of convex polygon ``poly`` (V, 2) with ``a . u <= b`` (Sutherland-Hodgman)."""
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        fp, fq = a @ p - b, a @ q - b
        if fp <= 0:
            out.append(p)
        if (fp < 0 < fq) or (fq < 0 < fp):
            out.append(p + (q - p) * (fp / (fp - fq)))
    return np.array(out).reshape(-1, 2)


def safe_polygon(
    filt: Any, x: NDArray[np.float64], obstacles: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], Any]:
    """(control set U(x) as a polygon, safe set U(x) ∩ safety rows as a polygon, rows)."""
    c, _, _ = filt.constraints(x, obstacles)
    lo, hi = c.u_min, c.u_max
    box = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    control = box
    for a, b in zip(c.input_A, c.input_b, strict=True):
        control = clip_polygon(control, a, float(b))
    safe = control
    for a, b in zip(c.safety_A, c.safety_b, strict=True):
        safe = clip_polygon(safe, a, float(b))
    return control, safe, c


def plot_control_space(
    filters: Mapping[str, Any],
    x: NDArray[np.float64],
    obstacles: NDArray[np.float64],
    u_ref: NDArray[np.float64],
    title: str | None = None,
    ax: Any = None,
) -> Figure:
    """Fig. 5: the control set, each constrained obstacle's half-plane, the safe set (or
    "no safe control"), u_ref and each filter's u, for a 2-D control.

    The half-planes are those of the first filter in ``filters`` (SSA's: the obstacles
    with phi >= 0); every filter's u is marked. Where that filter finds no safe control,
    the rows of its conflict (:attr:`safefilter.FilterResult.conflict`: the fewest rows
    that alone admit no control) are drawn solid and red, and the box sides among them
    thick.
    """
    first = next(iter(filters.values()))
    x, obstacles, u_ref = (np.asarray(v, dtype=float) for v in (x, obstacles, u_ref))
    control, safe, c = safe_polygon(first, x, obstacles)
    plain = first if hasattr(first, "indices") else first.filter  # a compiled filter's own
    _, _, active = plain.constraints(x, obstacles)
    labels = [plain.rows.labels(len(obstacles))[j] for j in np.flatnonzero(active)]
    conflict = first(x, obstacles, u_ref).conflict
    members = set(conflict.members) if conflict is not None else set()
    fig, ax = figure_axes(ax, size=5.2)
    ax.fill(*control.T, color="0.92", ec="0.4", lw=1, label="control set U(x)")
    span = np.linspace(c.u_min[0] * 1.5, c.u_max[0] * 1.5, 2)
    for i, (a, b) in enumerate(zip(c.safety_A, c.safety_b, strict=True)):
        lab = labels[i]
        who = f"obstacle {lab.obstacle}" if lab.obstacle is not None else f"{lab.name} {lab.row}"
        style: dict[str, Any] = {"lw": 1, "ls": "--", "label": f"safety row {i} ({who})"}
        if lab in members:
            style = {"lw": 2.2, "ls": "-", "color": "#9d0208", "label": f"conflict: {who}"}
        if abs(a[1]) > 1e-12 * np.abs(a).max():
            ax.plot(span, (b - a[0] * span) / a[1], **style)
        else:
            ax.axvline(b / a[0], **style)
    for m in members:  # a box side in the conflict
        if getattr(m, "kind", None) in ("u_min", "u_max"):
            side = (c.u_max if m.kind == "u_max" else c.u_min)[m.entry]
            draw = ax.axvline if m.entry == 0 else ax.axhline
            draw(side, lw=3, color="#9d0208", alpha=0.6, label=f"conflict: {m.kind}[{m.entry}]")
    if len(safe) >= 3:
        ax.fill(*safe.T, color="#95d5b2", alpha=0.8, label="safe controls")
    else:
        ax.text(0.5, 0.04, "no safe control: the rows do not intersect in U(x)",
                transform=ax.transAxes, ha="center", fontsize=8, color="#9d0208")  # fmt: skip
    ax.scatter(*u_ref, marker="*", s=160, c="k", zorder=5, label="u_ref")
    for k, (name, filt) in enumerate(filters.items()):
        r = filt(x, obstacles, u_ref)
        ax.scatter(*r.u, marker=MARKERS[k % len(MARKERS)], s=70, zorder=6,
                   label=f"{name}: {r.status}")  # fmt: skip
    pad = 0.2 * (c.u_max - c.u_min)
    ax.set_xlim(c.u_min[0] - pad[0], c.u_max[0] + pad[0])
    ax.set_ylim(c.u_min[1] - pad[1], c.u_max[1] + pad[1])
    ax.set_aspect("equal")
    ax.set_xlabel("u_x")
    ax.set_ylabel("u_y")
    ax.legend(fontsize=7, loc="upper right", framealpha=0.9)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return fig


@dataclass(frozen=True)
class FilterStats:
    """One filter over seeded episodes with a fixed reference policy.

    Attributes: episodes; successes and collisions (counts); interventions and
    infeasible_steps (means per episode; safety interventions only); correction: the
    mean ``|u - u_ref|`` over all steps.
    """

    episodes: int
    successes: int
    collisions: int
    interventions: float
    infeasible_steps: float
    correction: float


def compare_filters(
    filters: Mapping[str, Any],
    seeds: range | list[int],
    policy: Policy = goal_seeking_policy,
    max_steps: int = 1000,
) -> dict[str, FilterStats]:
    """Run each filter in front of ``ClusteredDynamic-v0`` on the same seeds."""
    out = {}
    for name, filt in filters.items():
        env = SafetyFilterWrapper(
            gym.make("ClusteredDynamic-v0", max_episode_steps=max_steps), filt
        )
        succ = coll = 0
        inter, infeas, corr, steps = [], [], 0.0, 0
        for seed in seeds:
            obs, _ = env.reset(seed=int(seed))
            while True:
                obs, _, terminated, truncated, info = env.step(policy(obs))
                corr += float(np.linalg.norm(info["u_applied"] - info["u_ref"]))
                steps += 1
                if terminated or truncated:
                    break
            succ += bool(info["success"])
            coll += bool(info["collision"])
            inter.append(info["interventions"])
            infeas.append(info["infeasible_steps"])
        out[name] = FilterStats(len(seeds), succ, coll, float(np.mean(inter)),
                                float(np.mean(infeas)), corr / max(steps, 1))  # fmt: skip
    return out


def stats_table(stats: Mapping[str, FilterStats]) -> str:
    """The statistics as a Markdown table."""
    lines = [
        "| filter | episodes | successes | collisions | interventions / ep | infeasible / ep "
        "| mean abs(u - u_ref) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, s in stats.items():
        lines.append(
            f"| {name} | {s.episodes} | {s.successes} | {s.collisions} | {s.interventions:.1f} "
            f"| {s.infeasible_steps:.2f} | {s.correction:.2e} |"
        )
    return "\n".join(lines)


def first_divergence(a: Episode, b: Episode, tol: float = 1e-9) -> int | None:
    """The first step where two recorded episodes' robot positions differ, or None."""
    n = min(len(a.robot), len(b.robot))
    diff = np.flatnonzero(np.linalg.norm(a.robot[:n] - b.robot[:n], axis=1) > tol)
    if diff.size:
        return int(diff[0])
    return None if len(a.robot) == len(b.robot) else n
