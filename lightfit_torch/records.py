"""The JSON record of one fitted panorama: building it, checking it and reading it back.

The field names are a contract with tools outside the project (see the README)::

    {"file": "<path as found>", "width": W, "height": H, "projection": "latlong",
     "lights_requested": N, "ka": 1.0,
     "ambient": [r, g, b],
     "lights": [{"direction": [x, y, z], "uv": [u, v], "azimuth_deg": a,
                 "elevation_deg": e, "rgb": [r, g, b]}, ...],
     "rel_rmse": 0.0123, "rel_rmse_dense": 0.0151, "iterations": 17, "converged": true}

``rel_rmse`` is the relative error on the probe points that were fitted; ``rel_rmse_dense``
the same lights' error on ``dense.DENSE_POINTS`` even normals against the panorama's true IBL
(``dense``), the figure a renderer sees and the one to choose N by. A record of
``--lights auto`` adds ``max_error``, ``met`` and ``error_by_lights`` (the dense error for
every N tried, from N = 0, the ambient alone; see ``count``). Every record of ``lightfit fit``
has ``ambient_sh``, nine rows ``[r, g, b]``: the spherical-harmonic coefficients of the
ambient's shading of the probe (``frames.sh_basis``; ``dense.ambient_sh``).

A record of residual mode (``--residual DIR``, ``batch.residual``) adds to each light its size,
``"angle_deg"`` (the angular diameter of the source it stands for) and ``"solid_angle_sr"``,
and ``"clipped": true`` on a light whose source is saturated; and after ``ambient_sh``,
``"environment": {"residual": "<the residual's path as written>", "light_share": s}``. Its
``lights`` may be fewer than ``lights_requested`` (the sources found), its ``rel_rmse`` and
``rel_rmse_dense`` are those of lights + IBL(residual), its ``iterations`` 0.

A file that could not be fitted gives ``{"file": ..., "error": "<one line>"}`` instead.
The records of ``lightfit fit`` (``pipeline.fit_entries``) add, to either kind, ``path``
after ``file``: the file's absolute path, links resolved, by which ``--resume`` knows a file
however its path was typed (``file`` stays as typed); and ``options`` at the end: what was
asked, ``{"lights": N or "auto", ["max_error": E, "max_lights": K,] "ka": ...,
"probe_faces": F, "projection": ..., "residual": false or true}``, so that a resumed run
cannot mix two fits.
Degrees appear here and only here (and on the command line); directions follow ``frames``.
``projection`` is the file's layout (``projections``); a light's ``uv`` is where it appears in
the image as stored (u = x / W, v = y / H from the top-left corner), whatever the layout.
"""

from __future__ import annotations

import json
import math
import os
import stat
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.frames import direction_to_azimuth_elevation, luminance
from lightfit_torch.io.layouts import direction_to_image_uv

__all__ = [
    "BLACK_PANORAMA",
    "RECORD_START",
    "SH_COEFFICIENTS",
    "LightSet",
    "Output",
    "ambient_sh_of",
    "dumps",
    "error_record",
    "file_identity",
    "finite_number",
    "fit_record",
    "identified",
    "light_set_from_record",
    "luminance",
    "read_output",
    "read_records",
    "record_identity",
    "residual_of",
    "resume_output",
]


# The warning on the record of a panorama without light to fit: its ambient and lights are
# zero, an exact fit of nothing (converged, with a rel_rmse of 0 by convention), so the
# warning is what says so; ``lightfit export`` leaves such records out.
BLACK_PANORAMA = "the panorama is black (every pixel is zero): no light to fit"


@dataclass(frozen=True)
class LightSet:
    """Ambient + N directional lights of one panorama, ready for a renderer.

    Attributes:
        ambient: (3,) ambient RGB radiance.
        directions: (N, 3) unit vectors towards the lights, world frame (+Y up).
        radiance: (N, 3) RGB radiance of each light.
        ka: ambient coefficient the lights were fitted with.
    """

    ambient: torch.Tensor
    directions: torch.Tensor
    radiance: torch.Tensor
    ka: float


def _floats(values: torch.Tensor) -> list[float]:
    return [float(x) for x in values.double().tolist()]


