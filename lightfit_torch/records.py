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
every N tried, from N = 0, the ambient alone; see ``count``).

A file that could not be fitted gives ``{"file": ..., "error": "<one line>"}`` instead.
Degrees appear here and only here (and on the command line); directions follow ``frames``.
``projection`` is the file's layout (``projections``); a light's ``uv`` is where it appears in
the image as stored (u = x / W, v = y / H from the top-left corner), whatever the layout.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.frames import direction_to_azimuth_elevation, luminance
from lightfit_torch.io.layouts import direction_to_image_uv

__all__ = [
    "LightSet",
    "dumps",
    "error_record",
    "fit_record",
    "light_set_from_record",
    "luminance",
    "read_records",
    "resume_output",
]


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
    """
    directions = directions.detach().double().cpu()
    radiance = radiance.detach().double().cpu().clamp_min(0.0)
    order = torch.argsort(luminance(radiance), descending=True, stable=True)
    directions, radiance = directions[order], radiance[order]
    uv = direction_to_image_uv(projection, directions)
    az_el = torch.rad2deg(direction_to_azimuth_elevation(directions))
    lights = [
        {
            "direction": _floats(directions[k]),
            "uv": _floats(uv[k]),
            "azimuth_deg": float(az_el[k, 0]),
            "elevation_deg": float(az_el[k, 1]),
            "rgb": _floats(radiance[k]),
        }
        for k in range(directions.shape[0])
    ]
    record: dict[str, Any] = {
        "file": file,
        "width": int(width),
        "height": int(height),
        "projection": projection,
        "lights_requested": int(directions.shape[0]),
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


def _vector(value: Any, length: int, what: str, where: str) -> list[float]:
    if (
        not isinstance(value, list)
        or len(value) != length
        or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
        or not all(math.isfinite(x) for x in value)
    ):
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
    if not isinstance(ka, (int, float)) or isinstance(ka, bool) or not math.isfinite(ka) or ka < 0:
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


def resume_output(path: str | Path, retry_errors: bool = False) -> set[str]:
    """Prepare an existing output file for ``--resume``; return the files it already covers.

    A run killed mid-write may leave a torn last line: the file is cut back to its last
    complete record. With ``retry_errors`` the error records are dropped from the file (by an
    atomic rewrite), so those files are fitted again and keep exactly one record.

    Args:
        path: the JSON-lines output of an earlier run; a missing file covers nothing.

    Returns:
        the ``file`` of every record kept.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return set()
    except OSError as error:
        raise LightfitError(f"{path}: cannot read for --resume ({error.strerror})") from None
    kept_lines, done, dropped = [], set(), False
    end = data.rfind(b"\n") + 1  # bytes after the last newline are a torn write
    for raw in data[:end].splitlines():
        try:
            record = json.loads(raw)
            name = record["file"]
        except (ValueError, TypeError, KeyError):
            dropped = True  # a damaged line: its file is fitted again
            continue
        if retry_errors and "error" in record:
            dropped = True
            continue
        kept_lines.append(raw)
        done.add(name)
    if dropped or end < len(data):
        temporary = path.with_name(path.name + ".resume-tmp")
        temporary.write_bytes(b"".join(line + b"\n" for line in kept_lines))
        temporary.replace(path)
    return done
