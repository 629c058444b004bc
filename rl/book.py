"""One run's records and checkpoint while it trains: the runner's invariant, kept per run.

A :class:`RunBook` opens a run's records file (its lock held by the caller), checks that
it belongs to the run's config, restores the run's trainer from its checkpoint, writes
the header of a new run, and then takes the run's episodes one by one: an episode
recomputed after the checkpoint must equal its record, a new one is appended; the
checkpoint is written at episode ends, at most every ``checkpoint_seconds`` and at the
end. The single-run loop (:func:`rl.runner.run`) keeps one book, a population
(:mod:`rl.population`) one per member.

The header (written once, when the run starts) holds the config and its hash, the trainer
and precision, the commit the run started on, a digest of the sources it executes
(:func:`source_digest`): a run is resumed only by the code that started it, and the
machine that computes it (:func:`machine`), since matmul kernels differ between kinds of
CPU: a run recomputes bit for bit only on the kind of CPU it was computed on.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import logging
import os
import shlex
import subprocess
import time
from importlib import resources
from pathlib import Path
from typing import Any

from .config import RunConfig, StopRule
from .records import (
    RecordsError,
    episode_line,
    hold_file,
    load_checkpoint,
    move_aside,
    open_append,
    read_lines,
    reclaim,
    refuse_read_only,
    release_file,
    restore_lines,
    same_episode,
    save_checkpoint,
    still_writing,
    sweep_temporaries,
    truncate_torn,
    why_not,
    write_atomic,
)

log = logging.getLogger("rl.runner")
SOURCE_PACKAGES = ("rl", "envs", "safefilter")
"""The packages whose sources (Python and C) decide what a run computes."""


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
            cwd=Path(__file__).resolve().parent,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@functools.cache
def source_digest() -> str:
    """SHA-256 (16 hex digits) of every ``.py``, ``.c`` and ``.h`` file of the packages a
    run executes, read once per process (the code the process runs, wherever it lives:
    a checkout or a pinned snapshot)."""
    h = hashlib.sha256()
    for package in SOURCE_PACKAGES:
        root = Path(str(resources.files(package)))
        for path in sorted(root.rglob("*")):
            if path.suffix in (".py", ".c", ".h") and "__pycache__" not in path.parts:
                h.update(str(path.relative_to(root.parent)).encode())
                h.update(path.read_bytes())
    return h.hexdigest()[:16]


@functools.cache
def machine() -> dict[str, str]:
    """What besides the sources decides a run's bits: the CPU (its model name, and
    ``kind``, a digest of its model and feature flags: the key of the C kernels' cache),
    the vector instructions torch dispatches to, the bfloat16 matmul's way
    (:func:`rl.fused.native_bf16`) and torch's version."""
    import platform

    import torch

    from .fused import _cpu, native_bf16

    model = ""
    try:
        with open("/proc/cpuinfo") as f:
            names = (ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name"))
            model = next(names, "")
    except OSError:
        pass
    return {
        "cpu": model or platform.processor() or platform.machine(),
        "kind": _cpu(),
        "isa": torch.backends.cpu.get_cpu_capability(),
        "features": " ".join(cpu_features()),
        "bf16_matmul": "onednn" if native_bf16() else "float32",
        "torch": torch.__version__,
    }


VECTOR_FEATURES = ("sse4_2", "avx", "avx2", "fma", "f16c", "avx512f", "avx512bw", "avx512vl",
                   "avx512_bf16", "avx512_fp16", "amx_tile", "amx_bf16")  # fmt: skip
"""The CPU flags that decide which vector code the kernels and torch run."""


def cpu_features() -> list[str]:
    """Which of :data:`VECTOR_FEATURES` this CPU has (Linux's /proc/cpuinfo; none elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = set(
                next((ln.split(":", 1)[1].split() for ln in f if ln.startswith("flags")), [])
            )
    except OSError:
        return []
    return [name for name in VECTOR_FEATURES if name in flags]


def toolchain() -> dict[str, str]:
    """The C compiler that builds the run's compiled code (the filter, the environment's
    and the population's kernels): its command (``$CC`` with its flags, or the first of
    cc, gcc and clang), its version and the kernels' flags. Part of a run's provenance: a
    resume by another toolchain is treated like a resume by other sources."""
    from safefilter.cache import compiler_command, compiler_id
    from safefilter.errors import SafeFilterError

    from .fused import CFLAGS

    try:
        command = compiler_command()
        cc, version = shlex.join(command), compiler_id(command[0])
    except SafeFilterError as exc:  # no compiler: nothing is compiled, say why
        cc, version = "", str(exc).split(":")[0]
    return {"cc": cc, "version": version, "kernel_flags": " ".join(CFLAGS)}


def machine_note(header: dict[str, Any]) -> str:
    """Empty where ``header``'s run was computed on this kind of CPU (or the header does
    not say), else a sentence saying that it was not and what follows."""
    theirs = header.get("machine")
    if not theirs or theirs.get("kind") == machine()["kind"] or header.get("dtype") == "portable":
        return ""  # a portable run's bits are the same on every x86-64 CPU
    return (
        f" It was computed on another kind of CPU ({theirs.get('cpu')}, {theirs.get('isa')}; "
        f"this one is {machine()['cpu']}, {machine()['isa']}), whose matmul kernels round "
        "differently: it recomputes bit for bit only on its own kind of machine."
    )


def resume_log(records: Path) -> Path:
    """The file that logs every resume of a run (its episode, commit, source digest and
    machine)."""
    return records.with_name(records.name + ".resumes")


def mixed_marker(records: Path) -> Path:
    """The file that marks a run resumed by other sources than its start's."""
    return records.with_name(records.name + ".mixed")


