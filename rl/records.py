"""A run's files, and the invariant the tables rest on.

*A records file holds episodes 0..n-1 exactly once, each written by one process of one
run, or the runner refuses with a message that names the file and what to do.*

It holds however a run stops: at its end, on an error, by Ctrl-C or SIGTERM (both close
the run's files, :meth:`rl.book.RunBook.close`, which puts back what a replaced file
lost), or by SIGKILL (the checkpoint carries the lines it is bound to, and the resume
writes back those a rolled-back file lacks). How it is kept:

- **One writer.** A run holds an exclusive lock (``flock``) on ``<records>.lock`` for its
  whole life, and one on the records file itself (:func:`hold_file`), so a lock file
  deleted under it (``git clean -X``) lets no second writer in; a second writer, in this
  process or another, is refused at once with the holder's pid. The kernel drops the
  locks when their holder dies, SIGKILL included.
- **Strict reading.** Line 1 is the header, line i + 2 is episode i; a line that is not
  a JSON object, lacks a field or is out of order is an error naming the file and the
  line. Only a torn last line (no newline: a kill mid-write) is tolerated, and it is cut
  off before the run appends again.
- **Checkpoints belong to their records.** A checkpoint file starts with a line giving its
  format and the SHA-256 of the rest, and carries the records file it belongs to (its
  absolute path and its path relative to the checkpoint's folder, so that a results
  folder moved with its checkpoints, or mounted elsewhere, resumes), the digest of that
  file's first k episode lines and the lines themselves, with the header line. On resume
  all of it is checked: a checkpoint of other records, of other episodes, or with a
  flipped byte is refused; records that are the start of the checkpoint's (rolled back,
  cut or deleted after it) get the rest back from it.
- **Resume never renumbers.** Episodes recorded after the checkpoint are recomputed and
  each must equal, field for field but ``wall_time``, the line already there (the run is
  deterministic); the file is appended to, never rewritten.
- **Temporary files** are created exclusively with unique names in the target folder
  (``mkstemp``) and renamed over the target, keeping its mode; those a kill left are
  removed when the run starts again; nothing is written through a symbolic link, and a
  records file made read-only is refused, not rewritten.
- **The file stays the run's while it writes.** Before and after each append the run
  checks that the path still names the file it appends to, at the size it wrote (a
  ``git stash``, ``git checkout``, an editor or a copy can put another file there, and a
  writer holding the old one would go on writing into a deleted file). A replacement that
  holds an earlier state of the run's file (an identical copy, a rolled-back commit, a
  truncation, a deletion) gets back everything the run wrote; any other file is left
  where it is, the run's own lines are saved beside it and the run stops, saying so
  (:func:`reclaim`).
- **Damage is moved aside, not repaired.** A records file that breaks the invariant is
  renamed to ``<name>.damaged-<UTC time>`` with its checkpoint and the run refuses,
  saying so; running again starts the run afresh.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import hashlib
import io
import json
import os
import stat
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

FIELDS = (
    "episode", "outcome", "reward", "learner_reward", "steps", "total_steps",
    "interventions", "projections", "infeasible_steps", "min_distance", "wall_time",
)  # fmt: skip
"""What every episode record holds (CPO's records add ``cost``)."""
MAGIC = b"SAFEFILTER-CHECKPOINT 2 "
"""A checkpoint's first bytes: the format, then the SHA-256 of the payload, a newline."""


class RecordsError(RuntimeError):
    """A records file or checkpoint breaks the invariant; the message says what to do."""


class RunLockedError(RecordsError):
    """Another process (or this one) is writing the run."""


def episode_line(record: dict[str, Any]) -> str:
    """The exact text of one record's line (the digest is over these)."""
    return json.dumps(record)


def digest(lines: list[str]) -> str:
    """SHA-256 of episode lines, as the checkpoint stores it."""
    h = hashlib.sha256()
    for line in lines:
        h.update(line.encode())
        h.update(b"\n")
    return h.hexdigest()


def _no_link(path: Path) -> None:
    if path.is_symlink():
        raise RecordsError(
            f"{path} is a symbolic link; the runner writes only regular files it owns. "
            "Remove the link (the run's files are created where --out and --checkpoints say)."
        )


def read_lines(path: Path) -> tuple[dict[str, Any] | None, list[dict[str, Any]], list[str], bool]:
    """``(header, records, episode lines, torn)`` of a records file, read strictly.

    Raises:
        RecordsError: any line but a torn last one is not what the invariant says.
    """
    if not path.exists() and not path.is_symlink():
        return None, [], [], False
    _no_link(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise RecordsError(f"cannot read records file {path}: {exc}.") from None
    if not raw:
        return None, [], [], False
    torn = not raw.endswith(b"\n")
    text = raw.decode("utf-8", errors="replace").split("\n")
    body = text[:-1]  # the part before the last newline; text[-1] is the torn tail or ""
    header: dict[str, Any] | None = None
    records: list[dict[str, Any]] = []
    lines: list[str] = []
    for number, line in enumerate(body, start=1):
        where = f"{path}, line {number}"
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            raise RecordsError(f"{where} is not JSON ({line[:60]!r})") from None
        if not isinstance(row, dict):
            raise RecordsError(f"{where} is JSON but not an object ({line[:60]!r})")
        if number == 1:
            if not isinstance(row.get("header"), dict):
                raise RecordsError(f"{where} should be the run's header, not {line[:60]!r}")
            header = row["header"]
            continue
        missing = [f for f in FIELDS if f not in row]
        if missing:
            raise RecordsError(f"{where} lacks the field(s) {missing}")
        if row["episode"] != len(records):
            raise RecordsError(
                f"{where} is episode {row['episode']}, but episode {len(records)} belongs there "
                "(an episode missing, repeated or out of order)"
            )
        records.append(row)
        lines.append(line)
    if torn and header is None and not body:
        raise RecordsError(f"{path} holds only a torn header line")
    return header, records, lines, torn


def read_records(path: Path) -> tuple[dict[str, Any] | None, list[dict[str, Any]]]:
    """(header, episode records) of a records file, read strictly (a torn last line is
    left out); :class:`RecordsError` names the file and the line otherwise."""
    header, records, _, _ = read_lines(path)
    return header, records


def move_aside(*paths: Path) -> list[Path]:
    """Rename each existing path to ``<name>.damaged-<UTC time>``; returns the new paths."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    moved = []
    for p in paths:
        if p.exists() or p.is_symlink():
            target = p.with_name(f"{p.name}.damaged-{stamp}")
            os.replace(p, target)
            moved.append(target)
    return moved


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to a fresh, exclusively created temporary file in ``path``'s folder
    and rename it over ``path`` (a link at ``path`` is replaced, never followed), keeping
    the mode of the file it replaces.

    Raises:
        RecordsError: the folder cannot be made or written, the disk is full or the file
            too large (the temporary file is removed; ``path`` is untouched).
    """
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TMP_SUFFIX)
        with os.fdopen(fd, "wb") as f:
            with contextlib.suppress(FileNotFoundError):
                old = os.stat(path, follow_symlinks=False)
                if stat.S_ISREG(old.st_mode):
                    os.fchmod(f.fileno(), stat.S_IMODE(old.st_mode))
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        raise RecordsError(
            f"could not write {path}: {why_not(exc)}. Nothing was lost: the run resumes from "
            "its last checkpoint once that is fixed."
        ) from None


TMP_SUFFIX = ".tmp"
"""The suffix of :func:`write_atomic`'s temporary files (``.<name>.<random>.tmp``)."""


def why_not(exc: OSError) -> str:
    """An OSError of a write, in words, with the fix."""
    if exc.errno == errno.ENOSPC:
        return "the disk is full (free some space)"
    if exc.errno == errno.EFBIG:
        return "the file would pass the file-size limit (raise it: ulimit -f)"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return f"{exc.strerror} (make the folder writable for this user)"
    if exc.errno in (errno.ENOTDIR, errno.EEXIST):
        return f"{exc.strerror}: a file stands where a folder should ({exc.filename})"
    return str(exc)


def sweep_temporaries(path: Path) -> list[Path]:
    """Remove the temporary files :func:`write_atomic` left beside ``path`` when its
    process was killed mid-write (the caller holds the run's lock, so no writer of this
    run is alive); returns them."""
    gone = []
    with contextlib.suppress(OSError):
        for tmp in path.parent.glob(f".{glob.escape(path.name)}.*{TMP_SUFFIX}"):
            with contextlib.suppress(OSError):
                tmp.unlink()
                gone.append(tmp)
    return gone


def open_append(path: Path) -> io.TextIOWrapper:
    """The records file, opened to append, refusing a symbolic link."""
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_NOFOLLOW)
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise RecordsError(f"{path} is not a regular file.")
    return os.fdopen(fd, "a")


