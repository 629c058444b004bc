"""Local sweeps: one fresh process per run, none outliving the sweep, none failing it.

Each run gets its own spawned interpreter (a fresh one, as the records' provenance
promises) that dies with the sweep's process: on Linux the kernel kills it when its
parent dies (``PR_SET_PDEATHSIG``), elsewhere a watchdog thread sees the parent gone. A
run that raises, or whose process is killed (the OOM killer, say), fails that run only:
the others go on, and the sweep reports every failure in one line each at the end.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

PR_SET_PDEATHSIG = 1
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3  # glibc's mallopt parameters


@dataclass(frozen=True)
class Outcome:
    """How one job ended: ``error`` is None on success, else one line saying why."""

    index: int
    error: str | None
    value: Any = None


def die_with_parent(parent: int) -> None:
    """Make this process end when ``parent`` does (called first thing in every child)."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no prctl: the watchdog
            pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="parent-watchdog").start()


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"stopped by signal {signum}")


@contextlib.contextmanager
def stop_cleanly() -> Iterator[None]:
    """For the block, SIGTERM stops the process as Ctrl-C does (KeyboardInterrupt), so
    that every run closes its files on the way out (:meth:`rl.book.RunBook.close` puts
    back lines a replaced records file lost). Only in the main thread, and only where
    SIGTERM has its default action (a caller's own handler is kept)."""
    main = threading.current_thread() is threading.main_thread()
    if not main or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep the memory a process frees for its next allocations
    instead of handing it back to the kernel; returns whether it could (glibc only).

    A stacked update allocates and frees activations of a few MB each, many times per
    step; by default glibc serves those from fresh ``mmap`` pages and unmaps them on
    free, so every update page-faults each page in again (measured: about 1,900 faults
    per update of a bfloat16 population of 8, 20% of its time). It changes no number,
    only where memory comes from; the process keeps its peak memory.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
        return all(
            libc.mallopt(param, value) == 1
            for param, value in (
                (M_MMAP_THRESHOLD, 1 << 30),  # no allocation below 1 GiB gets its own map
                (M_TRIM_THRESHOLD, 1 << 31),  # never give the top of the heap back
                (M_TOP_PAD, 256 << 20),  # and grow it in steps of 256 MiB
            )
        )
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        return False


def _child(job: Callable[..., Any], args: tuple, parent: int, conn: Any) -> None:
    die_with_parent(parent)
    try:
        value = job(*args)
    except BaseException as exc:  # noqa: BLE001 - every failure is reported, one line
        text = f"{type(exc).__name__}: {exc}".replace("\n", " ")
        conn.send(("error", text))
    else:
        conn.send(("ok", value))
    finally:
        conn.close()


HUGE_PAGES = "glibc.malloc.hugetlb=1"
"""glibc's tunable (2.35 and later; ignored by older ones and other libcs) that backs the
heap its malloc grows with transparent huge pages where the kernel lends them on request
(``madvise``). A population's working set (every member's weights, Adam's moments and
activations, tens of MB) is read once per update, after the environment steps and the
replay buffers' random reads have evicted it: with 4 KiB pages that costs some 10,000
TLB misses per update. Measured on the 2-core AVX2 AMD EPYC (an update of a portable
population of 8 after random reads of 8 replay buffers, median of 30): 53.5 ms, 49.2 with
the tunable, 46.4 with no reads between updates. It changes where memory comes from,
never a number."""


def with_huge_pages(env: dict[str, str]) -> dict[str, str]:
    """``env`` with :data:`HUGE_PAGES` added to ``GLIBC_TUNABLES`` (unless it sets that
    tunable already): the environment the sweep's worker processes start in."""
    tunables = env.get("GLIBC_TUNABLES", "")
    if "glibc.malloc.hugetlb" in tunables:
        return dict(env)
    return {**env, "GLIBC_TUNABLES": f"{tunables}:{HUGE_PAGES}" if tunables else HUGE_PAGES}


@contextlib.contextmanager
def _workers_environment() -> Iterator[None]:
    """``os.environ`` as :func:`with_huge_pages` has it while worker processes start (a
    spawned process takes the parent's environment of that moment)."""
    before = os.environ.get("GLIBC_TUNABLES")
    os.environ.update(with_huge_pages(dict(os.environ)))
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("GLIBC_TUNABLES", None)
        else:
            os.environ["GLIBC_TUNABLES"] = before


def run_all(
    job: Callable[..., Any],
    jobs: Sequence[tuple],
    workers: int,
    on_poll: Callable[[int], None] | None = None,
    poll: float = 0.5,
) -> list[Outcome]:
    """``job(*args)`` for every ``args`` in ``jobs``, at most ``workers`` at a time, each in
    its own spawned process; ``on_poll(finished)`` is called as they go."""
    ctx = multiprocessing.get_context("spawn")
    pending = list(enumerate(jobs))
    running: dict[int, tuple[Any, Any]] = {}
    outcomes: list[Outcome] = []
    me = os.getpid()
    try:
        while pending or running:
            while pending and len(running) < workers:
                i, args = pending.pop(0)
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_child, args=(job, args, me, send), daemon=True)
                with _workers_environment():
                    proc.start()
                send.close()
                running[i] = (proc, recv)
            for i, (proc, recv) in list(running.items()):
                if proc.is_alive() and not recv.poll():
                    continue
                message = None
                try:
                    if recv.poll(5.0):
                        message = recv.recv()
                except (EOFError, OSError):
                    message = None
                proc.join(10.0)
                recv.close()
                del running[i]
                if message is None:
                    code = proc.exitcode
                    why = (
                        f"its process was killed by signal {-code}"
                        + (" (SIGKILL: the OOM killer?)" if code == -signal.SIGKILL else "")
                        if code is not None and code < 0
                        else f"its process exited with code {code} without a result"
                    )
                    outcomes.append(Outcome(i, why))
                elif message[0] == "ok":
                    outcomes.append(Outcome(i, None, message[1]))
                else:
                    outcomes.append(Outcome(i, message[1]))
            if on_poll is not None:
                on_poll(len(outcomes))
            if running:
                time.sleep(poll)
    finally:
        for proc, _ in running.values():  # interrupted: no run outlives the sweep
            proc.kill()
            proc.join(5.0)
    return sorted(outcomes, key=lambda o: o.index)
