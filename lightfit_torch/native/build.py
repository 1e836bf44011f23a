"""Building and loading the compiled library: compiling the C sources of this folder, the cache
directories, trusting a cached library, loading it with :mod:`ctypes` and declaring its entry
points (the bindings that call them are :mod:`lightfit_torch.native.kernels`).

The sources are compiled with the system C compiler (``$CC``, else ``cc``) into one library in
a private cache directory, once per source, compiler flags and CPU (the code is tuned to the
CPU it is built on), then loaded with :mod:`ctypes`, which releases the GIL during the call:
Python threads solve their blocks side by side. The directories, in order: ``$LIGHTFIT_CACHE``
(else ``$XDG_CACHE_HOME/lightfit``, else ``~/.cache/lightfit``), then ``$TMPDIR/lightfit-<uid>``
(for a read-only home). Loading a shared library runs its code, so a directory is used only
if it is a real directory (not a symlink) owned by this user that neither group nor others
can write, and a library only if it is a regular file (not a symlink) with the same owner and
modes; a directory this module creates gets mode 0700. A directory that fails is skipped (in
place of the temporary one, a fresh ``mkdtemp`` directory for this process), a library that
fails is ignored and built again. ``$LIGHTFIT_LIBRARY`` names a library to load instead of
building one (the sanitizer build of the tests), under the same checks;
``$LIGHTFIT_NATIVE_CFLAGS`` adds compiler flags (the tests' strict build: part of the name).

Where no compiler works, or with ``LIGHTFIT_NATIVE=0``, :func:`available` is false and
:func:`unavailable_reason` says why (a ``RuntimeWarning`` says it once per process).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import stat
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

from lightfit_torch.limits import MAX_LIGHTS

__all__ = [
    "FLAGS",
    "SOURCE",
    "SOURCES",
    "TUNING",
    "available",
    "built",
    "needs_build",
    "required",
    "unavailable_reason",
]

SOURCE = Path(__file__).with_name("projected.c")
# Every source of the library, compiled together.
SOURCES = (SOURCE, *(Path(__file__).with_name(name) for name in ("probe.c", "sizes.c", "shade.c")))
# Reassociation lets the compiler vectorise the dot products, and contraction fuse their
# multiply-adds (which ISO C mode leaves apart: 25 % of an evaluation); NaN and infinity keep
# their IEEE meaning (no -ffinite-math-only): failed solves are detected by their NaNs.
# The kernel's stack scratch is sized for the package's one light limit, passed rather than
# copied (projected.c refuses to compile without it).
FLAGS = (
    "-O3", "-std=c99", "-shared", "-fPIC", "-ffp-contract=fast",
    "-fno-math-errno", "-fno-trapping-math", "-fno-signed-zeros", "-fassociative-math",
    f"-DLF_MAX_LIGHTS={MAX_LIGHTS}",
)  # fmt: skip
# Tuned to the CPU it is built on; on x86-64 also the widest vectors the CPU has (GCC keeps
# auto-vectorised loops to 256 bits by default: 8 % of an evaluation on AVX-512).
TUNING = ("-march=native",) + (
    ("-mprefer-vector-width=512",) if platform.machine().lower() in ("x86_64", "amd64") else ()
)

_lock = threading.Lock()
# "library": the loaded kernel or None; "path": where it was loaded from; "reason": why it is
# unavailable (None when loaded); "scratch": this process's mkdtemp directory, once made.
_loaded: dict[str, object] = {}
_warned = False  # the fallback warning, at most once per process


def _cpu_signature() -> str:
    """What the compiled code depends on: machine, and on Linux the CPU's feature flags."""
    signature = platform.machine() + platform.processor()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as info:
            for line in info:
                if line.startswith(("flags", "Features", "model name")):
                    signature += line
                    if line.startswith(("flags", "Features")):
                        break
    except OSError:
        pass
    return signature


def _extra_flags() -> tuple[str, ...]:
    """``$LIGHTFIT_NATIVE_CFLAGS``: flags added to the build (the tests' strict build), part of
    the library's name like every other flag."""
    return tuple(os.environ.get("LIGHTFIT_NATIVE_CFLAGS", "").split())


# --- where a library may come from -----------------------------------------------------------


def _owned(info: os.stat_result) -> bool:
    """Owned by this user and writable by no one else (group and others)."""
    uid = os.getuid() if hasattr(os, "getuid") else None
    return (uid is None or info.st_uid == uid) and not info.st_mode & (stat.S_IWGRP | stat.S_IWOTH)


def _private_directory(directory: Path) -> bool:
    """Whether ``directory`` is one to load code from: a directory itself (``lstat``: not a
    symlink, whose target anyone might have made), this user's, that no one else can write
    (who could otherwise put or swap a library in it)."""
    try:
        info = os.lstat(directory)
    except OSError:
        return False
    return stat.S_ISDIR(info.st_mode) and _owned(info)