def fit_record(
    file: str,
    width: int,
    height: int,
    ka: float,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    rel_rmse: float,
    rel_rmse_dense: float,
    iterations: int,
    converged: bool,
    warnings: list[str] | None = None,
    projection: str = "latlong",
    light_count: dict[str, Any] | None = None,
    sizes: Sequence[dict[str, Any]] | None = None,
    ambient_sh: torch.Tensor | None = None,
    environment: dict[str, Any] | None = None,
    lights_requested: int | None = None,
) -> dict[str, Any]:
    """The record of one fitted panorama, lights sorted brightest first.

    Args:
        ambient: (3,) ambient RGB radiance.
        directions: (N, 3) unit vectors towards the lights.
        radiance: (N, 3) RGB radiance of the lights.
        rel_rmse: the error on the fitted probe points; rel_rmse_dense: on the dense normals.
        projection: the image's layout; the lights' ``uv`` are positions in it.
        light_count: for ``--lights auto``, the fields ``max_error``, ``met`` and
            ``error_by_lights`` (``count.LightCount.fields``).
        sizes: per light (in the order of ``directions``), the fields of its size:
            ``angle_deg``, ``solid_angle_sr``, and ``clipped`` where true.
        ambient_sh: (9, 3) the SH coefficients of the ambient (``dense.ambient_sh``).
        environment: residual mode's ``{"residual": path, "light_share": s}``.
        lights_requested: the N asked, where the lights may be fewer (residual mode);
            default the number of lights.
    """
    directions = directions.detach().double().cpu()
    radiance = radiance.detach().double().cpu().clamp_min(0.0)
    order = torch.argsort(luminance(radiance), descending=True, stable=True)
    directions, radiance = directions[order], radiance[order]
    sized = [{}] * len(order) if sizes is None else [dict(sizes[k]) for k in order.tolist()]
    uv = direction_to_image_uv(projection, directions)
    az_el = torch.rad2deg(direction_to_azimuth_elevation(directions))
    # One conversion to Python floats for every light's fields (not one per field).
    rows = torch.cat((directions, uv, az_el, radiance), dim=-1).tolist()
    lights = [
        {
            "direction": row[0:3],
            "uv": row[3:5],
            "azimuth_deg": row[5],
            "elevation_deg": row[6],
            "rgb": row[7:10],
            **sized[k],
        }
        for k, row in enumerate(rows)
    ]
    record: dict[str, Any] = {
        "file": file,
        "width": int(width),
        "height": int(height),
        "projection": projection,
        "lights_requested": int(
            directions.shape[0] if lights_requested is None else lights_requested
        ),
        "ka": float(ka),
        "ambient": _floats(ambient.detach().cpu().clamp_min(0.0)),
        "lights": lights,
        "rel_rmse": float(rel_rmse),
        "rel_rmse_dense": float(rel_rmse_dense),
        "iterations": int(iterations),
        "converged": bool(converged),
    }
    if light_count is not None:
        record.update(light_count)
    if ambient_sh is not None:
        record["ambient_sh"] = ambient_sh.detach().cpu().double().tolist()  # one conversion
    if environment is not None:
        record["environment"] = dict(environment)
    if warnings:
        record["warnings"] = list(warnings)
    return record


def error_record(file: str, message: str) -> dict[str, Any]:
    """The record of a file that could not be fitted: one line saying what is wrong."""
    return {"file": file, "error": " ".join(str(message).split())}


def dumps(record: dict[str, Any]) -> str:
    """One JSON line; refuses NaN and Infinity (a record holding one becomes an error record)."""
    try:
        return json.dumps(record, allow_nan=False, ensure_ascii=False)
    except ValueError:
        return json.dumps(
            error_record(str(record.get("file", "")), "the fit produced a non-finite value"),
            ensure_ascii=False,
        )


