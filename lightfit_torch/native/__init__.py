"""The fused solver kernel (``projected.c``), compiled on first use and cached per machine.

``projected.c`` is :mod:`lightfit_torch.projected` written out for one problem at a time: the
same variable-projection Levenberg-Marquardt (non-negative linear solve, Kaufman's
Gauss-Newton matrix, the ``decide`` rule), with a problem's working set kept in cache instead
of passed through ~1500 tensor operations per iteration. The cost and the linear solve are
double precision; the products that only make the gradient and the Gauss-Newton matrix are
single (the head of ``projected.c`` says why). The torch solver stays the reference;
``tests/test_native.py`` checks the two against each other.

The source is compiled with the system C compiler (``$CC``, else ``cc``; about 10 s) into
``$LIGHTFIT_CACHE`` (default ``~/.cache/lightfit``, else a per-user temporary directory), once
per source, compiler flags and CPU (the code is tuned to the CPU it is built on), then loaded
with :mod:`ctypes`, which releases the GIL during the call: Python threads solve their blocks
side by side. Where no compiler works, or with ``LIGHTFIT_NATIVE=0``, :func:`available` is
false and ``fit_lights`` uses the torch solver (a one-line warning says why, once).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import torch

__all__ = ["available", "evaluate", "greedy", "needs_build", "solve"]

SOURCE = Path(__file__).with_name("projected.c")
# Reassociation lets the compiler vectorise the dot products, and contraction fuse their
# multiply-adds (which ISO C mode leaves apart: 25 % of an evaluation); NaN and infinity keep
# their IEEE meaning (no -ffinite-math-only): failed solves are detected by their NaNs.
FLAGS = (
    "-O3", "-std=c99", "-shared", "-fPIC", "-ffp-contract=fast",
    "-fno-math-errno", "-fno-trapping-math", "-fno-signed-zeros", "-fassociative-math",
)  # fmt: skip
# Tuned to the CPU it is built on; on x86-64 also the widest vectors the CPU has (GCC keeps
# auto-vectorised loops to 256 bits by default: 8 % of an evaluation on AVX-512).
TUNING = ("-march=native",) + (
    ("-mprefer-vector-width=512",) if platform.machine().lower() in ("x86_64", "amd64") else ()
)

_lock = threading.Lock()
_loaded: dict[str, object] = {}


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


def _cache_dirs() -> list[Path]:
    """Where the library is built, in order: $LIGHTFIT_CACHE, else the user's cache directory,
    then a per-user temporary one (for a read-only home)."""
    if os.environ.get("LIGHTFIT_CACHE"):
        return [Path(os.environ["LIGHTFIT_CACHE"])]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    user = getattr(os, "getuid", lambda: "user")()
    return [Path(base) / "lightfit", Path(tempfile.gettempdir()) / f"lightfit-{user}"]


def _compile(compiler: str, directory: Path, target: Path) -> None:
    """Compile the source into ``target``, under a temporary name then renamed: processes
    building at once never load a half-written library."""
    handle, temporary = tempfile.mkstemp(suffix=".so", dir=directory)
    os.close(handle)
    try:
        # Without the tuning where the compiler refuses it (some clang builds): the baseline
        # vectors of the architecture, the same solver.
        reasons = []
        for flags in (FLAGS + TUNING, FLAGS):
            command = [compiler, *flags, str(SOURCE), "-o", temporary, "-lm"]
            done = subprocess.run(command, capture_output=True, text=True, timeout=300)
            if done.returncode == 0:
                break
            reasons.append((done.stderr.strip().splitlines() or ["failed"])[-1])
        else:
            raise RuntimeError(f"{compiler} failed: {reasons[0]}")
        os.replace(temporary, target)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)


def _compiler() -> str:
    return os.environ.get("CC") or "cc"


def _library_name() -> str:
    """The library's file name: a digest of the source, the compiler, its flags and the CPU."""
    key = repr((_compiler(), FLAGS, TUNING, _cpu_signature())).encode()
    return f"projected-{hashlib.sha256(SOURCE.read_bytes() + key).hexdigest()[:16]}.so"


def _disabled() -> bool:
    return os.environ.get("LIGHTFIT_NATIVE", "1") == "0"


def needs_build() -> bool:
    """Whether the next use will compile the library (none loaded, none cached, not disabled):
    the command line says so before the ~10 s that takes."""
    if "library" in _loaded or _disabled():
        return False
    name = _library_name()
    return not any((d / name).exists() for d in _cache_dirs())


