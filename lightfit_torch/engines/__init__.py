"""Fitted lights into engines: glTF, USD, three.js and Blender files, one per record.

Each format has its module (``gltf``, ``usd``, ``threejs``, ``blender``) turning an
:class:`~lightfit_torch.engines.scene.ExportScene` into the file's bytes; the frames, units,
panorama rotations and SH conversions they share are derived in ``conventions``. A record of
the paper's mode becomes lights + its ambient with the panorama as background; one of
residual mode, lights + its residual environment with the panorama shown to the camera
(``scene``); ``spheres`` says what an engine's picture of a white or mirror sphere under
such a scene should show (the render checks and ``export/engines_pictures.py``). This module
names the files and writes them: one file per fitted record, named after its panorama,
written to a temporary name and renamed, so a failed export leaves nothing half-written.
"""

from __future__ import annotations

import os
import re
import unicodedata
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

from lightfit_torch.engines import blender, gltf, threejs, usd
from lightfit_torch.engines.conventions import UNIT_FACTORS
from lightfit_torch.engines.scene import ExportScene, NoLightsError, scene_from_record
from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.io import temporary_beside, writable_folder
from lightfit_torch.limits import EXPORT_FORMATS
from lightfit_torch.records import read_records

__all__ = [
    "AMBIENTS",
    "FORMATS",
    "UNITS",
    "ExportResult",
    "Exporter",
    "NoLightsError",
    "check_ambient",
    "check_format",
    "export_records",
    "file_stem",
]

_WRITERS: dict[str, Callable[[ExportScene], bytes]] = {
    "gltf": gltf.gltf_bytes,
    "glb": gltf.glb_bytes,
    "usd": usd.usda_bytes,
    "threejs": threejs.threejs_bytes,
    "blender": blender.blender_script_bytes,
}
# format -> (file suffix, writer), in the order and with the suffixes of limits.EXPORT_FORMATS.
FORMATS: dict[str, tuple[str, Callable[[ExportScene], bytes]]] = {
    name: (suffix, _WRITERS[name]) for name, suffix in EXPORT_FORMATS.items()
}
UNITS = tuple(UNIT_FACTORS)
# The paper's mode's ambient in three.js and Blender: of ambient_sh, or the constant one.
AMBIENTS = threejs.AMBIENTS


def check_format(name: str) -> str:
    """``name`` if it is an export format, else a one-line :class:`UsageError`."""
    if name not in FORMATS:
        raise UsageError(f"unknown export format {name!r} (expected {', '.join(FORMATS)})")
    return name


def check_ambient(name: str) -> str:
    """``name`` if it is one of :data:`AMBIENTS`, else a one-line :class:`UsageError`."""
    if name not in AMBIENTS:
        raise UsageError(f"unknown ambient {name!r} (expected {', '.join(AMBIENTS)})")
    return name


# Names Windows gives to devices, in any case and with any suffix ("con.gltf" too).
_RESERVED_STEMS = re.compile(r"(con|prn|aux|nul|com[0-9]|lpt[0-9])(\..*)?", re.IGNORECASE)
# A file name's bytes are limited (255 on most file systems); this leaves room for "-N.usda".
_STEM_BYTES = 200


def file_stem(stem: str) -> str:
    """The name an export of panorama ``stem`` gets, before its suffix: ``stem`` in NFC with
    its letters, digits and marks of any script kept (``日本`` stays ``日本``), ``.``, ``_``
    and ``-`` too; every run of anything else (spaces, punctuation, path separators, control
    characters) becomes one ``_``; leading and trailing dots and underscores go (no hidden
    file); a name Windows reserves for a device gets a ``_``; at most 200 UTF-8 bytes; an
    empty result is ``panorama``."""
    kept = "".join(
        ch if ch in "._-" or unicodedata.category(ch)[0] in "LNM" else "\0"
        for ch in unicodedata.normalize("NFC", stem)
    )
    cleaned = re.sub("\0+", "_", kept).strip("._")
    cleaned = cleaned.encode()[:_STEM_BYTES].decode(errors="ignore").rstrip("._")
    if _RESERVED_STEMS.fullmatch(cleaned):
        cleaned = _RESERVED_STEMS.sub(r"\1_\2", cleaned)
    return cleaned or "panorama"


def _write_atomic(path: Path, data: bytes) -> None:
    # A hidden temporary beside the file (same file system, so the rename is atomic), made
    # with the umask's permissions, as open() would give the file itself.
    temporary = temporary_beside(path)
    descriptor = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(descriptor, "wb") as stream:
            stream.write(data)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


@dataclass
class ExportResult:
    """What an export did: the files written, a one-line note per error record skipped and
    one per record of no light left out (not a failure: there is nothing to export)."""

    written: list[Path] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    without_lights: list[str] = field(default_factory=list)


