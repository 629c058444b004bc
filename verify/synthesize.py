"""Search an index family's parameters for an index that ``certify`` proves valid.

The claim is :func:`verify.certify`'s: over the given boxes, every state with phi >= 0
admits a control with ``phi_dot <= -eta phi``. The search is falsifier-guided grid
refinement: every candidate of the current grid is first attacked by
:func:`verify.falsify` (cheap sampling); the survivors, those whose worst sampled
violation is smallest first, go to the certificate, the final judge. If none is proved,
the grid is refined around the candidate with the smallest worst violation and the
search goes on, for ``rounds`` rounds.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import casadi as ca
from numpy.typing import ArrayLike

from safefilter import CBF, SSA, SafetyIndex

from .certify import Certificate, certify
from .falsify import falsify


@dataclass(frozen=True)
class Candidate:
    """One tried parameter set: ``verdict`` is "falsified" (sampling found a state with
    no safe control), "refuted", "unknown" or "proved"; ``worst`` the falsifier's largest
    violation (<= 0: none found)."""

    params: dict[str, float]
    verdict: str
    worst: float
    seconds: float


@dataclass(frozen=True)
class Synthesis:
    """The outcome: ``status`` "proved" (``params``, ``index`` and ``certificate`` set)
    or "not found"; every candidate tried, in order."""

    status: str
    params: dict[str, float] | None
    index: SafetyIndex | None
    certificate: Certificate | None
    candidates: list[Candidate] = field(repr=False)
    seconds: float


def _refine(values: Sequence[float], best: float) -> list[float]:
    """The best value and the midpoints to its neighbours in ``values``."""
    vals = sorted(set(values))
    i = vals.index(best)
    out = [best]
    if i > 0:
        out.append(0.5 * (vals[i - 1] + best))
    if i + 1 < len(vals):
        out.append(0.5 * (best + vals[i + 1]))
    return out


def synthesize(
    family: Callable[..., SafetyIndex],
    space: Mapping[str, Sequence[float]],
    x_box: tuple[ArrayLike, ArrayLike],
    o_box: tuple[ArrayLike, ArrayLike],
    eta: float,
    *,
    where: Callable[[SafetyIndex], Sequence[ca.SX]] = lambda index: (),
    everywhere: bool = False,
    rounds: int = 2,
    max_boxes: int = 2_000_000,
    samples: int = 500,
    seed: int = 0,
    progress: Callable[[Candidate], None] | None = None,
) -> Synthesis:
    """Find parameters of ``family(**params)`` whose index is proved valid.

    Args:
        family: builds an index from keyword parameters (any CasADi expression with named
            parameters: substitute them as numbers inside ``family``).
        space: the first grid, a list of values per parameter.
        x_box, o_box, eta: the claim's region and decay rate, as for :func:`certify`.
        where: side conditions of the claim, as expressions of the index's states (for a
            distance range, say).
        everywhere: the claim at every state, not only phi >= 0: an index a CBF is
            always feasible with (see :func:`certify`).
        rounds: grid refinements after the first grid.
        max_boxes: the certificate's budget per candidate.
        samples: falsifier samples per candidate.
    """
    if not space:
        raise ValueError("space needs at least one parameter with candidate values.")
    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 0:
        raise ValueError(f"rounds must be an integer >= 0; got {rounds!r}.")
    grids: dict[str, list[float]] = {}
    for name, vals in space.items():
        try:
            grids[name] = [float(v) for v in vals]
        except (TypeError, ValueError):
            grids[name] = []
        if not grids[name] or not all(math.isfinite(v) for v in grids[name]):
            raise ValueError(
                f"space[{name!r}] must be a non-empty list of finite numbers (the first grid "
                f"of that parameter); got {vals!r}."
            )
    start = time.perf_counter()
    tried: list[Candidate] = []
    seen: dict[tuple[float, ...], Candidate] = {}
    names = list(grids)
    for _ in range(rounds + 1):
        batch: list[tuple[dict[str, float], SafetyIndex, float]] = []
        for combo in itertools.product(*(grids[n] for n in names)):
            if combo in seen:
                continue
            params = dict(zip(names, combo, strict=True))
            t0 = time.perf_counter()
            index = family(**params)
            res = falsify(
                (CBF if everywhere else SSA)(index, max(eta, 1e-12)), x_box, o_box,
                where=where(index),
                samples=samples, refine=samples // 10, seed=seed,
            )  # fmt: skip
            if res.found:
                cand = Candidate(params, "falsified", res.slack, time.perf_counter() - t0)
                seen[combo] = cand
                tried.append(cand)
                if progress:
                    progress(cand)
            else:
                batch.append((params, index, res.slack))
        for params, index, worst in sorted(batch, key=lambda t: t[2]):
            t0 = time.perf_counter()
            cert = certify(
                index, x_box, o_box, eta, where=where(index), everywhere=everywhere,
                max_boxes=max_boxes,
            )  # fmt: skip
            cand = Candidate(params, cert.status, worst, time.perf_counter() - t0)
            seen[tuple(params[n] for n in names)] = cand
            tried.append(cand)
            if progress:
                progress(cand)
            if cert.status == "proved":
                return Synthesis("proved", params, index, cert, tried, time.perf_counter() - start)
        best = min(tried, key=lambda c: (c.verdict == "falsified", c.worst))
        grids = {n: _refine(sorted({c.params[n] for c in tried} | set(grids[n])), best.params[n])
                 for n in names}  # fmt: skip
    return Synthesis("not found", None, None, None, tried, time.perf_counter() - start)


def distance_family(system, obstacle, d_min: float = 0.12):  # type: ignore[no-untyped-def]
    """The paper's index family ``(d_min + margin)^n - d^n - k d_dot`` as a builder."""

    def build(k: float, margin: float = 0.0, n: float = 2.0) -> SafetyIndex:
        return SafetyIndex.distance(system, obstacle, d_min=d_min + margin, k=k, n=n)

    return build


__all__ = ["Candidate", "Synthesis", "distance_family", "synthesize"]
