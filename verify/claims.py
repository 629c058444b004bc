"""Certify a filter: the claim its own rows make, index by index.

SSA and its variants constrain a row where phi >= 0, with their eta; a CBF constrains every
row at every state, with its gamma. :func:`certify_filter` reads which from the filter
(``constrain_all`` and ``decays``) and certifies each of its indices with that claim, so a
CBF is never judged by SSA's claim. Each index is decided on its own, and a per-obstacle
index for one obstacle at a time, as :func:`~verify.certify.certify` does: that every row
always has a control of its own, not that several rows at once share one (that is
:func:`~verify.joint.certify_jointly`'s claim).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from safefilter import ProbabilisticShield, SafetyFilter, SafetyIndex, StateIndex

from .certify import Certificate, certify, check_where


@dataclass(frozen=True)
class FilterCertificate:
    """The outcome of :func:`certify_filter`: ``status`` is ``"refuted"`` at the first
    index refuted, ``"proved"`` when every index is, else ``"unknown"``; ``certificates``
    maps each index's name to its :class:`~verify.certify.Certificate`, in the filter's
    order (those after a refuted one are not certified); ``everywhere`` says which claim
    was made (a CBF's, at every state, or SSA's, where phi >= 0)."""

    status: str
    certificates: dict[str, Certificate]
    everywhere: bool

    @property
    def refuted_index(self) -> str | None:
        """The name of the index refuted, or None."""
        return next((n for n, c in self.certificates.items() if c.status == "refuted"), None)

    @property
    def counterexample(self) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """``(x, o)`` of the refuted index's counterexample (o empty for a state index)."""
        name = self.refuted_index
        return None if name is None else self.certificates[name].counterexample


def certify_filter(
    filt: SafetyFilter,
    x_box: tuple[ArrayLike, ArrayLike],
    o_box: tuple[ArrayLike, ArrayLike] | None = None,
    *,
    where: Sequence[ca.SX] | Callable[[SafetyIndex | StateIndex], Sequence[ca.SX]] = (),
    **options: Any,
) -> FilterCertificate:
    """Certify every index of ``filt`` with the claim the filter's rows make.

    Args:
        filt: an :class:`~safefilter.SSA`, :class:`~safefilter.AdaptedSSA`,
            :class:`~safefilter.CBF` or :class:`~safefilter.LinearCBF` (a shield has no
            rows to certify).
        x_box: (lo, hi) of the robot state.
        o_box: (lo, hi) of the obstacle state, for the per-obstacle indices (None when the
            filter has none).
        where: side conditions, as for :func:`~verify.certify.certify`; a callable gets
            each index and returns its own (the obstacle symbols exist only for a
            per-obstacle index).
        options: passed to :func:`~verify.certify.certify` (``max_boxes``, ``progress``...);
            ``max_boxes`` is each index's budget.
    """
    if isinstance(filt, ProbabilisticShield):
        raise ValueError(
            "a ProbabilisticShield has no Lie-derivative rows to certify: it scores candidate "
            "velocities instead. Certify the index it scores with, under SSA's claim: "
            "certify(index, x_box, o_box, eta)."
        )
    if not isinstance(filt, SafetyFilter):
        raise TypeError(f"certify_filter needs a safety filter; got {type(filt).__name__}.")
    for key in ("eta", "everywhere", "resume_from"):
        if key in options:
            raise ValueError(
                f"{key} comes from the filter (its decay rates and the rows it constrains); "
                "drop it, or call certify on one index for a claim of your own."
            )
    if filt.obstacle_indices and o_box is None:
        raise ValueError(
            f"{type(filt).__name__} has per-obstacle indices "
            f"({[i.name for i in filt.obstacle_indices]}): pass o_box, the obstacle's bounds."
        )
    everywhere = bool(filt.constrain_all)
    conditions = [  # each checked before any index is certified
        check_where(index, where(index) if callable(where) else where) for index in filt.indices
    ]
    done: dict[str, Certificate] = {}
    status = "proved"
    for index, decay, these in zip(filt.indices, filt.decays, conditions, strict=True):
        cert = certify(
            index, x_box, o_box if index.per_obstacle else None, float(decay),
            where=these, everywhere=everywhere, **options,
        )  # fmt: skip
        done[index.name] = cert
        if cert.status == "refuted":
            status = "refuted"
            break
        if cert.status != "proved":
            status = "unknown"
    return FilterCertificate(status, done, everywhere)


__all__ = ["FilterCertificate", "certify_filter"]