def still_writing(out: io.TextIOWrapper, path: Path, size: int) -> bool:
    """Whether ``path`` still names the open file ``out`` and holds ``size`` bytes."""
    try:
        there, mine = os.stat(path, follow_symlinks=False), os.fstat(out.fileno())
    except FileNotFoundError:
        return False
    return (there.st_dev, there.st_ino) == (mine.st_dev, mine.st_ino) and there.st_size == size


def reclaim(path: Path, ours: bytes) -> str:
    """Put back at ``path`` what a run wrote there (``ours``) after the file was replaced,
    truncated or deleted under it; returns what was found, for the log.

    Raises:
        RecordsError: ``path`` now holds something that is not an earlier state of the
            run's file (another run's records, an edited line): it is left as it is and
            ``ours`` is written beside it, to ``<name>.reclaimed-<UTC time>``.
    """
    theirs: bytes | None = b""
    if not path.is_symlink() and path.exists():
        try:
            theirs = path.read_bytes()
        except OSError:  # a folder, say: not a records file
            theirs = None
    if theirs is not None and ours.startswith(theirs):
        if theirs != ours:
            write_atomic(path, ours)
        lost, total = ours[len(theirs) :].count(b"\n"), ours.count(b"\n")
        if not lost and theirs == ours:
            return f"an identical copy of its {total} line(s); the run appends to it now"
        return f"{lost} of its {total} line(s) were missing and are written back"
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    side = path.with_name(f"{path.name}.reclaimed-{stamp}")
    write_atomic(side, ours)
    raise RecordsError(
        f"{path} was replaced while its run was writing it, by a file that is not an earlier "
        f"state of it (another run's records, or edited lines). It is left as it is; the run "
        f"stopped and its own records are in {side}: move that file back to {path} to resume "
        "the run from its checkpoint, or move both aside to restart it."
    )


