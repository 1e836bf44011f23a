"""Reading panoramas (.exr, .hdr) with validation: the reader API.

The first stage of the flow: a file on disk becomes linear radiance, or a
:class:`~lightfit_torch.errors.LightfitError` whose one-line message is ``"<path>: <reason>"``.
Nothing else escapes: no library exception, no traceback, no half-read image.

Two ways in, one decoder:

- :func:`open_panorama` streams: it reads and checks the header, then
  :meth:`PanoramaReader.blocks` hands out the pixels in validated blocks of whole rows, at most
  :data:`BLOCK_PIXELS` at a time, so memory stays bounded whatever the image's size (the
  pipeline reduces each block to cell moments as it arrives, ``ibl.MomentAccumulator``).
- :func:`read_panorama` gathers those blocks into one (H, W, 3) float32 tensor.

Convention:
    Pixels come back as the file means them, in the layout of ``frames``: row 0 is the top
    (up) of the panorama, column 0 its left edge, channels linear R, G, B (Rec. 709 / sRGB
    primaries, whatever units the file holds), the image as stored: an equirectangular
    panorama (W = 2 H, or a row or a column off it, with a warning) or another layout of
    ``layouts`` (angular map, mirror ball, cube cross or strip), named by ``projection=`` or,
    with ``"auto"`` (the default), told by the shape where that is unambiguous (2:1, 3:4,
    4:3, 6:1; a row or a column off 2:1 is latlong).

Formats:
    The format is told by the file's first bytes, never by its name alone, and decoded by
    ``exr`` (OpenEXR, through the official bindings) or ``hdr`` (Radiance RGBE, here with
    numpy); their docstrings say what each accepts. Negative values are clamped to zero with
    a note in the warnings; NaN or infinite values (counted over the whole file) and a size
    the projection cannot have are errors.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import BinaryIO, Protocol

import numpy as np
import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.io.common import FileView, Malformed, one_line, read_at
from lightfit_torch.io.exr import ExrSource
from lightfit_torch.io.hdr import HdrSource
from lightfit_torch.io.layouts import resolve_projection, shape_warning
from lightfit_torch.limits import AUTO_PROJECTION

__all__ = [
    "BLOCK_PIXELS",
    "PANORAMA_SUFFIXES",
    "Panorama",
    "PanoramaReader",
    "PixelBlock",
    "PixelSource",
    "find_panoramas",
    "load_panorama",
    "open_panorama",
    "read_panorama",
]

PANORAMA_SUFFIXES = (".exr", ".hdr")

# Pixels per block when streaming: 1 Mi pixels are 12 MiB of float32 planes, 64 rows of a
# 16384 x 8192 panorama (a reader process holds one block at a time); a 1024 x 512 panorama
# is one block.
BLOCK_PIXELS = 1 << 20

_EXR_MAGIC = b"\x76\x2f\x31\x01"
_HDR_MAGIC = b"#?"
# Magic bytes of formats people mistake for HDR panoramas: named in the error message.
_OTHER_MAGICS = (
    (b"\x89PNG\r\n\x1a\n", "a PNG image"),
    (b"\xff\xd8\xff", "a JPEG image"),
    (b"II*\x00", "a TIFF image"),
    (b"MM\x00*", "a TIFF image"),
    (b"PF\n", "a PFM image"),
    (b"Pf\n", "a PFM image"),
    (b"GIF8", "a GIF image"),
)

# First bytes read of a file: its magic, and as a rule an EXR's header and offset table.
_HEAD_BYTES = 1 << 16
# Rows of a block checked at a time for NaN, infinite and negative values.
_SUSPECT_ROWS = 64

# A float32 whose bits, read as uint32, reach this is negative (sign bit), infinite or NaN:
# one integer maximum over a block tells whether it needs a closer look.
_NOT_FINITE_OR_NEGATIVE = np.uint32(0x7F800000)


@dataclass
class Panorama:
    """A validated panorama.

    Attributes:
        path: the path it was read from, as given.
        pixels: (H, W, 3) float32 linear RGB radiance, finite and >= 0, as stored; row 0 is
            the top.
        warnings: one-line notes about what was repaired or ignored while reading.
        projection: its layout (``layouts.PROJECTIONS``; W = 2 H for ``latlong``).
        pixel_type: how the file stores its pixels: ``half`` or ``float`` (OpenEXR; ``float``
            also for 32-bit unsigned channels), ``rgbe`` (Radiance). A half or float file's
            ``pixels`` hold its stored values exactly (negative ones clamped).
    """

    path: str
    pixels: torch.Tensor
    warnings: list[str] = field(default_factory=list)
    projection: str = "latlong"
    pixel_type: str = "float"


@dataclass(frozen=True)
class PixelBlock:
    """A block of validated pixels of a panorama being streamed.

    Attributes:
        row, col: where its first pixel sits in the panorama (row 0 is up, column 0 left).
        planes: (3, n, k) float32 channel planes R, G, B, finite and >= 0:
            ``planes[c, i, j]`` is channel c of pixel (row + i, col + j).
    """

    row: int
    col: int
    planes: np.ndarray


class PixelSource(Protocol):
    """What a decoder (``exr.ExrSource``, ``hdr.HdrSource``) gives :class:`PanoramaReader`.

    Attributes:
        height, width: the image's size in pixels, as stored.
        pixel_type: ``half``, ``float`` or ``rgbe`` (:class:`Panorama`'s).
    """

    height: int
    width: int
    pixel_type: str

    def blocks(self, max_pixels: int) -> Iterator[tuple[int, int, np.ndarray]]:
        """Every pixel once: (row, col, (3, n, k) float32 planes R, G, B), not yet validated.

        A block holds whole rows (or whole columns), at most ``max_pixels`` pixels or one row
        (column) where that is more; ``row, col`` place its first pixel (row 0 is up, column
        0 left).

        Raises:
            Malformed: the file is truncated or corrupt.
        """

    def close(self) -> None:
        """Release the file."""


class PanoramaReader:
    """A panorama opened by :func:`open_panorama`: header read and checked, pixels to come.

    A context manager; closing it releases the file.

    Attributes:
        path: the path, as given.
        height, width: the size in pixels.
        projection: the image's layout (``layouts.PROJECTIONS``), resolved from ``auto``.
        pixel_type: how the file stores its pixels (:class:`Panorama`'s).
        warnings: one-line notes about what was repaired or ignored; the note about clamped
            negative values is added once :meth:`blocks` has handed out the last block.
    """

    def __init__(
        self,
        path: str,
        source: PixelSource,
        warnings: list[str],
        projection: str = "latlong",
    ) -> None:
        self.path = path
        self.height, self.width = source.height, source.width
        self.projection = projection
        self.pixel_type = source.pixel_type
        self.warnings = warnings
        self._source = source

    def blocks(self, max_pixels: int | None = None) -> Iterator[PixelBlock]:
        """Every pixel of the panorama once, in validated blocks.

        A block holds whole rows (whole columns for a column-major Radiance file), at most
        ``max_pixels`` pixels (default :data:`BLOCK_PIXELS`) or one row (column) where that
        is more. An EXR file is decoded whole chunks at a time (1 to 256 rows, a row of
        tiles), each chunk once. Negative values are clamped to zero.

        Raises:
            LightfitError: ``"<path>: <reason>"`` for a truncated or corrupt file, or once
                the file has been read to its end, for NaN or infinite pixels (counted over
                the whole file; no block is handed out after the first that holds one).
        """
        nan_pixels = inf_pixels = negative = 0
        try:
            limit = BLOCK_PIXELS if max_pixels is None else max(1, max_pixels)
            for row, col, planes in self._source.blocks(limit):
                # One pass finds the rows to look at closely (a sign bit, NaN or infinity),
                # then only windows of rows that hold some are looked at.
                flagged = planes.view(np.uint32).max(axis=-1) >= _NOT_FINITE_OR_NEGATIVE
                for top in np.unique(np.flatnonzero(flagged.any(axis=0)) // _SUSPECT_ROWS):
                    window = planes[:, top * _SUSPECT_ROWS : (top + 1) * _SUSPECT_ROWS]
                    if not np.isfinite(window).all():
                        nan_pixels += int(np.isnan(window).any(axis=0).sum())
                        inf_pixels += int(np.isinf(window).any(axis=0).sum())
                    elif not (nan_pixels or inf_pixels):
                        clamped = np.count_nonzero(window < 0)
                        if clamped:
                            negative += clamped
                            np.maximum(window, 0.0, out=window)
                if not (nan_pixels or inf_pixels):
                    yield PixelBlock(row, col, planes)
                del planes
        except Malformed as error:
            raise LightfitError(f"{self.path}: {one_line(str(error))}") from None
        if nan_pixels or inf_pixels:
            raise LightfitError(
                f"{self.path}: image holds {nan_pixels} NaN and {inf_pixels} infinite pixels "
                f"(of {self.height * self.width})"
            )
        if negative:
            self.warnings.append(f"clamped {negative} negative pixel values to zero")

    def read(self) -> Panorama:
        """Every pixel (:meth:`blocks`), held whole: the :class:`Panorama`, 12 bytes a pixel.

        Raises:
            LightfitError: as :meth:`blocks`.
        """
        pixels = np.empty((self.height, self.width, 3), dtype=np.float32)
        for block in self.blocks():
            rows, cols = block.planes.shape[1:]
            window = pixels[block.row : block.row + rows, block.col : block.col + cols]
            window[...] = block.planes.transpose(1, 2, 0)
        return Panorama(
            self.path, torch.from_numpy(pixels), self.warnings, self.projection, self.pixel_type
        )

    def close(self) -> None:
        """Release the file (and the decoder's hold on it)."""
        self._source.close()

    def __enter__(self) -> PanoramaReader:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def open_panorama(
    path: str | os.PathLike[str], projection: str = AUTO_PROJECTION
) -> PanoramaReader:
    """Open an HDR panorama or light probe (.exr or .hdr) for streaming.

    Reads the header and whatever else tells whether the file is whole (an EXR's chunk offset
    table), checks format, channels and size; the pixels are read by
    :meth:`PanoramaReader.blocks`.

    Args:
        path: the file; its format is told by its first bytes.
        projection: its layout, one of ``limits.PROJECTION_CHOICES``; ``auto`` tells it by the
            shape (2:1 latlong, 3:4 vertical cross, 4:3 horizontal cross, 6:1 strip).

    Returns:
        The open :class:`PanoramaReader` (use it in a ``with`` block).

    Raises:
        LightfitError: ``"<path>: <reason>"`` (one line) for a missing, empty, unreadable or
            truncated file, an unknown format, a corrupt header, or a size the projection
            cannot have (under ``auto``, a square or another shape that does not tell it).
    """
    name = os.fspath(path)
    file = _open_file(name)
    warnings: list[str] = []
    source: PixelSource | None = None
    try:
        size = os.fstat(file.fileno()).st_size
        head = read_at(file, 0, _HEAD_BYTES)
        if not head:
            raise LightfitError(f"{name}: file is empty")
        if head.startswith(_EXR_MAGIC):
            _check_suffix(name, ".exr", "an OpenEXR file", warnings)
            source = ExrSource(name, FileView(file, size, head), warnings)
            file.close()  # the bindings read the file themselves
        elif head.startswith(_HDR_MAGIC):
            _check_suffix(name, ".hdr", "a Radiance HDR file", warnings)
            source = HdrSource(file, size, head)
        else:
            raise Malformed(_unknown_format_reason(name, head))
        _check_size(source.height, source.width)
        try:
            layout = resolve_projection(projection, source.height, source.width)
        except ValueError as error:
            raise Malformed(str(error)) from None
        note = shape_warning(layout, source.height, source.width)
        if note is not None:
            warnings.append(note)
    except Malformed as error:
        _close_all(file, source)
        raise LightfitError(f"{name}: {one_line(str(error))}") from None
    except BaseException:
        _close_all(file, source)
        raise
    return PanoramaReader(name, source, warnings, layout)


def read_panorama(path: str | os.PathLike[str], projection: str = AUTO_PROJECTION) -> Panorama:
    """Read and validate a whole HDR panorama or light probe (.exr or .hdr).

    Negative pixel values are clamped to zero, with a note in ``warnings``. The image is held
    whole (12 bytes a pixel); :func:`open_panorama` streams it instead.

    Args:
        path: the file; its format is told by its first bytes.
        projection: its layout (``limits.PROJECTION_CHOICES``, see :func:`open_panorama`).

    Returns:
        The :class:`Panorama`, pixels (H, W, 3) float32 as stored, and its projection.

    Raises:
        LightfitError: ``"<path>: <reason>"`` (one line) for a missing, empty, unreadable,
            truncated or corrupt file, an unknown format, a size the projection cannot have,
            or NaN or infinite pixels.
    """
    with open_panorama(path, projection) as reader:
        return reader.read()


def load_panorama(path: str | os.PathLike[str], projection: str = AUTO_PROJECTION) -> torch.Tensor:
    """Pixels of :func:`read_panorama`: (H, W, 3) float32 linear RGB as stored, row 0 the top.

    ``projection`` as for :func:`open_panorama` (``auto``: 2:1 is latlong, W = 2 H).
    """
    return read_panorama(path, projection).pixels


def find_panoramas(paths: Sequence[str]) -> list[tuple[str, str | None]]:
    """Expand command-line PATH arguments into panorama files, in input order.

    A file is returned as given, whatever its extension (reading it reports a wrong format).
    A directory is searched recursively (symbolic links to directories are not followed) for
    files ending in ``.exr`` or ``.hdr`` in any letter case, sorted by path.

    Args:
        paths: files and directories.

    Returns:
        ``(path, None)`` per panorama found, or ``(path, "<path>: <reason>")`` for a missing
        path or a directory that holds no panoramas.
    """
    entries: list[tuple[str, str | None]] = []
    for given in paths:
        path = os.fspath(given)
        if os.path.isdir(path):
            found = sorted(
                os.path.join(folder, file_name)
                for folder, _, file_names in os.walk(path)
                for file_name in file_names
                if file_name.lower().endswith(PANORAMA_SUFFIXES)
            )
            if found:
                entries += [(file_path, None) for file_path in found]
            else:
                entries.append((path, f"{path}: directory holds no .exr or .hdr files"))
        elif os.path.lexists(path):
            entries.append((path, None))
        else:
            entries.append((path, f"{path}: no such file or directory"))
    return entries


def _open_file(name: str) -> BinaryIO:
    if os.path.isdir(name):
        raise LightfitError(f"{name}: is a directory, expected a panorama file")
    try:
        return open(name, "rb", buffering=0)
    except FileNotFoundError:
        raise LightfitError(f"{name}: no such file or directory") from None
    except OSError as error:
        raise LightfitError(f"{name}: cannot read file: {error.strerror or error}") from None


def _close_all(file: BinaryIO, source: PixelSource | None) -> None:
    if source is not None:
        source.close()
    file.close()


def _check_suffix(name: str, suffix: str, kind: str, warnings: list[str]) -> None:
    actual = os.path.splitext(name)[1].lower()
    if actual in PANORAMA_SUFFIXES and actual != suffix:
        warnings.append(f"file is named {actual} but is {kind}; read as {kind}")


def _unknown_format_reason(name: str, data: bytes) -> str:
    suffix = os.path.splitext(name)[1].lower()
    expected = {".exr": "an OpenEXR file", ".hdr": "a Radiance HDR file"}.get(suffix)
    found = next((kind for magic, kind in _OTHER_MAGICS if data.startswith(magic)), None)
    what = f"looks like {found}" if found else "unrecognised content"
    if expected:
        return f"not {expected} despite its name ({what}: bad magic bytes)"
    return f"unknown file format ({what}); expected an OpenEXR (.exr) or Radiance (.hdr) file"


def _check_size(height: int, width: int) -> None:
    if height <= 0 or width <= 0:
        raise Malformed(f"image has zero size ({width}x{height})")