def finite_number(value: Any) -> bool:
    """Whether a JSON value is a finite number (not a bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _vector(value: Any, length: int, what: str, where: str) -> list[float]:
    if not isinstance(value, list) or len(value) != length or not all(map(finite_number, value)):
        raise LightfitError(f"{where}: expected {what} to be a list of {length} finite numbers")
    return [float(x) for x in value]


def light_set_from_record(record: Any, where: str = "record") -> LightSet:
    """Check a record of ``lightfit fit`` and return its lights.

    Args:
        record: a parsed JSON object in the format above.
        where: how to name the record in error messages (e.g. ``"lights.jsonl:3"``).

    Raises:
        LightfitError: the record is an error record or lacks a field, with a one-line message.
    """
    if not isinstance(record, dict):
        raise LightfitError(f"{where}: expected a JSON object, got {type(record).__name__}")
    if "error" in record:
        raise LightfitError(f"{where}: is an error record ({record['error']})")
    for field in ("ambient", "lights", "ka"):
        if field not in record:
            raise LightfitError(f"{where}: missing field '{field}'")
    ka = record["ka"]
    if not finite_number(ka) or ka < 0:
        raise LightfitError(f"{where}: expected 'ka' to be a non-negative number")
    ambient = _vector(record["ambient"], 3, "'ambient'", where)
    lights = record["lights"]
    if not isinstance(lights, list):
        raise LightfitError(f"{where}: expected 'lights' to be a list")
    directions, radiances = [], []
    for k, light in enumerate(lights):
        if not isinstance(light, dict) or "direction" not in light or "rgb" not in light:
            raise LightfitError(f"{where}: light {k} needs 'direction' and 'rgb'")
        direction = _vector(light["direction"], 3, f"light {k} 'direction'", where)
        norm = math.sqrt(sum(x * x for x in direction))
        if not 0.99 < norm < 1.01:
            raise LightfitError(f"{where}: light {k} 'direction' is not a unit vector")
        rgb = _vector(light["rgb"], 3, f"light {k} 'rgb'", where)
        if min(rgb) < 0:
            raise LightfitError(f"{where}: light {k} 'rgb' is negative")
        directions.append([x / norm for x in direction])
        radiances.append(rgb)
    return LightSet(
        ambient=torch.tensor(ambient, dtype=torch.float32),
        directions=torch.tensor(directions, dtype=torch.float32).reshape(-1, 3),
        radiance=torch.tensor(radiances, dtype=torch.float32).reshape(-1, 3),
        ka=float(ka),
    )


# Coefficients of ``ambient_sh``: the bands l = 0, 1, 2 (``frames.sh_basis``).
SH_COEFFICIENTS = 9


def ambient_sh_of(record: dict[str, Any], where: str) -> list[list[float]] | None:
    """A record's ``ambient_sh`` (9 rows of RGB), None where it has none.

    Raises:
        LightfitError: one that is not 9 rows of 3 finite numbers, in one line.
    """
    rows = record.get("ambient_sh")
    if rows is None:
        return None
    if (
        not isinstance(rows, list)
        or len(rows) != SH_COEFFICIENTS
        or not all(isinstance(row, list) and len(row) == 3 and all(map(finite_number, row))
                   for row in rows)
    ):  # fmt: skip
        raise LightfitError(f"{where}: expected 'ambient_sh' to be 9 rows of 3 finite numbers")
    return [[float(x) for x in row] for row in rows]


def residual_of(record: dict[str, Any], where: str) -> str | None:
    """A residual-mode record's ``environment.residual`` as written; None where the record
    has no ``environment`` (the paper's mode).

    Raises:
        LightfitError: an ``environment`` that is not an object naming a residual, in one line.
    """
    environment = record.get("environment")
    if environment is None:
        return None
    if not isinstance(environment, dict):
        raise LightfitError(f"{where}: expected 'environment' to be a JSON object")
    residual = environment.get("residual")
    if not isinstance(residual, str) or not residual:
        raise LightfitError(f"{where}: expected 'environment.residual' to name an OpenEXR file")
    return residual


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """All records of a JSON-lines file (a file of one JSON object is read too).

    Raises:
        LightfitError: the file is missing or a line is not JSON, naming the file and line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise LightfitError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise LightfitError(f"{path}: cannot read ({error})") from None
    records = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as error:
            raise LightfitError(f"{path}:{number}: not valid JSON ({error.msg})") from None
    if not records:
        raise LightfitError(f"{path}: holds no records")
    return records


def file_identity(path: str) -> str:
    """The file ``path`` names, however it was typed: its absolute path, symbolic links
    resolved (a record's ``path``, by which ``--resume`` knows a file it has done)."""
    return os.path.realpath(path)


def identified(record: dict[str, Any], options: dict[str, Any]) -> dict[str, Any]:
    """``record`` with the file it is of, ``path`` (:func:`file_identity` of its ``file``,
    which stays as typed), after ``file``, and what was asked, ``options``
    (``pipeline.FitOptions.asked``), at the end."""
    rest = {key: value for key, value in record.items() if key not in ("file", "path")}
    file = record["file"]
    return {"file": file, "path": file_identity(file), **rest, "options": dict(options)}


def record_identity(record: dict[str, Any]) -> str:
    """The file a record is of: its ``path``, or for a record of a version before ``path``,
    its ``file`` resolved from the current directory."""
    path = record.get("path")
    return path if isinstance(path, str) else file_identity(record["file"])


# How every line ``lightfit fit`` writes begins (``dumps`` of a record, ``file`` first): a
# file that does not is no output of it.
RECORD_START = b'{"file": '


@dataclass(frozen=True)
class Output:
    """An existing JSON-lines output of ``lightfit fit``, every line checked (:func:`read_output`).

    Attributes:
        path: the file; name: how messages name it (e.g. ``--out lights.jsonl``).
        records: its complete records, in order; lines: each one's line as stored, without
            its newline.
        torn: whether bytes follow the last complete line: a record cut short by a kill.
    """

    path: Path
    name: str
    records: list[dict[str, Any]]
    lines: list[bytes]
    torn: bool

    def check_options(self, asked: dict[str, Any], retry_errors: bool = False) -> None:
        """Refuse to resume records fitted with other options than ``asked``.

        Compared are the options both sides name (a record of an older version, without
        ``options``, is accepted); with ``retry_errors`` the error records, fitted again,
        are not compared.

        Raises:
            UsageError: naming the first option that differs, its two values and the ways on.
        """
        for record in self.records:
            if retry_errors and "error" in record:
                continue
            fitted = record.get("options")
            if not isinstance(fitted, dict):
                continue
            for key, value in asked.items():
                if key in fitted and fitted[key] != value:
                    flag = "--" + key.replace("_", "-")
                    then, now = _as_flag(flag, fitted[key]), _as_flag(flag, value)
                    raise UsageError(
                        f"{self.name}: its records were fitted {then}, this run asks "
                        f"{now}: resume {then}, or refit every file with --force "
                        "(without --resume)"
                    )

    def done(self, retry_errors: bool = False) -> set[str]:
        """The files its records are of (:func:`record_identity`), less those of error
        records with ``retry_errors``: the files a resumed run leaves out."""
        return {
            record_identity(record)
            for record in self.records
            if not (retry_errors and "error" in record)
        }

    def resume(self, retry_errors: bool = False) -> None:
        """Make the file ready to append to, keeping the records of :meth:`done`.

        A torn last line is cut off; with ``retry_errors`` the error records are dropped, so
        those files are fitted again and keep one record each. Either is an atomic rewrite
        (a new file beside it, renamed over it): a kill meanwhile leaves the old one whole.

        Raises:
            LightfitError: the file cannot be rewritten.
        """
        kept = [
            line
            for record, line in zip(self.records, self.lines, strict=True)
            if not (retry_errors and "error" in record)
        ]
        if not self.torn and len(kept) == len(self.records):
            return
        try:
            descriptor, temporary = tempfile.mkstemp(
                prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent
            )
        except OSError as error:
            raise LightfitError(f"{self.name}: cannot rewrite ({error.strerror})") from None
        try:
            with os.fdopen(descriptor, "wb") as stream:
                stream.writelines(line + b"\n" for line in kept)
            os.chmod(temporary, stat.S_IMODE(self.path.stat().st_mode))
            os.replace(temporary, self.path)
        except OSError as error:
            Path(temporary).unlink(missing_ok=True)
            raise LightfitError(f"{self.name}: cannot rewrite ({error.strerror})") from None


def _as_flag(flag: str, value: Any) -> str:
    """How a message says an option was given: ``with --ka 0.5``, ``with --residual`` (a
    switch on), ``without --residual`` (off)."""
    if isinstance(value, bool):
        return f"with {flag}" if value else f"without {flag}"
    return f"with {flag} {value}"


def read_output(path: str | Path, name: str | None = None) -> Output | None:
    """Read and check an existing output of ``lightfit fit`` before anything is written.

    Every complete line must be a record (a JSON object with a ``file``, and ``lights`` or
    ``error``); blank lines are passed over. Bytes after the last newline are a record cut
    short by a kill when they begin as one (:data:`RECORD_START`): kept out of ``records``,
    not refused.

    Args:
        path: the file; name: how to name it in messages (default: ``path``).

    Returns:
        the checked file, or None where there is none.

    Raises:
        UsageError: ``path`` is a directory or anything but such a file (a panorama, a
            picture, notes), naming the line and why; nothing is read beyond it.
        LightfitError: it cannot be read.
    """
    path = Path(path)
    name = str(path) if name is None else name
    if path.is_dir():
        raise UsageError(f"{name}: is a directory")

    def refuse(why: str) -> UsageError:
        return UsageError(
            f"{name}: is not a JSON-lines output of lightfit fit ({why}); choose another file"
        )

    try:
        with path.open("rb") as stream:
            head = stream.read(len(RECORD_START))
            if not (head.startswith(RECORD_START) or RECORD_START.startswith(head)):
                raise refuse("line 1 is not a record")
            data = head + stream.read()
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as error:
        raise LightfitError(f"{name}: cannot read ({error.strerror})") from None
    end = data.rfind(b"\n") + 1
    records, lines = [], []
    for number, line in enumerate(data[:end].split(b"\n")[:-1], start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise refuse(f"line {number} is not JSON") from None
        if not (
            isinstance(record, dict)
            and isinstance(record.get("file"), str)
            and ("lights" in record or "error" in record)
        ):
            raise refuse(f"line {number} is not a record")
        records.append(record)
        lines.append(line)
    tail = data[end:]
    if tail and not (tail.startswith(RECORD_START) or RECORD_START.startswith(tail)):
        raise refuse("its last line is not a record")
    return Output(path, name, records, lines, bool(tail))


def resume_output(path: str | Path, retry_errors: bool = False) -> set[str]:
    """Prepare an existing output file for ``--resume`` (:meth:`Output.resume`); return the
    files it already covers, as :func:`record_identity` gives them (none for a missing file).

    Raises:
        UsageError: it is not an output of ``lightfit fit`` (:func:`read_output`).
    """
    output = read_output(path)
    if output is None:
        return set()
    output.resume(retry_errors)
    return output.done(retry_errors)
