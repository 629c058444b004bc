"""Resuming an unknown certificate without trusting its file.

A search that runs out of budget leaves undecided boxes; everything else in the region
it decided itself. To resume it, certify must know that the boxes it is handed are the
whole remainder of *this* claim's search, and not a smaller set that a hand-written or
edited file, or another claim's result, claims. So every unknown
:class:`~verify.certify.Certificate` carries:

- ``claim``: the SHA-256 of what the claim is (the margin program as CasADi serialises
  it, which holds the index, the system, the control set, eta and the side conditions;
  the region's bounds; the code of ``verify``);
- ``token``: an HMAC-SHA256 over the claim, the exact undecided boxes and the decided
  fraction, keyed by a secret created once per user (``<cache>/certify.key``, mode 0600; a key
  or folder that others could read, write or plant is refused, :class:`KeyFileError`).

certify issues a token only for the remainder of a search it ran, and resumes only from
a certificate whose claim equals the current one and whose token checks: then "proved"
after a resume covers the whole region. A file written by hand, edited, of another
claim, of another version of the code, or of a finished search is refused.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import logging
import os
import secrets
import stat
from importlib import resources
from pathlib import Path

import casadi as ca
import numpy as np
from numpy.typing import NDArray

KEY_FILE = "certify.key"
log = logging.getLogger("verify.resume")


class ResumeError(ValueError):
    """A resume certificate that cannot be trusted for this claim; the message says why."""


@functools.cache
def code_digest() -> str:
    """SHA-256 of the sources of ``verify`` (Python and C) that decide a claim, read once
    per process (the code the process runs)."""
    h = hashlib.sha256()
    root = resources.files("verify")
    for name in sorted(p.name for p in root.iterdir() if p.name.endswith(".py")):
        h.update(name.encode())
        h.update(root.joinpath(name).read_bytes())
    csrc = root.joinpath("csrc")
    for name in sorted(p.name for p in csrc.iterdir() if p.name.endswith(".c")):
        h.update(name.encode())
        h.update(csrc.joinpath(name).read_bytes())
    return h.hexdigest()


def claim_digest(fn: ca.Function, lo: NDArray[np.float64], hi: NDArray[np.float64]) -> str:
    """What the claim is, as one digest (see the module docstring)."""
    h = hashlib.sha256()
    h.update(fn.serialize().encode())
    h.update(np.ascontiguousarray(lo, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(hi, dtype=np.float64).tobytes())
    h.update(code_digest().encode())
    return h.hexdigest()


class KeyFileError(ResumeError):
    """The certify key, or its folder, cannot be trusted; the message says why and how to
    fix it."""


def _refuse(path: Path, why: str, fix: str) -> KeyFileError:
    return KeyFileError(
        f"the certify key {path} {why}, so someone else could forge a certificate that "
        f"resumes to 'proved'; {fix}"
    )


def _check_key(path: Path, st: os.stat_result) -> None:
    """As strict as the compile cache is with its libraries: a regular file of this user's,
    read and written by nobody else (mode 0600)."""
    if not stat.S_ISREG(st.st_mode):
        raise _refuse(path, "is not a regular file", f"remove it (a new key is made): rm {path}")
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        raise _refuse(
            path,
            f"is owned by uid {st.st_uid}, not by you (uid {os.geteuid()})",
            f"remove it (a new key is made, and results issued with it no longer resume): "
            f"rm {path}",
        )
    if st.st_mode & 0o077:
        raise _refuse(
            path,
            f"can be read or written by group or others (mode {stat.S_IMODE(st.st_mode):04o})",
            f"remove it (a new key is made, and results issued with it no longer resume): "
            f"rm {path}; `chmod 600` is not enough once others may have read it",
        )


def key_path() -> Path:
    """Where the certify key lives: ``certify.key`` in the compile cache folder."""
    from safefilter.cache import default_cache_dir

    return Path(default_cache_dir()) / KEY_FILE


def _key() -> bytes:
    """The secret that vouches for resumable results, made on first use. The folder must
    pass the compile cache's checks (this user's, no link, writable by nobody else) and
    the key must be this user's regular file of mode 0600 and 32 bytes, read without
    following a link; :class:`KeyFileError` otherwise."""
    from safefilter.cache import check_private
    from safefilter.errors import CodegenError

    path = key_path()
    folder = path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        check_private(folder)
    except CodegenError as exc:
        raise KeyFileError(f"the certify key's folder is refused: {exc}") from exc
    except OSError as exc:
        raise KeyFileError(
            f"cannot create the certify key's folder {folder}: {exc.strerror or exc}; set "
            "SAFEFILTER_CACHE to a directory of your own."
        ) from exc
    nofollow = getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | nofollow, 0o600)
    except FileExistsError:
        pass
    else:
        with os.fdopen(fd, "wb") as f:
            f.write(secrets.token_bytes(32))
    try:
        fd = os.open(path, os.O_RDONLY | nofollow)
    except OSError as exc:  # ELOOP: a symbolic link
        if os.path.islink(path):
            raise _refuse(path, "is a symbolic link", f"remove it: rm {path}") from exc
        raise KeyFileError(f"cannot read the certify key {path}: {exc.strerror or exc}.") from exc
    try:
        _check_key(path, os.fstat(fd))
        key = os.read(fd, 33)
    finally:
        os.close(fd)
    if len(key) != 32:
        raise KeyFileError(
            f"{path} is not a certify key (32 bytes); remove it to make a new one: rm {path}"
        )
    return key


def issue(
    claim: str,
    boxes: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    decided: float,
) -> str:
    """The token of an unknown result certify issues; "" (the result is still returned,
    but cannot be resumed) where the key is refused, with a warning that says why."""
    try:
        return token(claim, boxes, decided)
    except KeyFileError as exc:
        log.warning("this unknown result cannot be resumed: %s", exc)
        return ""


def token(
    claim: str,
    boxes: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
    decided: float,
) -> str:
    """The HMAC that vouches for ``boxes`` being the whole remainder of ``claim``."""
    mac = hmac.new(_key(), claim.encode(), hashlib.sha256)
    mac.update(np.float64(decided).tobytes())
    for lo, hi in boxes:
        mac.update(np.ascontiguousarray(lo, dtype=np.float64).tobytes())
        mac.update(np.ascontiguousarray(hi, dtype=np.float64).tobytes())
    return mac.hexdigest()


def check(
    certificate: object, claim: str, n_dims: int, lo: NDArray, hi: NDArray
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """The undecided boxes of ``certificate`` (their ``lo`` and ``hi`` rows) and the
    fraction it had decided, once it is checked that it may be resumed for ``claim``;
    :class:`ResumeError` otherwise."""
    status = getattr(certificate, "status", None)
    if status is None or not hasattr(certificate, "undecided"):
        raise ResumeError(
            f"resume_from must be the Certificate of an unknown result of this claim (or "
            f"python -m verify certify --json output); got {type(certificate).__name__}."
        )
    if status != "unknown":
        raise ResumeError(
            f"the result to resume is {status!r}: only an unknown result has boxes left; "
            "a finished one is its own answer."
        )
    if getattr(certificate, "claim", None) != claim:
        raise ResumeError(
            "the result to resume is of another claim (index, system, control set, eta, "
            "side conditions, region or code version differ): certify this claim afresh."
        )
    boxes = certificate.undecided  # type: ignore[attr-defined]
    if not boxes:
        raise ResumeError("the result to resume has no undecided boxes; it is not unknown.")
    for i, (blo, bhi) in enumerate(boxes):
        blo, bhi = np.asarray(blo, dtype=float), np.asarray(bhi, dtype=float)
        if blo.shape != (n_dims,) or bhi.shape != (n_dims,):
            raise ResumeError(f"undecided box {i} has shape {blo.shape}, not ({n_dims},).")
        if not (np.all(np.isfinite(blo)) and np.all(np.isfinite(bhi))):
            raise ResumeError(f"undecided box {i} has non-finite bounds.")
        if np.any(blo < lo) or np.any(bhi > hi) or np.any(blo > bhi):
            raise ResumeError(f"undecided box {i} lies outside the region (or has lo > hi).")
    want = token(claim, boxes, float(certificate.proved_fraction))  # type: ignore[attr-defined]
    if not hmac.compare_digest(want, str(getattr(certificate, "token", ""))):
        raise ResumeError(
            "the result to resume does not carry a valid token: it was not written by "
            "certify for this claim on this account, or it was edited since. Certify afresh."
        )
    rows = [(np.asarray(b[0], dtype=float), np.asarray(b[1], dtype=float)) for b in boxes]
    return (
        np.array([b[0] for b in rows]),
        np.array([b[1] for b in rows]),
        float(
            certificate.proved_fraction  # type: ignore[attr-defined]
        ),
    )