def _build() -> ctypes.CDLL:
    """Compile (unless cached) and load the kernel; raises OSError or RuntimeError."""
    compiler, name = _compiler(), _library_name()
    directories = _cache_dirs()
    built = [d / name for d in directories if (d / name).exists()]
    if built:  # built before, here or by another machine of the same CPU sharing the cache
        target = built[0]
    else:
        if shutil.which(compiler) is None:
            raise RuntimeError(f"no C compiler ({compiler!r} not found)")
        target, failure = None, None
        for directory in directories:
            try:
                directory.mkdir(parents=True, exist_ok=True)
                _compile(compiler, directory, directory / name)
                target = directory / name
                break
            except OSError as error:  # not writable: try the next directory
                failure = error
        if target is None:
            raise OSError(f"cannot write the compiled solver: {failure}")
    library = ctypes.CDLL(str(target))
    pointer = ctypes.c_void_p
    library.lf_solve.restype = ctypes.c_int
    library.lf_solve.argtypes = [
        ctypes.c_int64, ctypes.c_int32, ctypes.c_int32, pointer, pointer, pointer,
        ctypes.c_double, ctypes.c_int32, ctypes.c_int32, ctypes.c_double,
        pointer, pointer, pointer, pointer, pointer, pointer,
    ]  # fmt: skip
    library.lf_evaluate.restype = ctypes.c_int
    library.lf_evaluate.argtypes = [
        ctypes.c_int64, ctypes.c_int32, ctypes.c_int32, pointer, pointer, pointer,
        ctypes.c_double, ctypes.c_int32, pointer, pointer, pointer, pointer, pointer,
    ]  # fmt: skip
    library.lf_firsts.restype = ctypes.c_int
    library.lf_firsts.argtypes = [ctypes.c_int64, ctypes.c_int32, ctypes.c_int32, *[pointer] * 3]
    library.lf_greedy.restype = ctypes.c_int
    library.lf_greedy.argtypes = [
        ctypes.c_int64, ctypes.c_int32, ctypes.c_int32, ctypes.c_int32, ctypes.c_double,
        ctypes.c_int32, *[pointer] * 9,
    ]  # fmt: skip
    return library


def _library() -> ctypes.CDLL | None:
    with _lock:
        if "library" not in _loaded:
            library = None
            if not _disabled():
                try:
                    library = _build()
                except (OSError, RuntimeError, subprocess.SubprocessError) as error:
                    message = str(error).splitlines()[0] if str(error) else type(error).__name__
                    warnings.warn(
                        f"lightfit: compiled solver unavailable ({message}); using the torch "
                        "solver, which is several times slower",
                        RuntimeWarning,
                        stacklevel=3,
                    )
            _loaded["library"] = library
        return _loaded["library"]


def available() -> bool:
    """Whether the compiled solver can be used (built and loaded now if need be)."""
    return _library() is not None


def _required() -> ctypes.CDLL:
    library = _library()
    if library is None:
        raise RuntimeError("the compiled solver is not available")
    return library


def _check(status: int) -> None:
    if status != 0:
        raise MemoryError("the compiled solver ran out of memory")


def _arguments(normals, targets, which, directions):
    """The library and the arguments as contiguous float64 / int64 CPU copies, checked."""
    library = _required()
    cpu = torch.device("cpu")
    normals = normals.to(cpu, torch.float64).contiguous()
    targets = targets.to(cpu, torch.float64).contiguous()
    which = which.to(cpu, torch.int64).contiguous()
    directions = directions.to(cpu, torch.float64).clone(memory_format=torch.contiguous_format)
    count = directions.shape[0]
    if directions.dim() != 3 or directions.shape[-1] != 3 or which.shape != (count,):
        raise ValueError("native: directions must be (count, N, 3) and which (count,)")
    if targets.dim() != 3 or targets.shape[1:] != (normals.shape[0], 3):
        raise ValueError("native: targets must be (T, P, 3) for normals (P, 3)")
    if count and not (0 <= int(which.min()) and int(which.max()) < targets.shape[0]):
        raise ValueError("native: which indexes past the targets")
    return library, normals, targets, which, directions


