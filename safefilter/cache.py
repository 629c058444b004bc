"""The compile cache: a code-loading path that loads only what this user built.

Libraries live in ``$SAFEFILTER_CACHE``, else ``$XDG_CACHE_HOME/safefilter``, else
``~/.cache/safefilter``. The directory is created ``0700``; it, every library and every
checksum file must be owned by the current user and writable by nobody else, or the
cache refuses to use them (:class:`~safefilter.errors.CodegenError` naming the path and
the fix). An entry is keyed by the SHA-256 of the complete C source, the compiler and
its flags; it is rebuilt when its checksum does not match, and a library whose checksum
matches but which does not load or does not report the build fingerprint it was asked
for (its slots, sizes and source hash) is never used. Builds and look-ups of one key
hold a file lock, so concurrent compiles never see half of an entry, and a build's
temporary directory is removed afterwards (or, after a killed build, by the next build).
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import logging
import os
import shlex
import shutil
import stat
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from .errors import CodegenError, CompileFailedError, CompilerNotFoundError

log = logging.getLogger("safefilter.cache")

CFLAGS = ("-O2", "-shared", "-fPIC", "-std=c99")
_BUILD_PREFIX = ".build-"
_FIX = "set SAFEFILTER_CACHE to a directory of your own"


def default_cache_dir() -> Path:
    """``$SAFEFILTER_CACHE``, else ``$XDG_CACHE_HOME/safefilter``, else ``~/.cache/safefilter``."""
    env = os.environ.get("SAFEFILTER_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg and os.path.isabs(xdg):  # the XDG spec ignores a relative path
        return Path(xdg) / "safefilter"
    try:
        return Path.home() / ".cache" / "safefilter"
    except (RuntimeError, KeyError) as exc:
        raise CodegenError(
            f"cannot find a compile cache: HOME is unset and the user has no home directory "
            f"({exc}); {_FIX} (or XDG_CACHE_HOME), e.g. SAFEFILTER_CACHE=/tmp/$USER-safefilter."
        ) from exc


def compiler_command() -> list[str]:
    """The C compiler as a command: ``$CC`` split as a shell would (``CC='gcc
    -ffp-contract=off'`` is a compiler and a flag), else the first of cc, gcc, clang on
    PATH. A ``$CC`` whose compiler is not found is an error, never replaced by another."""
    env = os.environ.get("CC", "").strip()
    if env:
        try:
            words = shlex.split(env)
        except ValueError as exc:
            raise CompilerNotFoundError(f"CC={env!r} is not a command ({exc}).") from exc
        if not shutil.which(words[0]):
            raise CompilerNotFoundError(
                f"CC={env!r} names the compiler {words[0]!r}, which is not on PATH: set CC to "
                "an installed compiler (with flags if you like, CC='gcc -O2'), or unset it "
                "to use the first of cc, gcc and clang."
            )
        return words
    for cand in ("cc", "gcc", "clang"):
        if shutil.which(cand):
            return [cand]
    raise CompilerNotFoundError(
        "no C compiler found (looked for $CC, cc, gcc and clang on PATH). Install one "
        "(e.g. `apt-get install gcc`) or set CC, or keep using the uncompiled filter: "
        "call the filter itself instead of filter.compile()."
    )


def find_compiler() -> str:
    """The C compiler command (:func:`compiler_command`) as one string."""
    return shlex.join(compiler_command())


def compiler_id(cc: str) -> str:
    """The first line of ``cc --version`` (``cc`` a compiler's name or path)."""
    return _compiler_id(cc)


def _compiler_id(cc: str) -> str:
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
        return out.stdout.splitlines()[0] if out.stdout else cc
    except (OSError, subprocess.SubprocessError) as exc:
        raise CodegenError(f"cannot run the C compiler {cc!r}: {exc}") from exc


def check_private(path: Path) -> None:
    """Refuse a path that is a symlink, not owned by this user, or group/other-writable."""
    if not hasattr(os, "geteuid"):  # no POSIX ownership to check (Windows)
        return
    st = os.lstat(path)
    if stat.S_ISLNK(st.st_mode):
        raise CodegenError(
            f"the compile cache entry {path} is a symbolic link; remove it or {_FIX}."
        )
    if st.st_uid != os.geteuid():
        raise CodegenError(
            f"the compile cache path {path} is owned by uid {st.st_uid}, not by you "
            f"(uid {os.geteuid()}), so it may hold code you did not build; remove it or {_FIX}."
        )
    if st.st_mode & 0o022:
        raise CodegenError(
            f"the compile cache path {path} is writable by group or others (mode "
            f"{stat.S_IMODE(st.st_mode):04o}), so others could plant code in it; run "
            f"`chmod go-w {path}` (a cache directory should be 0700) or {_FIX}."
        )


def _prepare(cache: Path) -> None:
    try:
        cache.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise CodegenError(
            f"cannot create the compile cache directory {cache}: {exc.strerror or exc}; {_FIX}."
        ) from exc
    if not cache.is_dir():
        raise CodegenError(f"the compile cache {cache} is not a directory; {_FIX}.")
    check_private(cache)


def _sweep_stale_builds(cache: Path) -> None:
    """Remove the temporary directories of builds whose process is gone (killed builds)."""
    for entry in cache.glob(_BUILD_PREFIX + "*"):
        try:
            pid = int(entry.name[len(_BUILD_PREFIX) :].split("-", 1)[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(entry, ignore_errors=True)
        except (ValueError, OSError):
            continue


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    try:
        import fcntl
    except ImportError:  # no advisory locks on this platform
        yield
        return
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o600)
    except OSError as exc:
        raise CodegenError(f"cannot create the lock file {path}: {exc.strerror}; {_FIX}.") from exc
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _cached(lib: Path, meta: Path) -> bool:
    """True for a complete, private entry whose checksum matches; False to rebuild."""
    if not (lib.exists() and meta.exists()):
        return False
    check_private(lib)
    check_private(meta)
    try:
        expected = json.loads(meta.read_text())["sha256"]
    except (ValueError, KeyError, TypeError, OSError):
        expected = None
    if expected == _sha256(lib):
        return True
    log.warning("cached library %s failed its checksum; rebuilding it", lib)
    return False


def build_library(
    source: str, cache_dir: Path | None = None, flags: tuple[str, ...] = CFLAGS
) -> tuple[Path, bool]:
    """Compile ``source`` with ``flags`` into the cache (or reuse a verified cached object).

    Returns ``(path, cache_hit)``.
    """
    command = compiler_command()
    cc = shlex.join(command)
    key = hashlib.sha256(
        "\n".join([source, cc, _compiler_id(command[0]), " ".join(flags)]).encode()
    ).hexdigest()[:32]
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    _prepare(cache)
    lib, meta = cache / f"sf_{key}.so", cache / f"sf_{key}.json"
    with _locked(cache / f"sf_{key}.lock"):
        if _cached(lib, meta):
            return lib, True
        _sweep_stale_builds(cache)
        try:
            tmp = Path(tempfile.mkdtemp(prefix=f"{_BUILD_PREFIX}{os.getpid()}-", dir=cache))
        except OSError as exc:
            raise CodegenError(
                f"cannot write to the compile cache {cache}: {exc.strerror or exc}; {_FIX}."
            ) from exc
        try:
            src, out, side = tmp / "sf.c", tmp / "sf.so", tmp / "sf.json"
            src.write_text(source)
            proc = subprocess.run(
                [*command, *flags, "-o", str(out), str(src), "-lm"],
                capture_output=True,
                text=True,
            )
            if proc.returncode != 0:
                raise CompileFailedError(
                    f"the C compiler {cc!r} failed on the generated code:\n"
                    f"{proc.stderr[-2000:]}\nPlease report this; meanwhile use the uncompiled "
                    "filter (or the NumPy world)."
                )
            os.chmod(out, 0o700)
            side.write_text(json.dumps({"sha256": _sha256(out), "cc": cc}))
            os.chmod(side, 0o600)
            os.replace(out, lib)
            os.replace(side, meta)
        except OSError as exc:
            raise CodegenError(
                f"cannot write to the compile cache {cache}: {exc.strerror or exc}; {_FIX}."
            ) from exc
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return lib, False


def open_library(path: Path, symbol: str, fingerprint: str) -> ctypes.CDLL:
    """Load ``path`` and check that ``symbol()`` reports ``fingerprint``, else refuse it."""
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as exc:
        raise CodegenError(
            f"the compiled library {path} does not load ({exc}); it was not written by this "
            f"build. Delete it (`rm {path}`) or {_FIX}."
        ) from exc
    try:
        fn = getattr(lib, symbol)
    except AttributeError:
        fn = None
    reported = None
    if fn is not None:
        fn.restype, fn.argtypes = ctypes.c_char_p, []
        reported = fn()
    if reported is None or reported.decode(errors="replace") != fingerprint:
        raise CodegenError(
            f"the compiled library {path} reports the build {reported!r}, not the one asked "
            f"for ({fingerprint!r}); it was not written by this build and is not used. "
            f"Delete it (`rm {path}`) or {_FIX}."
        )
    return lib


def fingerprint(kind: str, fields: dict[str, object], body: str) -> str:
    """The build fingerprint a library must report: what it was built for and a source hash."""
    parts = " ".join(f"{k}={v}" for k, v in fields.items())
    return f"{kind} {parts} src={hashlib.sha256(body.encode()).hexdigest()[:32]}"