def truncate_torn(path: Path) -> None:
    """Cut a torn last line off (everything after the last newline)."""
    raw = path.read_bytes()
    keep = raw[: raw.rfind(b"\n") + 1]
    write_atomic(path, keep)


def hold_file(path: Path, held: int | None = None) -> int | None:
    """Lock the records file itself (``flock`` on its inode) for as long as the run writes
    it, beside its lock file: a lock file deleted under a running run (``git clean -X``)
    then lets no second writer in. Returns the descriptor that holds the lock (``held``
    where it already holds this file; it is released where the path now names another).

    Raises:
        RunLockedError: another process holds the file.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:  # no file yet (or a link, refused elsewhere): nothing to hold
        return held
    if held is not None and os.fstat(held)[1:3] == os.fstat(fd)[1:3]:
        os.close(fd)
        return held
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise RunLockedError(
            f"{path} is being written by another process, although its lock file "
            f"{path.name}.lock is free (deleted while that run wrote, by git clean -X, say): "
            "wait for that run to finish or stop it before starting this one."
        ) from None
    release_file(held)
    return fd


def release_file(held: int | None) -> None:
    """Let go of :func:`hold_file`'s lock."""
    if held is not None:
        with contextlib.suppress(OSError):
            os.close(held)


def refuse_read_only(path: Path) -> None:
    """A records file its owner made read-only is not written (appended to, or cut where a
    kill tore its last line): the run refuses instead of replacing it."""
    try:
        st = os.stat(path, follow_symlinks=False)
    except FileNotFoundError:
        return
    if stat.S_ISREG(st.st_mode) and not st.st_mode & stat.S_IWUSR:
        raise RecordsError(
            f"{path} is read-only (mode {stat.S_IMODE(st.st_mode):04o}), so its run cannot go "
            f"on writing it: make it writable (chmod u+w {path}) to resume the run, or move "
            "it aside to restart it."
        )


_held: dict[str, int] = {}  # records paths this process holds locks on