class RunBook:
    """The records and checkpoint of one run (see the module docstring).

    Raises (on opening):
        ValueError: the records file belongs to a run with another configuration.
        RecordsError: the records or the checkpoint break the invariant; a damaged
            records file is moved aside (with its checkpoint) and the message says so.
    """

    def __init__(
        self,
        cfg: RunConfig,
        stop: StopRule,
        paths: Any,
        checkpoint_seconds: float = 60.0,
        allow_mixed: bool = False,
    ) -> None:
        self.cfg, self.stop, self.paths, self.allow_mixed = cfg, stop, paths, allow_mixed
        self.checkpoint_seconds = checkpoint_seconds
        self._out: Any = None
        self._held = hold_file(paths.records)  # a second writer is refused before reading
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        cfg, paths = self.cfg, self.paths
        self.header, self.records, self.lines, self._torn = self._read_or_move_aside()
        want = cfg.config_hash()
        if self.header is not None and self.header.get("config_hash") != want:
            raise ValueError(
                f"{paths.records} holds a run with config hash "
                f"{self.header.get('config_hash')}, not {want} ({cfg.variant}, seed "
                f"{cfg.seed}); use another --out directory (with its own --checkpoints) or "
                "remove it."
            )

    @property
    def finished(self) -> bool:
        return self.stop.done([r["reward"] for r in self.records])

    def _read_or_move_aside(self) -> tuple[Any, list[dict[str, Any]], list[str], bool]:
        paths = self.paths
        try:
            return read_lines(paths.records)
        except RecordsError as exc:
            moved = move_aside(paths.records)
            if paths.checkpoint.exists():  # its records are gone: it cannot be resumed from
                moved += move_aside(paths.checkpoint)
            raise RecordsError(
                f"{exc}. The file breaks the records invariant (episodes 0..n-1, once each), "
                f"so it was moved aside ({', '.join(map(str, moved))}); run again to start "
                "this run afresh, or restore the file if it was damaged by hand."
            ) from None

    def start(self, trainer: Any) -> None:
        """Restore ``trainer`` from the checkpoint (if any), write a new run's header,
        and open the records for appending."""
        cfg, paths, want = self.cfg, self.paths, self.cfg.config_hash()
        for gone in sweep_temporaries(paths.checkpoint) + sweep_temporaries(paths.records):
            log.info("removed %s, left by a write that was killed", gone)
        refuse_read_only(paths.records)
        if paths.checkpoint.exists() or paths.checkpoint.is_symlink():
            head = self._file_head()
            state = load_checkpoint(paths.checkpoint, paths.records, self.lines, head)
            if state["config_hash"] != want:
                raise RecordsError(
                    f"{paths.checkpoint} is a checkpoint of config {state['config_hash']}, "
                    f"not {want}; remove it to start this run afresh."
                )
            if state["records_episodes"] > len(self.lines):  # rolled back after it
                found = restore_lines(paths.records, state)
                log.warning("%s was behind its checkpoint: %s", paths.records, found)
                self.header, self.records, self.lines, self._torn = self._read_or_move_aside()
                self._held = hold_file(paths.records, self._held)
            try:
                trainer.load(state)
            except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as exc:
                raise RecordsError(
                    f"checkpoint {paths.checkpoint} does not fit this run's trainer "
                    f"({type(exc).__name__}: {exc}): it holds another layout of the training "
                    "state (another trainer, variant or version of the code). Remove it to "
                    "restart the run from episode 0 (each recomputed episode is checked "
                    "against its record), or resume with the code that wrote it."
                ) from None
        if self.header is not None:
            self._check_source(trainer.episode)
        if self.records and not (paths.checkpoint.exists() or paths.checkpoint.is_symlink()):
            log.warning(
                "%s: no checkpoint; the run restarts from episode 0 and checks every "
                "recomputed episode against its record", paths.records,
            )  # fmt: skip
        if self.header is None:
            self.header = {
                "config": cfg.to_dict(),
                "config_hash": want,
                "trainer": cfg.trainer,
                "dtype": cfg.dtype,
                "commit": git_commit(),
                "source_digest": source_digest(),
                "machine": machine(),
                "toolchain": toolchain(),
            }
            if cfg.dtype == "portable":  # what its kernels were built for (not its bits)
                from .portable import describe

                self.header["kernels"] = describe()
            write_atomic(paths.records, (json.dumps({"header": self.header}) + "\n").encode())
        elif self._torn:
            truncate_torn(paths.records)  # a kill mid-line: that line was never a record
        self.recorded, self.records = self.records, self.records[: trainer.episode]
        self._last_save = time.monotonic()
        self._out = open_append(paths.records)
        self._held = hold_file(paths.records, self._held)
        self._head = self._file_head() or b""  # the header line as the file has it
        self._size = len(self._written())

    def _file_head(self) -> bytes | None:
        """The records file's header line as it stands, or None where it has none."""
        try:
            with open(self.paths.records, "rb") as f:
                return f.readline() or None
        except FileNotFoundError:
            return None

    def _check_source(self, episode: int) -> None:
        """A run is resumed by the sources that started it (older headers have no digest),
        unless ``allow_mixed``: then the resume is noted in ``RECORDS.mixed`` too, and the
        tables leave the run out unless asked to keep it. Every resume is logged in
        ``RECORDS.resumes`` (one JSON line: the episode it resumed at, the commit, the
        digest of the code that resumed it and the machine), the header being written
        once."""
        assert self.header is not None
        theirs = self.header.get("source_digest")
        tools = toolchain()
        note = {
            "episode": episode,
            "commit": git_commit(),
            "source_digest": source_digest(),
            "machine": machine(),
            "toolchain": tools,
        }
        other_sources = theirs is not None and theirs != source_digest()
        their_tools = self.header.get("toolchain")  # older headers do not say
        other_tools = their_tools is not None and their_tools != tools
        mixed = other_sources or other_tools
        if other_sources and not self.allow_mixed:
            raise RecordsError(
                f"{self.paths.records} was started by sources with digest {theirs} (commit "
                f"{self.header.get('commit')}); this code's digest is {source_digest()}. "
                "Resume it from a snapshot of that commit (python -m rl.experiments ... "
                "--pin COMMIT), or move the file aside to restart the run, or pass "
                "--allow-mixed to go on with this code (the run is then marked mixed)."
            )
        if other_tools and not self.allow_mixed:
            assert their_tools is not None
            raise RecordsError(
                f"{self.paths.records} was started with the C compiler "
                f"{their_tools.get('cc')!r} ({their_tools.get('version')}, kernel flags "
                f"{their_tools.get('kernel_flags')!r}); this process has "
                f"{tools['cc']!r} ({tools['version']}, {tools['kernel_flags']!r}), whose "
                "numbers may differ. Resume it "
                "with that compiler (set CC as it was), or move the file aside to restart "
                "the run, or pass --allow-mixed to go on (the run is then marked mixed)."
            )
        markers = [resume_log(self.paths.records)]
        if mixed:
            markers.append(mixed_marker(self.paths.records))
            log.warning(
                "%s: resumed by other %s; marked mixed",
                self.paths.records,
                "sources" if other_sources else "compiler",
            )
        for marker in markers:
            with open(marker, "a") as f:
                f.write(json.dumps(note) + "\n")

    def add(self, rec: dict[str, Any]) -> dict[str, Any]:
        """Take the trainer's next episode record; returns the record kept."""
        i = rec["episode"]
        if i < len(self.recorded):  # recomputed after the checkpoint: must be what is there
            if not same_episode(rec, self.recorded[i]):
                raise RecordsError(
                    f"{self.paths.records}: episode {i} recomputed from the checkpoint "
                    f"differs from its record ({self.recorded[i]} vs {rec}): the code or the "
                    "machine changed since it was written. Resume it where it was written, "
                    "or move the file aside to restart the run." + machine_note(self.header or {})
                )
            rec = self.recorded[i]
        else:
            self._keep_file()
            line = episode_line(rec)
            try:
                self._out.write(line + "\n")
                self._out.flush()
            except OSError as exc:
                self._drop_torn()
                raise RecordsError(
                    f"could not append episode {i} to {self.paths.records}: {why_not(exc)}. "
                    "Nothing was lost: the run resumes from its last checkpoint once that is "
                    "fixed."
                ) from None
            self.lines.append(line)
            self._size += len(line.encode()) + 1
            self._keep_file()
        self.records.append(rec)
        return rec

    def _written(self) -> bytes:
        """What the records file holds by now: the header line and every episode line."""
        return self._head + "".join(line + "\n" for line in self.lines).encode()

    def _keep_file(self) -> None:
        """If the records path no longer names the file this run appends to at the size
        it wrote (replaced by ``git stash`` or ``checkout``, an editor or a copy, truncated
        or deleted), put back what the run wrote and append there from now on
        (:func:`rl.records.reclaim`, which refuses a file that is not an earlier state of
        this one)."""
        path = self.paths.records
        if still_writing(self._out, path, self._size):
            return
        found = reclaim(path, self._written())
        self._out.close()
        self._out = open_append(path)
        self._held = hold_file(path, self._held)
        log.warning("%s was replaced or cut while its run wrote it: %s", path, found)

    def _drop_torn(self) -> None:
        """After a failed append: whatever part of the line reached the file goes (the
        file holds exactly the lines this run counts; :meth:`_keep_file` checked just
        before that the path names this run's file)."""
        with contextlib.suppress(OSError):
            self._out.close()
        self._out = None
        with contextlib.suppress(OSError):
            if os.stat(self.paths.records).st_size > self._size:
                os.truncate(self.paths.records, self._size)
        with contextlib.suppress(OSError):
            self._out = open_append(self.paths.records)

    def checkpoint_due(self) -> bool:
        """Whether to checkpoint now (the run finished, or the interval has passed)."""
        return self.finished or time.monotonic() - self._last_save >= self.checkpoint_seconds

    def save(self, state: dict[str, Any]) -> None:
        self._keep_file()  # the checkpoint binds to lines the file must hold
        save_checkpoint(
            self.paths.checkpoint,
            state,
            self.paths.records,
            self.lines[: len(self.records)],
            self._head,
        )
        self._last_save = time.monotonic()

    def close(self) -> None:
        """Stop writing, however the run stops (its end, an error, Ctrl-C or SIGTERM): the
        records path is made to hold every line this run wrote first (put back if the file
        was replaced, cut or deleted since the last episode)."""
        if self._out is not None:
            try:
                self._keep_file()
            except (RecordsError, OSError) as exc:
                log.warning("%s: %s", self.paths.records, exc)
            finally:
                with contextlib.suppress(OSError):
                    self._out.close()
                self._out = None
        release_file(self._held)
        self._held = None
