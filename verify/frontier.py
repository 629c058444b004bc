"""The open boxes of a branch and bound, best first.

Boxes wait in buckets by the binary exponent of a priority (for ``certify``: the box's
share of the region's volume), and the bucket with the largest priority is split first,
so a search that runs out of budget leaves only small boxes near where the claim is
tight, not shallow ones it never looked at (as depth-first search does). Bucketing keeps
a push and a pop O(1) per chunk of boxes instead of a heap operation per box.

Best-first search alone is slow to refute a claim that fails only on a thin set (the
boundary band of an index): it refines everywhere at once. So half of every batch comes
from a dive instead: a beam of the boxes likeliest to hold a violation, whose best
children stay in it (the caller decides which), so it descends as fast as depth-first
search toward a violation.

Best-first search keeps more boxes open than depth-first. Above ``max_open`` boxes in
the buckets the frontier is :attr:`~Frontier.crowded`: whole batches come from the dive
and the caller puts every child in it (depth-first), so the buckets stop growing and the
search closes the subtrees it can before widening again. As in any branch and bound, the
open boxes are at most about half of those evaluated (when almost none can be decided):
``max_boxes`` bounds memory at about ``8 n_dims max_boxes`` bytes.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
_TOP = 2048  # the bucket of an infinite or NaN priority (above every finite exponent)


def buckets(priority: Array) -> NDArray[np.int64]:
    """The bucket of each priority: its binary exponent (<= 0 all share the lowest)."""
    p = np.asarray(priority, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.frexp(np.where(p > 0, p, 1.0))[1].astype(np.int64)
    e = np.where(p > 0, e, -_TOP)
    return np.where(np.isfinite(p) | (p < 0), e, _TOP)


class Frontier:
    """Open boxes as (lo, hi) rows, popped in batches best first."""

    def __init__(self, n_dims: int, max_open: int = 2_000_000) -> None:
        self.n_dims, self.max_open = n_dims, max_open
        self._chunks: dict[int, list[tuple[Array, Array]]] = {}
        self._dive: list[tuple[Array, Array]] = []
        self.size = self.diving = 0

    def __len__(self) -> int:
        return self.size

    def push(self, lo: Array, hi: Array, priority: Array) -> None:
        """Add boxes (rows of ``lo``/``hi``) to the best-first buckets by priority."""
        if not len(lo):
            return
        keys = buckets(priority)
        order = np.argsort(keys, kind="stable")
        keys, lo, hi = keys[order], lo[order], hi[order]
        starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]])
        ends = np.r_[starts[1:], len(keys)]
        for s, e in zip(starts, ends, strict=True):
            self._chunks.setdefault(int(keys[s]), []).append((lo[s:e], hi[s:e]))
        self.size += len(lo)

    @property
    def crowded(self) -> bool:
        """More than ``max_open`` boxes wait in the buckets."""
        return self.size - self.diving > self.max_open

    def push_dive(self, lo: Array, hi: Array) -> None:
        """Put boxes on top of the dive stack; the first row is popped first."""
        if len(lo):
            self._dive.append((lo, hi))
            self.diving += len(lo)
            self.size += len(lo)

    def push_halves(
        self, lo: Array, hi: Array, left_hi: Array, right_lo: Array, dive: NDArray[np.intp],
        size: Array,
    ) -> None:  # fmt: skip
        """Push both halves of each box (``lo``..``left_hi`` and ``right_lo``..``hi``):
        those of the boxes ``dive`` (indices, the first popped first) on the dive, the
        others in the buckets, each half with half its parent's ``size`` as priority."""
        self.push_dive(
            np.concatenate([lo[dive], right_lo[dive]]), np.concatenate([left_hi[dive], hi[dive]])
        )
        rest = np.ones(len(lo), bool)
        rest[dive] = False
        half = 0.5 * size[rest]
        self.push(
            np.concatenate([lo[rest], right_lo[rest]]),
            np.concatenate([left_hi[rest], hi[rest]]),
            np.concatenate([half, half]),
        )

    def pop(self, n: int) -> tuple[Array, Array, NDArray[np.bool_]]:
        """Up to ``n`` boxes and which of them belong to the dive: half the batch from the
        dive (all of it while the buckets hold over ``max_open``), the rest from the
        highest buckets. An empty dive starts again from the first half of the best boxes."""
        in_buckets = self.size - self.diving
        want = n if in_buckets > self.max_open else max(n // 2, n - in_buckets)
        parts = [(lo, hi, True) for lo, hi in self._take(self._dive, min(self.diving, want))]
        got = sum(len(p[0]) for p in parts)
        self.diving -= got
        while got < n and self._chunks:
            key = max(self._chunks)
            ((lo, hi),) = self._take(self._chunks[key], n - got, one=True)
            if not self._chunks[key]:
                del self._chunks[key]
            parts.append((lo, hi, False))
            got += len(lo)
        self.size -= got
        if not parts:
            empty = np.empty((0, self.n_dims))
            return empty, empty, np.zeros(0, bool)
        lo = np.concatenate([p[0] for p in parts])
        hi = np.concatenate([p[1] for p in parts])
        dived = np.concatenate([np.full(len(p[0]), p[2]) for p in parts])
        if not dived.any():  # an empty dive restarts from the best boxes
            dived[: max(1, len(dived) // 2)] = True
        return lo, hi, dived

    @staticmethod
    def _take(
        stack: list[tuple[Array, Array]], n: int, one: bool = False
    ) -> list[tuple[Array, Array]]:
        """Up to ``n`` rows from the top of ``stack`` (one chunk only if ``one``)."""
        out: list[tuple[Array, Array]] = []
        while n > 0 and stack:
            lo, hi = stack.pop()
            if len(lo) > n:  # split the chunk; its first rows go, the rest stay on top
                stack.append((lo[n:], hi[n:]))
                lo, hi = lo[:n], hi[:n]
            out.append((lo, hi))
            n -= len(lo)
            if one:
                break
        return out

    def boxes(self) -> list[tuple[Array, Array]]:
        """Every open box, as (lo, hi) pairs."""
        return [
            (lo_row, hi_row)
            for stack in [*self._chunks.values(), self._dive]
            for lo, hi in stack
            for lo_row, hi_row in zip(lo, hi, strict=True)
        ]