@contextlib.contextmanager
def run_lock(records: Path) -> Iterator[None]:
    """Hold the run's exclusive lock for the block (see the module docstring)."""
    lock = records.with_name(records.name + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    key = str(lock.resolve())
    if key in _held:
        raise RunLockedError(
            f"{records} is already being written by this process (pid {os.getpid()}): the "
            "same run twice in one sweep? Give each (variant, seed) once."
        )
    _no_link(lock)
    fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise RunLockedError(
            f"{records} is being written by process {holder}; wait for it to finish or stop "
            "it (two sweeps, or two --out folders sharing one run, must not run one run)."
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _held[key] = fd
    try:
        yield
    finally:
        del _held[key]
        os.close(fd)  # releases the lock


def _relative(records: Path, checkpoint: Path) -> str:
    """Where ``records`` lies seen from ``checkpoint``'s folder: what stays the same when
    the results folder (with its checkpoints) is moved or mounted elsewhere."""
    return os.path.relpath(records.resolve(), checkpoint.parent.resolve())


def save_checkpoint(
    path: Path, state: dict[str, Any], records: Path, lines: list[str], head: bytes = b""
) -> None:
    """Write ``state`` bound to the first ``len(lines)`` episodes of ``records``: their
    digest, the records' path (absolute, and relative to the checkpoint's folder) and the
    lines themselves with the header line ``head``, so that a records file rolled back
    after the checkpoint gets them back at the resume (:func:`restore_lines`)."""
    import torch

    state = dict(
        state,
        records_file=str(records.resolve()),
        records_relative=_relative(records, path),
        records_episodes=len(lines),
        records_digest=digest(lines),
        records_head=head.decode(),
        records_lines=list(lines),
    )
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    write_atomic(path, MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


def load_checkpoint(
    path: Path, records: Path, lines: list[str], head: bytes | None = None
) -> dict[str, Any]:
    """The checkpoint's state, after checking its checksum and that it belongs to these
    records (the same file, here or at the same place relative to the checkpoint; an
    episode count they hold, the same lines). A checkpoint ahead of its records whose
    lines it carries, and of which the records (their header line ``head``, None where the
    file has none) are the start, is returned too: the caller writes them back
    (:func:`restore_lines`).

    Raises:
        RecordsError: naming the file and what to do.
    """
    import torch

    _no_link(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise RecordsError(f"cannot read checkpoint {path}: {exc}.") from None
    magic, _, payload = raw.partition(b"\n")
    fix = f"remove {path} to restart the run from episode 0 (its records say what it did)"
    if not magic.startswith(MAGIC):
        raise RecordsError(
            f"checkpoint {path} is not a checkpoint of this runner (empty, truncated, another "
            f"format or another program's file); {fix}."
        )
    if hashlib.sha256(payload).hexdigest().encode() != magic[len(MAGIC) :]:
        raise RecordsError(f"checkpoint {path} fails its checksum (a damaged file); {fix}.")
    try:
        state = torch.load(io.BytesIO(payload), weights_only=True)
    except Exception as exc:  # a well-formed checksum over an unreadable payload
        raise RecordsError(f"checkpoint {path} does not load ({exc}); {fix}.") from None
    if not isinstance(state, dict) or "records_digest" not in state:
        raise RecordsError(f"checkpoint {path} carries no records binding; {fix}.")
    owner, relative = state["records_file"], state.get("records_relative")
    if owner != str(records.resolve()) and relative != _relative(records, path):
        raise RecordsError(
            f"checkpoint {path} belongs to the records {owner} ({relative or 'no relative path'} "
            f"from its folder), not {records}: two --out folders share one --checkpoints "
            "folder (give this --out its own --checkpoints), or the results folder was moved "
            "without its checkpoints (move them with it, keeping where they lie relative to "
            "each other)."
        )
    k = state["records_episodes"]
    if not isinstance(k, int) or k < 0 or state.get("episode") != k:
        raise RecordsError(f"checkpoint {path} has an invalid episode count {k!r}; {fix}.")
    if k > len(lines) and restorable(state, lines, head):
        return state  # the caller puts the lines back (restore_lines)
    if k > len(lines):
        raise RecordsError(
            f"checkpoint {path} is at episode {k}, but {records} holds {len(lines)} episodes: "
            "the records were deleted, truncated or rolled back. Put the missing lines back "
            f"if you can (from git, say); else remove {path} and run again: the run restarts "
            f"from episode 0 and checks each recomputed episode against the {len(lines)} still "
            "recorded."
        )
    if digest(lines[:k]) != state["records_digest"]:
        raise RecordsError(
            f"checkpoint {path} was written after episodes 0..{k - 1} other than those in "
            f"{records}: the records were edited or replaced."
        )
    return state  # type: ignore[no-any-return]


def restorable(state: dict[str, Any], lines: list[str], head: bytes | None = None) -> bool:
    """Whether ``state`` (a checked checkpoint) carries every episode line it is bound to,
    of which ``lines`` (and the header line ``head``, where the file has one) are the
    start: records rolled back, cut or deleted after the checkpoint, not other records."""
    kept = state.get("records_lines")
    if not isinstance(kept, list) or len(kept) != state["records_episodes"]:
        return False  # a checkpoint of an older format: it holds the digest only
    if digest(kept) != state["records_digest"] or kept[: len(lines)] != lines:
        return False
    return head is None or head == state.get("records_head", "").encode()


def restore_lines(path: Path, state: dict[str, Any]) -> str:
    """Write back the records a checkpoint carries (its header line and episode lines,
    checked by :func:`restorable`); returns what it did, for the log."""
    data = (
        state["records_head"].encode()
        + "".join(ln + "\n" for ln in state["records_lines"]).encode()
    )
    write_atomic(path, data)
    return f"{state['records_episodes']} episode line(s) written back from its checkpoint"


ADDED_LATER = ("conflicts", "one_step_infeasible_steps", "plans")
"""Fields the runner records since some runs were recorded: an episode recomputed by
newer code (``--allow-mixed``) carries one its record lacks, and is the same episode."""


def same_episode(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Two records of one episode agree (every field but the wall-clock time, and the
    fields of :data:`ADDED_LATER` where only one of them has it)."""
    ka = {k: v for k, v in a.items() if k != "wall_time"}
    kb = {k: v for k, v in b.items() if k != "wall_time"}
    for name in ADDED_LATER:
        if (name in ka) != (name in kb):
            ka.pop(name, None)
            kb.pop(name, None)
    return ka == kb