def _trusted_library(path: Path) -> bool:
    """Whether ``path`` is a library to load: a regular file (not a symlink), this user's, that
    no one else can write. Checked again on the open descriptor when loading."""
    try:
        info = os.lstat(path)
    except OSError:
        return False
    return stat.S_ISREG(info.st_mode) and _owned(info)


def _make_private(directory: Path) -> bool:
    """Create ``directory`` (mode 0700; its parents as the umask says) unless it exists;
    whether it is private afterwards. The mode is set again after creation (a umask can take
    bits away) and checked, with the owner, since it may have existed before."""
    if not os.path.lexists(directory):
        try:
            directory.parent.mkdir(parents=True, exist_ok=True)
            os.mkdir(directory, 0o700)
            os.chmod(directory, 0o700)
        except FileExistsError:  # made at the same moment by another process: checked below
            pass
        except OSError:
            return False
    return _private_directory(directory)


def _scratch_directory() -> Path:
    """This process's own temporary directory (``mkdtemp``: 0700, a fresh name), for when the
    shared temporary one is missing its checks."""
    if "scratch" not in _loaded:
        _loaded["scratch"] = Path(tempfile.mkdtemp(prefix="lightfit-"))
    return _loaded["scratch"]  # type: ignore[return-value]


def _cache_dirs() -> list[Path]:
    """Where the library is looked for and built, in order: $LIGHTFIT_CACHE, else the user's
    cache directory; then a per-user temporary one (for a read-only home, or a cache directory
    that fails the checks)."""
    if os.environ.get("LIGHTFIT_CACHE"):
        first = Path(os.environ["LIGHTFIT_CACHE"])
    else:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        first = Path(base) / "lightfit"
    user = os.getuid() if hasattr(os, "getuid") else "user"
    return [first, Path(tempfile.gettempdir()) / f"lightfit-{user}"]


def _compiler() -> str:
    return os.environ.get("CC") or "cc"


def _library_name() -> str:
    """The library's file name: a digest of the sources, the compiler, its flags and the CPU."""
    key = repr((_compiler(), FLAGS, TUNING, _extra_flags(), _cpu_signature())).encode()
    digest = hashlib.sha256(b"".join(source.read_bytes() for source in SOURCES) + key)
    return f"projected-{digest.hexdigest()[:16]}.so"


def _disabled() -> bool:
    return os.environ.get("LIGHTFIT_NATIVE", "1") == "0"


def _cached() -> Path | None:
    """A library built before that passes the checks, in a directory that does, if any."""
    name = _library_name()
    for directory in _cache_dirs() + ([_loaded["scratch"]] if "scratch" in _loaded else []):
        if _private_directory(directory) and _trusted_library(directory / name):
            return directory / name
    return None


def needs_build() -> bool:
    """Whether the next use will compile the library (none loaded, none cached that passes the
    checks, none named, not disabled): the command line says so before the compile."""
    if "library" in _loaded or _disabled() or os.environ.get("LIGHTFIT_LIBRARY"):
        return False
    return _cached() is None


def _compile(compiler: str, directory: Path, target: Path) -> None:
    """Compile the sources into ``target`` in the private ``directory``, under a temporary name
    there then renamed (``os.replace``, which also replaces a rejected file or symlink at that
    name): processes building at once never load a half-written library."""
    handle, temporary = tempfile.mkstemp(suffix=".so.tmp", dir=directory)
    os.close(handle)
    try:
        # Without the tuning where the compiler refuses it (some clang builds): the baseline
        # vectors of the architecture, the same solver.
        reasons = []
        for flags in (FLAGS + TUNING, FLAGS):
            sources = [str(source) for source in SOURCES]
            command = [compiler, *flags, *_extra_flags(), *sources, "-o", temporary, "-lm"]
            done = subprocess.run(command, capture_output=True, text=True, timeout=600)
            if done.returncode == 0:
                break
            reasons.append((done.stderr.strip().splitlines() or ["failed"])[-1])
        else:
            raise RuntimeError(f"{compiler} failed: {reasons[0]}")
        os.chmod(temporary, 0o700)  # the linker's mode follows the umask
        os.replace(temporary, target)
    finally:
        if os.path.lexists(temporary):
            os.unlink(temporary)


def _build() -> Path:
    """A library that passes the checks: the cached one, else one compiled now into the first
    private directory that takes it. Raises OSError or RuntimeError."""
    cached = _cached()
    if cached is not None:  # built before, here or by another machine of the same CPU
        return cached
    compiler, name = _compiler(), _library_name()
    if shutil.which(compiler) is None:
        raise RuntimeError(f"no C compiler ({compiler!r} not found)")
    first, shared_temporary = _cache_dirs()
    failure: Exception | None = None
    for directory in (first, shared_temporary, None):
        try:
            if directory is None:  # the shared temporary one failed its checks: a fresh one
                directory = _scratch_directory()
            elif not _make_private(directory):
                failure = OSError(f"{directory} is not a private directory of this user")
                continue
            _compile(compiler, directory, directory / name)
            return directory / name
        except OSError as error:  # not writable: try the next directory
            failure = error
    raise OSError(f"cannot write the compiled solver: {failure}")