class Exporter:
    """Writes records one by one into ``out_dir`` in one format, giving each a unique name.

    A record of a panorama ``studio.exr`` becomes ``studio.gltf`` (``studio-2.gltf`` for the
    second record whose panorama has that stem, compared case-insensitively); names keep
    letters and digits of any script, ``.``, ``_`` and ``-`` (:func:`file_stem`).

    Args:
        format: one of :data:`FORMATS`.
        out_dir: the folder to write to (created if missing).
        units: ``relative`` (the panorama's units) or ``photometric`` (683 lm/W).
        ambient: the ambient of three.js and Blender for records of the paper's mode,
            ``sh`` (three: a ``LightProbe`` of the record's ``ambient_sh``; Blender: its
            radiance SH as the World of non-camera rays; default) or ``constant`` (an
            ``AmbientLight``; a uniform World); glTF and USD write the constant one (glTF
            carries ``ambient_sh`` as data).

    Raises:
        UsageError: an unknown format, units or ambient.
        LightfitError: ``out_dir`` cannot be created or written.
    """

    def __init__(
        self, format: str, out_dir: str | Path, units: str = "relative", ambient: str = "sh"
    ) -> None:
        self.suffix, self.writer = FORMATS[check_format(format)]
        if units not in UNIT_FACTORS:
            raise UsageError(f"unknown units {units!r} (expected {', '.join(UNIT_FACTORS)})")
        check_ambient(ambient)
        if format in ("threejs", "blender"):
            self.writer = partial(self.writer, ambient=ambient)
        self.units = units
        self.out_dir = Path(out_dir)
        self._taken: set[str] = set()
        self.result = ExportResult()
        writable_folder(self.out_dir)

    def _name(self, stem: str) -> Path:
        base, number = file_stem(stem), 1
        name = f"{base}{self.suffix}"
        while name.casefold() in self._taken:
            number += 1
            name = f"{base}-{number}{self.suffix}"
        self._taken.add(name.casefold())
        return self.out_dir / name

    def scene(self, record: Any, where: str) -> ExportScene:
        """Check a fit record (see :func:`scene_from_record`) in this exporter's units."""
        return scene_from_record(record, where, self.units, self.out_dir)

    def write(self, scene: ExportScene) -> Path:
        """Write one checked scene; returns the file's path."""
        path = self._name(scene.name)
        try:
            _write_atomic(path, self.writer(scene))
        except OSError as error:
            raise LightfitError(f"{path}: cannot write ({error.strerror})") from None
        self.result.written.append(path)
        return path

    def export(self, record: Any, where: str) -> Path | None:
        """Write one record, or skip an error record with a note in ``result.skipped``.

        Raises:
            NoLightsError: a record of no light, for the caller to note (see ``export_records``).
        """
        if isinstance(record, dict) and "error" in record:
            self.result.skipped.append(
                f"{where}: skipped {record.get('file', '?')}: {record['error']}"
            )
            return None
        return self.write(self.scene(record, where))


def export_records(
    records_path: str | Path,
    format: str,
    out_dir: str | Path,
    units: str = "relative",
    index: int | None = None,
    ambient: str = "sh",
) -> ExportResult:
    """Export the records of a ``lightfit fit`` JSON-lines file, one file per fitted record.

    Every record is checked before anything is written: a line that is not JSON or a
    malformed record fails the whole export. Error records are skipped with a note in
    ``skipped``; records of the paper's mode with no light (``--lights auto``'s ambient
    alone, or an all-black panorama's: ambient and every light zero) are left out with one
    in ``without_lights``. A residual-mode record of no light (an overcast sky) is written:
    its residual environment lights it.

    Args:
        records_path: the JSON-lines file.
        format: one of :data:`FORMATS`.
        out_dir: the folder to write to.
        units: ``relative`` or ``photometric``.
        index: only the record with this 0-based index.
        ambient: the paper's mode's ambient of three.js and Blender (see :class:`Exporter`).

    Raises:
        LightfitError: a bad file or record, or an unwritable folder (one line).
    """
    check_format(format)
    check_ambient(ambient)
    records = read_records(records_path)
    numbered: Iterable[tuple[int, Any]] = enumerate(records)
    if index is not None:
        if not 0 <= index < len(records):
            raise UsageError(
                f"--index {index}: {records_path} holds records 0 to {len(records) - 1}"
            )
        numbered = [(index, records[index])]
    checked: list[tuple[str, Any]] = []
    for number, record in numbered:
        where = f"{records_path} record {number}"
        if isinstance(record, dict) and "error" in record:
            checked.append((where, record))
            continue
        try:
            checked.append((where, scene_from_record(record, where, units, out_dir)))
        except NoLightsError as error:
            checked.append((where, error))
    exporter = Exporter(format, out_dir, units, ambient)
    for where, item in checked:
        if isinstance(item, ExportScene):
            exporter.write(item)
        elif isinstance(item, NoLightsError):
            exporter.result.without_lights.append(f"not exported: {item}")
        else:
            exporter.export(item, where)
    return exporter.result