def evaluate(
    normals: torch.Tensor,
    targets: torch.Tensor,
    which: torch.Tensor,
    directions: torch.Tensor,
    ka: float,
    hold_ambient: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``projected.evaluate`` by the compiled kernel (shapes as :func:`solve`).

    Returns:
        float64: linear (count, 1 + N, 3), cost (count,), gradient (count, 2N) and Kaufman's
        Gauss-Newton matrix (count, 2N, 2N).
    """
    library, normals, targets, which, directions = _arguments(normals, targets, which, directions)
    count, n_lights, _ = directions.shape
    linear = torch.empty(count, 1 + n_lights, 3, dtype=torch.float64)
    cost = torch.empty(count, dtype=torch.float64)
    gradient = torch.empty(count, 2 * n_lights, dtype=torch.float64)
    hessian = torch.empty(count, 2 * n_lights, 2 * n_lights, dtype=torch.float64)
    _check(library.lf_evaluate(
        count, n_lights, normals.shape[0], normals.data_ptr(), targets.data_ptr(),
        which.data_ptr(), float(ka), int(bool(hold_ambient)), directions.data_ptr(),
        linear.data_ptr(), cost.data_ptr(), gradient.data_ptr(), hessian.data_ptr(),
    ))  # fmt: skip
    return linear, cost, gradient, hessian


def solve(
    normals: torch.Tensor,
    targets: torch.Tensor,
    which: torch.Tensor,
    directions: torch.Tensor,
    damping: torch.Tensor,
    iterations: torch.Tensor,
    ka: float,
    hold_ambient: bool,
    until: int,
    tolerance: float,
) -> tuple[torch.Tensor, ...]:
    """Variable-projection LM on ``count`` problems, each to convergence or ``until`` iterations.

    Args:
        normals: (P, 3) unit probe normals; targets: (T, P, 3) probe radiances.
        which: (count,) int, the target row of each problem.
        directions: (count, N, 3) unit start directions.
        damping: (count,) start damping; iterations: (count,) iterations already run (they
            count towards ``until``).
        ka: ambient coefficient; hold_ambient: ambient held at zero (ka = 0).

    Returns:
        float64 / int64 / bool CPU tensors: directions (count, N, 3), linear (count, 1 + N, 3)
        (ambient row, then radiances), cost (count,), damping (count,), iterations (count,)
        and converged (count,).
    """
    library, normals, targets, which, directions = _arguments(normals, targets, which, directions)
    damping = damping.to(torch.device("cpu"), torch.float64).clone()
    iterations = iterations.to(torch.device("cpu"), torch.int64).clone()
    count, n_lights, _ = directions.shape
    n_points = normals.shape[0]
    linear = torch.empty(count, 1 + n_lights, 3, dtype=torch.float64)
    cost = torch.empty(count, dtype=torch.float64)
    converged = torch.empty(count, dtype=torch.uint8)
    _check(library.lf_solve(
        count, n_lights, n_points, normals.data_ptr(), targets.data_ptr(), which.data_ptr(),
        float(ka), int(bool(hold_ambient)), int(until), float(tolerance),
        directions.data_ptr(), linear.data_ptr(), cost.data_ptr(), damping.data_ptr(),
        iterations.data_ptr(), converged.data_ptr(),
    ))  # fmt: skip
    return directions, linear, cost, damping, iterations, converged.bool()


def firsts(first_scores: torch.Tensor, near: torch.Tensor, n_starts: int) -> torch.Tensor:
    """The first lobes of ``fit.start_directions`` by the compiled kernel.

    Args:
        first_scores: (B, Q) score of every lobe for every panorama (used in float32).
        near: (Q, Q) bool, the lobes a chosen lobe rules out.

    Returns:
        (B, n_starts) int64 lobe indices: the best lobe, then the best not ruled out, ...
    """
    library = _required()
    cpu = torch.device("cpu")
    scores = first_scores.to(cpu, torch.float32).contiguous()
    near = near.to(cpu).contiguous()
    near = near.view(torch.uint8) if near.dtype == torch.bool else near.to(torch.uint8)
    count, n_lobes = scores.shape
    if near.shape != (n_lobes, n_lobes):
        raise ValueError("firsts: near must be (Q, Q) for scores (B, Q)")
    chosen = torch.empty(count, n_starts, dtype=torch.int64)
    _check(library.lf_firsts(
        count, n_starts, n_lobes, scores.data_ptr(), near.data_ptr(), chosen.data_ptr()
    ))  # fmt: skip
    return chosen


def greedy(
    chosen: torch.Tensor,
    panorama: torch.Tensor,
    tables: tuple[torch.Tensor, ...],
    targets: tuple[torch.Tensor, ...],
    ka: float,
    with_ambient: bool,
    n_points: int,
) -> torch.Tensor:
    """The greedy steps of ``fit.start_directions`` by the compiled kernel.

    Args:
        chosen: (count, N) int, each start's first lobe in column 0.
        panorama: (count,) int, the panorama of each start.
        tables: lobe_gram (Q, Q), lobe_sums (Q,), lobe_scores (Q, Q), ambient_scores (Q,).
        targets: target_lobes (B, Q), target_sums (B,), target_scores (B, Q).
        (The score arrays are used in float32, the others in float64.)
        n_points: P, the screening normals the tables were made on.

    Returns:
        (count, N) int64 lobe indices of every light.
    """
    library = _required()
    cpu = torch.device("cpu")
    chosen = chosen.to(cpu, torch.int64).clone(memory_format=torch.contiguous_format)
    panorama = panorama.to(cpu, torch.int64).contiguous()
    f64, f32 = torch.float64, torch.float32
    kinds = (f64, f64, f32, f32, f64, f64, f32)
    arrays = [
        x.to(cpu, kind).contiguous() for x, kind in zip((*tables, *targets), kinds, strict=True)
    ]
    count, n_lights = chosen.shape
    n_lobes = arrays[0].shape[0]
    if panorama.shape != (count,) or (count and int(panorama.max()) >= arrays[4].shape[0]):
        raise ValueError("greedy: panorama must be (count,) and index the targets")
    _check(library.lf_greedy(
        count, n_lights, n_lobes, n_points, float(ka), int(bool(with_ambient)),
        panorama.data_ptr(), *[x.data_ptr() for x in arrays], chosen.data_ptr(),
    ))  # fmt: skip
    return chosen