def _open(path: Path) -> ctypes.CDLL:
    """Load the library at ``path`` after checking its directory and the file itself: the open
    descriptor (no symlink followed) is checked and, where /proc names it, loaded, so the file
    checked is the file loaded."""
    if not _private_directory(path.parent):
        raise OSError(f"{path.parent} is not a private directory of this user")
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        handle = os.open(path, flags)
    except OSError as error:  # a symlink (ELOOP under O_NOFOLLOW), or gone
        raise OSError(f"cannot open {path} safely: {error.strerror}") from None
    try:
        info = os.fstat(handle)
        if not (stat.S_ISREG(info.st_mode) and _owned(info)):
            raise OSError(f"{path} is not a regular file of this user that only it can write")
        by_handle = f"/proc/self/fd/{handle}"
        library = ctypes.CDLL(by_handle if os.path.exists(by_handle) else str(path))
    finally:
        os.close(handle)
    _declare(library)
    return library


def _declare(library: ctypes.CDLL) -> None:
    """Every entry point's arguments (each returns an int status)."""
    i32, i64, f64, pointer = ctypes.c_int32, ctypes.c_int64, ctypes.c_double, ctypes.c_void_p
    signatures = {
        "lf_run_lm": [
            i64, i32, i32, i64, pointer, pointer, pointer, f64, i32, i32, f64, pointer,
            pointer, pointer, pointer, pointer, pointer, pointer,
        ],
        "lf_linearize": [
            i64, i32, i32, i64, pointer, pointer, pointer, f64, i32,
            pointer, pointer, pointer, pointer, pointer,
        ],
        "lf_first_lobes": [i64, i32, i32, pointer, pointer, pointer],
        "lf_greedy_lobes": [i64, i32, i32, i32, i64, f64, i32, *[pointer] * 9],
        "lf_moments": [
            i64, i32, i32, pointer, i32, i32, i32, i32, pointer, pointer, pointer, pointer, i32,
            i32, pointer,
        ],
        "lf_box_sums": [i32, i32, pointer, pointer, pointer, i32, i32, pointer],
        "lf_sketch_sizes": [
            i32, i32, pointer, pointer, pointer, f64, i32, pointer, f64, f64, f64, f64, f64,
            f64, pointer,
        ],
        "lf_shade_errors": [i64, i32, i32, i64, *[pointer] * 5, f64, pointer],
        "lf_probe": [
            i64, i32, i32, pointer, pointer, pointer, i32, pointer, pointer, i64, pointer,
            pointer, i64, pointer, pointer, i64, pointer, pointer, pointer,
        ],
    }  # fmt: skip
    for name, arguments in signatures.items():
        entry = getattr(library, name)
        entry.restype, entry.argtypes = ctypes.c_int, arguments


def _library() -> ctypes.CDLL | None:
    global _warned
    with _lock:
        if "library" not in _loaded:
            library, reason = None, None
            if _disabled():
                reason = "disabled by LIGHTFIT_NATIVE=0"
            else:
                try:
                    named = os.environ.get("LIGHTFIT_LIBRARY")
                    path = Path(named) if named else _build()
                    library = _open(path)
                    _loaded["path"] = path
                except (OSError, RuntimeError, subprocess.SubprocessError) as error:
                    message = str(error).splitlines()[0] if str(error) else type(error).__name__
                    reason = f"compiled solver unavailable ({message})"
                    if not _warned:
                        _warned = True
                        warnings.warn(
                            f"lightfit: {reason}; using the torch backend, which is several "
                            "times slower",
                            RuntimeWarning,
                            stacklevel=3,
                        )
            _loaded["library"], _loaded["reason"] = library, reason
        return _loaded["library"]  # type: ignore[return-value]


def available() -> bool:
    """Whether the compiled solver can be used (built and loaded now if need be)."""
    return _library() is not None


def built() -> bool:
    """Whether the library is loaded, or can be without compiling (cached, or named by
    ``$LIGHTFIT_LIBRARY``), and loads it then. The probe step uses ``native.probe`` only then: it
    runs in reader processes, which should not each compile the library."""
    with _lock:
        if "library" in _loaded:
            return _loaded["library"] is not None
    if _disabled() or not (os.environ.get("LIGHTFIT_LIBRARY") or _cached() is not None):
        return False
    return _library() is not None


def unavailable_reason() -> str | None:
    """Why the compiled solver cannot be used (no compiler, disabled by ``LIGHTFIT_NATIVE=0``,
    the build failed, ...), or None where it can (built and loaded now if need be)."""
    if _library() is not None:
        return None
    return str(_loaded.get("reason") or "compiled solver unavailable")


def required() -> ctypes.CDLL:
    """The loaded library (built and loaded now if need be), for the bindings to call.

    Raises:
        RuntimeError: it cannot be used, with :func:`unavailable_reason` as the message.
    """
    library = _library()
    if library is None:
        raise RuntimeError(unavailable_reason())
    return library
