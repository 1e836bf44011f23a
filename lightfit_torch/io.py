"""Reading panoramas (.exr, .hdr) with validation, and writing .exr / .hdr images.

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
    panorama (W = 2 H exactly) or another layout of ``projections`` (angular map, mirror
    ball, cube cross or strip), named by ``projection=`` or, with ``"auto"`` (the default),
    told by the shape where that is unambiguous (2:1, 3:4, 4:3, 6:1).

Formats:
    OpenEXR is decoded by the official ``OpenEXR`` bindings, through their scanline reader
    (``OpenEXR.InputFile``, kept by the 3.x bindings for compatibility), which reads any range
    of rows of a scanline or tiled file: every compression they support, half / float / uint
    channels, single or multi-part (the first part is used; tiled files at their full-size
    level). It is asked for whole chunks (1 to 256 rows, a row of tiles), so no chunk is
    decoded twice, and they are handed out in blocks. Channels R, G, B (alpha and other
    channels ignored) or a lone Y (grey, replicated to R, G, B); layer-prefixed names such as
    ``diffuse.R`` are used when the file holds exactly one such set, and the default
    (unprefixed) layer wins over named layers. The size read is the data window's. The
    header is read here (``_exr_header``), not by the bindings.

    Radiance RGBE (.hdr) is decoded here with numpy, scanline blocks at a time from a file
    read in pieces: ``#?RADIANCE`` / ``#?RGBE`` headers, ``FORMAT=32-bit_rle_rgbe`` or
    ``32-bit_rle_xyze`` (XYZ converted to linear Rec. 709 RGB with the standard D65 matrix),
    new-style adaptive RLE, old-style RLE and flat scanlines (mixed per scanline, as Radiance
    allows), and all eight orientations of the resolution line (a column-major file streams
    in blocks of whole columns). Following the Radiance file-format specification,
    ``EXPOSURE=`` values are cumulative multipliers already applied to the pixels, so pixels
    are divided by their product; ``COLORCORR=`` is undone the same way, per channel. RGBE
    samples decode as ``(mantissa + 0.5) * 2**(exponent - 136)``, as Radiance's
    ``colr_color`` does.

    The format is told by the file's first bytes, never by its name alone. Negative values
    are clamped to zero with a note in the warnings; NaN or infinite values (counted over the
    whole file) and a size the projection cannot have are errors.

    Truncated EXR files are caught by checking the file's own chunk offset table before the
    bindings see it. The bindings print some warnings through Python's ``sys.stdout``, which
    is redirected (process-wide, for the duration of each call) so the CLI's stdout stays
    clean; their C library may still write to the process's stderr for corrupt chunk data.
"""

from __future__ import annotations

import contextlib
import io as _stdio
import math
import os
import re
import struct
import threading
import warnings as _warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import BinaryIO

import Imath
import numpy as np
import OpenEXR
import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.projections import AUTO, resolve_projection

__all__ = [
    "BLOCK_PIXELS",
    "PANORAMA_SUFFIXES",
    "Panorama",
    "PanoramaReader",
    "PixelBlock",
    "find_panoramas",
    "load_panorama",
    "open_panorama",
    "read_panorama",
    "write_exr",
    "write_hdr",
]

PANORAMA_SUFFIXES = (".exr", ".hdr")

# Pixels per block when streaming: 1 Mi pixels are 12 MiB of float32 planes, 64 rows of a
# 16384 x 8192 panorama (a reader process holds one block at a time); a 1024 x 512 panorama
# is one block.
BLOCK_PIXELS = 1 << 20

# redirect_stdout swaps the process-wide sys.stdout: threads must take turns, or one thread's
# restore could leave another's buffer in place and swallow what the program prints later.
_STDOUT_LOCK = threading.Lock()

_EXR_MAGIC = b"\x76\x2f\x31\x01"
_HDR_MAGIC = b"#?"
_HDR_PROGRAMS = (b"RADIANCE", b"RGBE")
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

# Largest image decoded, in pixels (16384 x 16384): guards against absurd sizes in headers.
_MAX_PIXELS = 1 << 28
# First bytes read of a file: its magic, and as a rule an EXR's header and offset table.
_HEAD_BYTES = 1 << 16
# Bytes of a Radiance file read at a time, and the most its header may take.
_READ_BYTES = 1 << 22
# New-style RLE samples expanded at a time (the gather takes 25 bytes a sample).
_RLE_EXPAND_SAMPLES = 1 << 18
# Rows of a block checked at a time for NaN, infinite and negative values.
_SUSPECT_ROWS = 64

# A float32 whose bits, read as uint32, reach this is negative (sign bit), infinite or NaN:
# one integer maximum over a block tells whether it needs a closer look.
_NOT_FINITE_OR_NEGATIVE = np.uint32(0x7F800000)

# XYZ -> linear Rec. 709 / sRGB (D65 white), IEC 61966-2-1.
_XYZ_TO_REC709 = np.array(
    [
        [3.2404542, -1.5371385, -0.4985314],
        [-0.9692660, 1.8760108, 0.0415560],
        [0.0556434, -0.2040259, 1.0572252],
    ],
    dtype=np.float32,
)

# Radiance scanline limits for new-style RLE (MINELEN, MAXELEN) and the shortest run the
# encoder emits as a run (MINRUN); shorter repeats are cheaper as literals.
_RLE_MIN_LEN, _RLE_MAX_LEN, _RLE_MIN_RUN = 8, 0x7FFF, 4

# RGBE exponent -> scale of (mantissa + 0.5): 2**(e - 136), and 0 for e == 0.
_RGBE_SCALE = np.array([0.0] + [math.ldexp(1.0, e - 136) for e in range(1, 256)], np.float32)

_EXR_COMPRESSIONS = {
    member.name.removesuffix("_COMPRESSION").lower(): member
    for member in OpenEXR.Compression.__members__.values()
    if member.name.endswith("_COMPRESSION")
}
_EXR_COMPRESSIONS["none"] = _EXR_COMPRESSIONS.pop("no")
# Scanlines per chunk of the compressions stable since OpenEXR 2.2, keyed by the file's
# compression byte; newer codecs are left to the library's own checks.
_EXR_LINES_PER_CHUNK = {0: 1, 1: 1, 2: 1, 3: 16, 4: 32, 5: 16, 6: 32, 7: 32, 8: 32, 9: 256}
# Rows per block of a scanline file of another codec: every codec's chunk height divides it.
_EXR_LINES_FALLBACK = 256
# Channel pixel types of the file format (UINT, HALF, FLOAT).
_EXR_UINT, _EXR_HALF, _EXR_FLOAT = 0, 1, 2


@dataclass
class Panorama:
    """A validated panorama.

    Attributes:
        path: the path it was read from, as given.
        pixels: (H, W, 3) float32 linear RGB radiance, finite and >= 0, as stored; row 0 is
            the top.
        warnings: one-line notes about what was repaired or ignored while reading.
        projection: its layout (``projections.PROJECTIONS``; W = 2 H for ``latlong``).
    """

    path: str
    pixels: torch.Tensor
    warnings: list[str] = field(default_factory=list)
    projection: str = "latlong"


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


class _Malformed(Exception):
    """A decoding failure; the reader prefixes the path to its reason."""


class _OutOfData(Exception):
    """The bytes read so far end inside a scanline; the reason applies if the file does too."""


class PanoramaReader:
    """A panorama opened by :func:`open_panorama`: header read and checked, pixels to come.

    A context manager; closing it releases the file.

    Attributes:
        path: the path, as given.
        height, width: the size in pixels.
        projection: the image's layout (``projections.PROJECTIONS``), resolved from ``auto``.
        warnings: one-line notes about what was repaired or ignored; the note about clamped
            negative values is added once :meth:`blocks` has handed out the last block.
    """

    def __init__(
        self,
        path: str,
        source: _ExrSource | _HdrSource,
        warnings: list[str],
        projection: str = "latlong",
    ) -> None:
        self.path = path
        self.height, self.width = source.height, source.width
        self.projection = projection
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
        except _Malformed as error:
            raise LightfitError(f"{self.path}: {_one_line(str(error))}") from None
        if nan_pixels or inf_pixels:
            raise LightfitError(
                f"{self.path}: image holds {nan_pixels} NaN and {inf_pixels} infinite pixels "
                f"(of {self.height * self.width})"
            )
        if negative:
            self.warnings.append(f"clamped {negative} negative pixel values to zero")

    def close(self) -> None:
        """Release the file (and the decoder's hold on it)."""
        self._source.close()

    def __enter__(self) -> PanoramaReader:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def open_panorama(path: str | os.PathLike[str], projection: str = AUTO) -> PanoramaReader:
    """Open an HDR panorama or light probe (.exr or .hdr) for streaming.

    Reads the header and whatever else tells whether the file is whole (an EXR's chunk offset
    table), checks format, channels and size; the pixels are read by
    :meth:`PanoramaReader.blocks`.

    Args:
        path: the file; its format is told by its first bytes.
        projection: its layout, one of ``projections.CHOICES``; ``auto`` tells it by the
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
    source: _ExrSource | _HdrSource | None = None
    try:
        size = os.fstat(file.fileno()).st_size
        head = _read_at(file, 0, _HEAD_BYTES)
        if not head:
            raise LightfitError(f"{name}: file is empty")
        if head.startswith(_EXR_MAGIC):
            _check_suffix(name, ".exr", "an OpenEXR file", warnings)
            source = _ExrSource(name, _FileView(file, size, head), warnings)
            file.close()  # the bindings read the file themselves
        elif head.startswith(_HDR_MAGIC):
            _check_suffix(name, ".hdr", "a Radiance HDR file", warnings)
            source = _HdrSource(file, size, head)
        else:
            raise _Malformed(_unknown_format_reason(name, head))
        _check_size(source.height, source.width)
        try:
            layout = resolve_projection(projection, source.height, source.width)
        except ValueError as error:
            raise _Malformed(str(error)) from None
    except _Malformed as error:
        _close_all(file, source)
        raise LightfitError(f"{name}: {_one_line(str(error))}") from None
    except BaseException:
        _close_all(file, source)
        raise
    return PanoramaReader(name, source, warnings, layout)


def read_panorama(path: str | os.PathLike[str], projection: str = AUTO) -> Panorama:
    """Read and validate a whole HDR panorama or light probe (.exr or .hdr).

    Negative pixel values are clamped to zero, with a note in ``warnings``. The image is held
    whole (12 bytes a pixel); :func:`open_panorama` streams it instead.

    Args:
        path: the file; its format is told by its first bytes.
        projection: its layout (``projections.CHOICES``, see :func:`open_panorama`).

    Returns:
        The :class:`Panorama`, pixels (H, W, 3) float32 as stored, and its projection.

    Raises:
        LightfitError: ``"<path>: <reason>"`` (one line) for a missing, empty, unreadable,
            truncated or corrupt file, an unknown format, a size the projection cannot have,
            or NaN or infinite pixels.
    """
    with open_panorama(path, projection) as reader:
        pixels = np.empty((reader.height, reader.width, 3), dtype=np.float32)
        for block in reader.blocks():
            rows, cols = block.planes.shape[1:]
            window = pixels[block.row : block.row + rows, block.col : block.col + cols]
            window[...] = block.planes.transpose(1, 2, 0)
    return Panorama(reader.path, torch.from_numpy(pixels), reader.warnings, reader.projection)


def load_panorama(path: str | os.PathLike[str], projection: str = AUTO) -> torch.Tensor:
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


def write_exr(
    path: str | os.PathLike[str],
    image: np.ndarray | torch.Tensor,
    channels: str | Sequence[str] = "RGB",
    half: bool = False,
    compression: str = "zip",
) -> None:
    """Write an OpenEXR image with the official bindings (one part, scanlines).

    Args:
        path: the file to write.
        image: (H, W, C) array or tensor; C = number of channels. (H, W) is accepted for one
            channel.
        channels: one name per channel: a string gives one channel per letter ("RGB", "RGBA",
            "Y"), a sequence gives full names (``["diffuse.R", "diffuse.G", "diffuse.B"]``).
        half: store 16-bit half floats instead of 32-bit floats.
        compression: "zip" (default), "none", "rle", "zips", "piz", "pxr24", "b44", "b44a",
            "dwaa", "dwab", or any other codec the bindings know.

    Raises:
        LightfitError: ``"<path>: <reason>"`` for a bad image, channel list or compression,
            or when the file cannot be written.
    """
    name = os.fspath(path)
    names = list(channels)
    pixels = _as_numpy(image, name)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.ndim != 3 or pixels.shape[2] != len(names):
        raise LightfitError(
            f"{name}: expected an image of shape (H, W, {len(names)}) for channels "
            f"{','.join(names)}, got {tuple(pixels.shape)}"
        )
    if len(set(names)) != len(names) or not all(names):
        raise LightfitError(f"{name}: channel names must be distinct and non-empty, got {names}")
    if compression.lower() not in _EXR_COMPRESSIONS:
        known = ", ".join(sorted(_EXR_COMPRESSIONS))
        raise LightfitError(f"{name}: unknown EXR compression {compression!r} (known: {known})")
    dtype = np.float16 if half else np.float32
    planes = {
        channel: np.ascontiguousarray(pixels[:, :, i], dtype=dtype)
        for i, channel in enumerate(names)
    }
    header = {
        "compression": _EXR_COMPRESSIONS[compression.lower()],
        "type": OpenEXR.scanlineimage,
    }
    try:
        with _STDOUT_LOCK, contextlib.redirect_stdout(_stdio.StringIO()):
            OpenEXR.File(header, planes).write(name)
    except Exception as error:  # the bindings raise assorted types
        raise LightfitError(f"{name}: cannot write EXR file: {_one_line(str(error))}") from None


def write_hdr(
    path: str | os.PathLike[str],
    image: np.ndarray | torch.Tensor,
    rle: bool = True,
    orientation: str = "-Y +X",
) -> None:
    """Write a Radiance RGBE (.hdr) image.

    Values are encoded as Radiance's ``setcolr`` does (mantissas truncated, so reading back
    with the +0.5 of :func:`read_panorama` is unbiased, within about 0.4 % of each pixel's
    largest channel). Negative values are written as zero.

    Args:
        path: the file to write.
        image: (H, W, 3) linear RGB array or tensor; row 0 is the top of the image.
        rle: new-style run-length encoding (used only when scanlines are 8 to 32767 pixels
            long, as the format requires); ``False`` writes flat 4-byte pixels.
        orientation: the resolution line's axes, slow axis first: "-Y +X" (standard,
            top-down), "+Y +X" (bottom-up), "-Y -X" / "+Y -X" (mirrored), or the transposed
            "+X -Y", "+X +Y", "-X -Y", "-X +Y" (column by column). The pixels are laid out
            so any reader that honours the line sees the same image.

    Raises:
        LightfitError: ``"<path>: <reason>"`` for a bad image or orientation, NaN, infinite
            or too large values, or when the file cannot be written.
    """
    name = os.fspath(path)
    pixels = _as_numpy(image, name).astype(np.float32, copy=False)
    if pixels.ndim != 3 or pixels.shape[2] != 3:
        raise LightfitError(f"{name}: expected an image of shape (H, W, 3), got {pixels.shape}")
    if not np.isfinite(pixels).all():
        raise LightfitError(f"{name}: cannot write NaN or infinite values to an RGBE file")
    axes = _parse_orientation(orientation)
    if axes is None:
        raise LightfitError(
            f"{name}: unknown orientation {orientation!r} (expected e.g. '-Y +X' or '+Y +X')"
        )
    (slow_sign, slow_axis), (fast_sign, fast_axis) = axes
    height, width = pixels.shape[:2]
    rgbe = _float_to_rgbe(pixels, name)
    y_sign, x_sign = (slow_sign, fast_sign) if slow_axis == "Y" else (fast_sign, slow_sign)
    if y_sign == "+":
        rgbe = rgbe[::-1]
    if x_sign == "-":
        rgbe = rgbe[:, ::-1]
    if slow_axis == "X":
        rgbe = rgbe.transpose(1, 0, 2)
    scanlines = np.ascontiguousarray(rgbe)
    size = {"Y": height, "X": width}
    resolution = (
        f"{slow_sign}{slow_axis} {size[slow_axis]} {fast_sign}{fast_axis} {size[fast_axis]}\n"
    )
    header = f"#?RADIANCE\n# written by lightfit\nFORMAT=32-bit_rle_rgbe\n\n{resolution}"
    scan_len = scanlines.shape[1]
    if rle and _RLE_MIN_LEN <= scan_len <= _RLE_MAX_LEN:
        body = _rle_encode(scanlines)
    else:
        body = scanlines.tobytes()
    try:
        with open(name, "wb") as file:
            file.write(header.encode("ascii") + body)
    except OSError as error:
        raise LightfitError(f"{name}: cannot write HDR file: {error.strerror}") from None


# --- reading: files and validation -------------------------------------------------------


def _open_file(name: str) -> BinaryIO:
    if os.path.isdir(name):
        raise LightfitError(f"{name}: is a directory, expected a panorama file")
    try:
        return open(name, "rb", buffering=0)
    except FileNotFoundError:
        raise LightfitError(f"{name}: no such file or directory") from None
    except OSError as error:
        raise LightfitError(f"{name}: cannot read file: {error.strerror or error}") from None


def _read_at(file: BinaryIO, offset: int, length: int) -> bytes:
    """Up to ``length`` bytes of ``file`` from ``offset`` (fewer only where the file ends)."""
    try:
        file.seek(offset)
        parts = []
        while length > 0:
            part = file.read(length)
            if not part:
                break
            parts.append(part)
            length -= len(part)
    except OSError as error:
        raise _Malformed(f"cannot read file: {error.strerror or error}") from None
    return b"".join(parts)


class _FileView:
    """An open file's first bytes, kept, and any others read where they are needed."""

    def __init__(self, file: BinaryIO, size: int, head: bytes) -> None:
        self.file, self.size, self.head = file, size, head

    def read(self, offset: int, length: int) -> bytes:
        if offset + length <= len(self.head):
            return self.head[offset : offset + length]
        return _read_at(self.file, offset, length)

    def grow_head(self) -> bool:
        """Keep four times as many first bytes; False when the whole file is kept already."""
        if len(self.head) >= self.size:
            return False
        self.head = _read_at(self.file, 0, min(self.size, 4 * len(self.head)))
        return True


def _close_all(file: BinaryIO, source: _ExrSource | _HdrSource | None) -> None:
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
        raise _Malformed(f"image has zero size ({width}x{height})")


def _one_line(text: str) -> str:
    return " ".join(text.split()) or "unknown error"


def _as_numpy(image: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    if isinstance(image, torch.Tensor):
        tensor = image.detach().cpu()
        return (tensor.float() if tensor.dtype == torch.bfloat16 else tensor).numpy()
    if isinstance(image, np.ndarray):
        return image
    raise LightfitError(
        f"{name}: expected a numpy array or torch tensor, got {type(image).__name__}"
    )


def _float32_planes(samples: Sequence[np.ndarray]) -> np.ndarray:
    """(3, rows, cols) float32 from three read-only (rows, cols) half or float arrays.

    torch converts half to float about five times faster than numpy here. It warns once that
    the arrays (views of the decoder's bytes) are read-only; they are only read.
    """
    planes = np.empty((3, *samples[0].shape), dtype=np.float32)
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore", UserWarning)
        for plane, values in zip(torch.from_numpy(planes), samples, strict=True):
            plane.copy_(torch.from_numpy(values))
    return planes


# --- OpenEXR ----------------------------------------------------------------------------


@contextlib.contextmanager
def _exr_library_call() -> Iterator[None]:
    """Around every call into the bindings: their prints kept off stdout, errors one line.

    The bindings print their warnings with Python's print: stdout must stay clean for the
    CLI's JSON, so what they said goes into the error message instead.
    """
    log = _stdio.StringIO()
    try:
        with _STDOUT_LOCK, contextlib.redirect_stdout(log):
            yield
    except _Malformed:
        raise
    except Exception as error:  # the bindings raise OSError, RuntimeError, TypeError...
        said = _one_line(f"{log.getvalue()} {error}".replace("Warning: ", ""))
        raise _Malformed(f"corrupt OpenEXR file ({said})") from None


class _ExrSource:
    """The first part of an OpenEXR file, decoded by the bindings a block of chunks at a time."""

    def __init__(self, name: str, view: _FileView, warnings: list[str]) -> None:
        attributes, tiled = _check_exr_structure(view)
        window = attributes.get("dataWindow", b"")
        if len(window) != 16:
            raise _Malformed("corrupt OpenEXR header (no valid dataWindow)")
        x_min, self._y_min, x_max, y_max = struct.unpack("<4i", window)
        self.width, self.height = x_max - x_min + 1, y_max - self._y_min + 1
        if attributes.get("envmap", b"\x00")[:1] == b"\x01":
            raise _Malformed("is a cube-map environment, expected a latitude-longitude panorama")
        channels = _exr_channel_list(attributes.get("channels", b""))
        names = _exr_rgb_names(list(channels), warnings)
        self._names = list(dict.fromkeys(names))  # Y once for a grey image
        self._planes = [self._names.index(name) for name in names]
        for channel in self._names:
            pixel_type, x_sampling, y_sampling = channels[channel]
            if (x_sampling, y_sampling) != (1, 1):
                raise _Malformed(
                    f"channel {channel} holds {self.width // max(x_sampling, 1)}x"
                    f"{self.height // max(y_sampling, 1)} samples but the data window is "
                    f"{self.width}x{self.height} (subsampled channels are not supported)"
                )
        half = all(channels[channel][0] == _EXR_HALF for channel in self._names)
        self._pixel_type = Imath.PixelType(Imath.PixelType.HALF if half else Imath.PixelType.FLOAT)
        self._dtype = np.float16 if half else np.float32
        if tiled:
            tiles = attributes.get("tiles", b"")
            if len(tiles) != 9:
                raise _Malformed("corrupt OpenEXR header (tiled image without tile description)")
            self._rows_per_chunk = max(1, struct.unpack("<IIB", tiles)[1])
        else:
            compression = (attributes.get("compression", b"") or b"\x00")[0]
            self._rows_per_chunk = _EXR_LINES_PER_CHUNK.get(compression, _EXR_LINES_FALLBACK)
        self._file: OpenEXR.InputFile | None = None
        if self.width > 0 and self.height > 0:
            with _exr_library_call():
                self._file = OpenEXR.InputFile(name)

    def blocks(self, max_pixels: int) -> Iterator[tuple[int, int, np.ndarray]]:
        # The bindings decode whole chunks: ask for whole ones, hand them out in blocks.
        block_rows = max(1, max_pixels // self.width)
        rows = max(1, block_rows // self._rows_per_chunk) * self._rows_per_chunk
        for top in range(0, self.height, rows):
            count = min(rows, self.height - top)
            first = self._y_min + top
            with _exr_library_call():
                data = self._file.channels(self._names, self._pixel_type, first, first + count - 1)
            samples = [
                np.frombuffer(data[i], dtype=self._dtype).reshape(count, self.width)
                for i in self._planes
            ]
            for start in range(0, count, block_rows):
                planes = _float32_planes([plane[start : start + block_rows] for plane in samples])
                yield top + start, 0, planes
                del planes  # no block outlives its turn: one in memory at a time
            del data, samples

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _exr_channel_list(value: bytes) -> dict[str, tuple[int, int, int]]:
    """Channel name -> (pixel type, x sampling, y sampling) of a ``chlist`` attribute."""
    channels: dict[str, tuple[int, int, int]] = {}
    position = 0
    while position < len(value) and value[position] != 0:
        name_end = value.find(b"\x00", position)
        if name_end < 0 or name_end + 17 > len(value):
            raise _Malformed("corrupt OpenEXR header (bad channel list)")
        pixel_type, _, x_sampling, y_sampling = struct.unpack_from("<iI2i", value, name_end + 1)
        if pixel_type not in (_EXR_UINT, _EXR_HALF, _EXR_FLOAT):
            raise _Malformed("corrupt OpenEXR header (bad channel list)")
        channels[value[position:name_end].decode("latin-1")] = (pixel_type, x_sampling, y_sampling)
        position = name_end + 17
    return channels


def _exr_rgb_names(names: list[str], warnings: list[str]) -> list[str]:
    """The channels that give R, G, B: an RGB set, or a lone Y three times."""
    layers: dict[str, set[str]] = {}
    for name in names:
        prefix, _, suffix = name.rpartition(".")
        layers.setdefault(prefix, set()).add(suffix)

    def layer_with(wanted: set[str], what: str) -> str | None:
        # The default (unprefixed) layer wins; otherwise exactly one named layer may match.
        candidates = sorted(prefix for prefix, suffixes in layers.items() if wanted <= suffixes)
        if "" in candidates:
            return ""
        if len(candidates) > 1:
            raise _Malformed(
                f"holds several {what} layers ({', '.join(candidates)}); cannot tell which to use"
            )
        return candidates[0] if candidates else None

    rgb_layer = layer_with({"R", "G", "B"}, "RGB")
    if rgb_layer is not None:
        return [f"{rgb_layer}.{c}" if rgb_layer else c for c in "RGB"]
    grey_layer = layer_with({"Y"}, "Y")
    if grey_layer is None:
        found = ", ".join(sorted(names)) or "none"
        raise _Malformed(f"has no R, G, B or Y channels (channels: {found})")
    if {"RY", "BY"} & layers[grey_layer]:
        warnings.append("luminance/chroma image: read its luminance (Y) only, as grey")
    return [f"{grey_layer}.Y" if grey_layer else "Y"] * 3


def _check_exr_structure(view: _FileView) -> tuple[dict[str, bytes], bool]:
    """Check that every chunk the offset tables point to lies inside the file.

    Truncated files are reported here, by our own reading of the layout (OpenEXR file
    format, "File Layout"), rather than left to the library, which writes its complaints to
    the process's stderr. Layouts this does not know (new codecs without a ``chunkCount``
    attribute) pass through to the library. Only the headers, the offset tables and each
    chunk's leading size field are read.

    Returns:
        The attributes (name -> raw value) of the first part's header, and whether that part
        is tiled.
    """
    size = view.size
    if size < 8:
        raise _Malformed("truncated OpenEXR file (no version field)")
    flags = int.from_bytes(view.head[4:8], "little")
    single_tiled, deep, multipart = bool(flags & 0x200), bool(flags & 0x800), bool(flags & 0x1000)
    while True:
        try:
            headers, position = _exr_headers(view.head, multipart)
            break
        except _OutOfData as error:
            if not view.grow_head():
                raise _Malformed(str(error)) from None
    first_type = headers[0].get("type", b"tiledimage" if single_tiled else b"scanlineimage")
    if deep or first_type.startswith(b"deep"):
        raise _Malformed("deep OpenEXR images are not supported")
    first_tiled = _exr_is_tiled(headers[0], single_tiled)
    chunk_counts = [_exr_chunk_count(attributes, single_tiled) for attributes in headers]
    if None in chunk_counts:
        return headers[0], first_tiled
    if min(chunk_counts) < 0:
        raise _Malformed("corrupt OpenEXR header (negative chunkCount)")
    table_end = position + 8 * sum(chunk_counts)
    if table_end > size:
        raise _Malformed(
            f"truncated OpenEXR file ({size} bytes, ends inside its chunk offset table)"
        )
    table = view.read(position, table_end - position)
    offsets = np.frombuffer(table, dtype="<u8").astype(np.int64)  # >= 2**63 turns negative
    missing = int((offsets == 0).sum())
    if missing:
        raise _Malformed(
            f"incomplete OpenEXR file ({missing} of {offsets.size} chunk offsets are unset)"
        )
    part_numbers = np.repeat(np.arange(len(headers)), chunk_counts)
    tiled = np.array([_exr_is_tiled(h, single_tiled) for h in headers], dtype=bool)[part_numbers]
    # Chunk leader: [part number] + (y) or (tile x, y, level x, y), then the data size.
    size_at = offsets + 4 * multipart + np.where(tiled, 16, 4)
    outside = (offsets < table_end) | (size_at + 4 > size)
    if not outside.any():
        packed = _exr_data_sizes(view, size_at)
        outside = (packed > 0x7FFFFFFF) | (size_at + 4 + packed > size)
    if outside.any():
        chunk = int(np.flatnonzero(outside)[0])
        raise _Malformed(
            f"truncated OpenEXR file ({size} bytes): chunk {chunk + 1} of {offsets.size} "
            f"lies past its end"
        )
    return headers[0], first_tiled


def _exr_data_sizes(view: _FileView, size_at: np.ndarray) -> np.ndarray:
    """The uint32 little-endian data-size fields at the given offsets of the file."""
    if size_at.size and int(size_at.max()) + 4 <= len(view.head):
        buffer = np.frombuffer(view.head, dtype=np.uint8)
        return sum(buffer[size_at + k].astype(np.int64) << (8 * k) for k in range(4))
    fields = b"".join(view.read(int(offset), 4) for offset in size_at)
    return np.frombuffer(fields, dtype="<u4").astype(np.int64)


def _exr_headers(data: bytes, multipart: bool) -> tuple[list[dict[str, bytes]], int]:
    """The attributes of every part's header, and where the offset tables begin."""
    position = 8
    headers = []
    while True:
        attributes, position = _exr_header(data, position)
        headers.append(attributes)
        if not multipart:
            return headers, position
        if position >= len(data):
            raise _OutOfData("truncated OpenEXR file (inside the headers)")
        if data[position] == 0:
            return headers, position + 1


def _exr_header(data: bytes, position: int) -> tuple[dict[str, bytes], int]:
    """Attributes (name -> raw value) of one header starting at ``position``, and its end."""
    attributes: dict[str, bytes] = {}
    size = len(data)
    while True:
        if position >= size:
            raise _OutOfData("truncated OpenEXR file (inside its header)")
        if data[position] == 0:
            return attributes, position + 1
        name_end = data.find(b"\x00", position)
        type_end = data.find(b"\x00", name_end + 1) if name_end >= 0 else -1
        if type_end < 0 or type_end + 5 > size:
            raise _OutOfData("truncated OpenEXR file (inside its header)")
        (length,) = struct.unpack_from("<i", data, type_end + 1)
        value_start = type_end + 5
        if length < 0:
            raise _Malformed("truncated OpenEXR file (inside its header)")
        if value_start + length > size:
            raise _OutOfData("truncated OpenEXR file (inside its header)")
        name = data[position:name_end].decode("latin-1")
        attributes[name] = data[value_start : value_start + length]
        position = value_start + length


def _exr_is_tiled(attributes: dict[str, bytes], single_tiled: bool) -> bool:
    if "type" in attributes:
        return attributes["type"].rstrip(b"\x00") == b"tiledimage"
    return single_tiled


def _exr_chunk_count(attributes: dict[str, bytes], single_tiled: bool) -> int | None:
    """Number of chunks of one part, or None where the layout is not known here."""
    if "chunkCount" in attributes:
        if len(attributes["chunkCount"]) != 4:
            raise _Malformed("corrupt OpenEXR header (bad chunkCount)")
        return struct.unpack("<i", attributes["chunkCount"])[0]
    window = attributes.get("dataWindow", b"")
    if len(window) != 16:
        raise _Malformed("corrupt OpenEXR header (no valid dataWindow)")
    x_min, y_min, x_max, y_max = struct.unpack("<4i", window)
    width, height = x_max - x_min + 1, y_max - y_min + 1
    if width <= 0 or height <= 0:
        raise _Malformed(f"image has zero size (data window {width}x{height})")
    if _exr_is_tiled(attributes, single_tiled):
        tiles = attributes.get("tiles", b"")
        if len(tiles) != 9:
            raise _Malformed("corrupt OpenEXR header (tiled image without tile description)")
        tile_w, tile_h, mode = struct.unpack("<IIB", tiles)
        return _exr_tile_count(width, height, tile_w, tile_h, mode & 0x0F, mode >> 4)
    compression = attributes.get("compression", b"\x00")[:1]
    lines = _EXR_LINES_PER_CHUNK.get(compression[0]) if compression else None
    return None if lines is None else -(-height // lines)


def _exr_tile_count(
    width: int, height: int, tile_w: int, tile_h: int, level_mode: int, round_up: int
) -> int | None:
    """Tiles over all levels (ImfTiledMisc: ONE_LEVEL, MIPMAP_LEVELS, RIPMAP_LEVELS)."""
    if tile_w == 0 or tile_h == 0 or level_mode > 2:
        return None

    def levels(n: int) -> int:
        return (n - 1).bit_length() + 1 if round_up else n.bit_length()

    def tiles(n: int, level: int, tile: int) -> int:
        level_size = max((n + (1 << level) - 1) >> level if round_up else n >> level, 1)
        return -(-level_size // tile)

    if level_mode == 0:
        return tiles(width, 0, tile_w) * tiles(height, 0, tile_h)
    if level_mode == 1:
        count = levels(max(width, height))
        return sum(tiles(width, lv, tile_w) * tiles(height, lv, tile_h) for lv in range(count))
    x_tiles = sum(tiles(width, lv, tile_w) for lv in range(levels(width)))
    y_tiles = sum(tiles(height, lv, tile_h) for lv in range(levels(height)))
    return x_tiles * y_tiles


# --- Radiance RGBE ----------------------------------------------------------------------

_RESOLUTION = re.compile(rb"([+-])([XY])\s+(\d+)\s+([+-])([XY])\s+(\d+)")


class _ByteStream:
    """The bytes of a file from a position on, read in pieces: ``data[position:]`` is unread."""

    def __init__(self, file: BinaryIO, start: int) -> None:
        self.file = file
        self.data = b""
        self.position = 0
        self.at_end = False
        file.seek(start)

    def more(self) -> None:
        """Append the next piece of the file, keeping what is not consumed yet."""
        try:
            piece = self.file.read(_READ_BYTES)
        except OSError as error:
            raise _Malformed(f"cannot read file: {error.strerror or error}") from None
        self.at_end = not piece
        self.data = self.data[self.position :] + piece
        self.position = 0

    def peek(self, length: int) -> bytes:
        """The next ``length`` bytes, fewer where the file ends, left unread."""
        while len(self.data) - self.position < length and not self.at_end:
            self.more()
        return self.data[self.position : self.position + length]

    def take(self, length: int) -> bytes:
        """The next ``length`` bytes, fewer where the file ends."""
        taken = self.peek(length)
        self.position += len(taken)
        return taken


class _HdrSource:
    """A Radiance RGBE / XYZE file, decoded here a block of scanlines at a time."""

    def __init__(self, file: BinaryIO, size: int, head: bytes) -> None:
        self._file = file
        data = head
        while True:
            header_end = data.find(b"\n\n")
            resolution_end = data.find(b"\n", header_end + 2) if header_end >= 0 else -1
            if resolution_end >= 0 or len(data) >= min(size, _READ_BYTES):
                break
            data = _read_at(file, 0, min(size, _READ_BYTES, 4 * len(data)))
        if header_end < 0:
            raise _Malformed("truncated or malformed Radiance HDR header (no blank line ends it)")
        lines = data[:header_end].split(b"\n")
        program = lines[0][2:].strip()
        if program not in _HDR_PROGRAMS:
            raise _Malformed(
                f"unsupported Radiance header {lines[0][:40].decode('latin-1')!r} "
                f"(expected #?RADIANCE or #?RGBE)"
            )
        self._is_xyze, exposure, color_correction = _hdr_variables(lines[1:])
        factors = exposure * color_correction
        self._factors = factors.astype(np.float32) if (factors != 1.0).any() else None
        if resolution_end < 0:
            raise _Malformed("truncated Radiance HDR file (no resolution line)")
        resolution = data[header_end + 2 : resolution_end].strip()
        match = _RESOLUTION.fullmatch(resolution)
        if match is None or match[2] == match[5]:
            raise _Malformed(
                f"bad Radiance resolution line {resolution[:40].decode('latin-1')!r} "
                f"(expected e.g. '-Y 512 +X 1024')"
            )
        slow_sign, self._slow_axis, n_scan, fast_sign, _, scan_len = (
            group.decode("ascii") for group in match.groups()
        )
        self._n_scan, self._scan_len = int(n_scan), int(scan_len)
        if self._n_scan * self._scan_len > _MAX_PIXELS:
            raise _Malformed(f"image of {n_scan}x{scan_len} pixels is too large to read")
        if self._slow_axis == "Y":
            self.height, self.width = self._n_scan, self._scan_len
            self._y_sign, self._x_sign = slow_sign, fast_sign
        else:
            self.height, self.width = self._scan_len, self._n_scan
            self._y_sign, self._x_sign = fast_sign, slow_sign
        self._start = resolution_end + 1

    def blocks(self, max_pixels: int) -> Iterator[tuple[int, int, np.ndarray]]:
        block_scans = max(1, max_pixels // self._scan_len)
        stream = _ByteStream(self._file, self._start)
        first = stream.peek(4)
        new_style = _RLE_MIN_LEN <= self._scan_len <= _RLE_MAX_LEN and _is_rle_start(first, 0)
        stored = _rle_blocks if new_style else _old_rle_blocks
        for scan, rgbe in stored(stream, self._n_scan, self._scan_len, block_scans):
            yield self._oriented(scan, self._rgb_planes(rgbe))
            del rgbe

    def close(self) -> None:
        self._file.close()

    def _rgb_planes(self, rgbe: np.ndarray) -> np.ndarray:
        """(n, 4, L) uint8 R, G, B, E planes of n scanlines -> (3, n, L) float32 linear RGB."""
        scale = _RGBE_SCALE[rgbe[:, 3]]
        planes = np.empty((3, *scale.shape), dtype=np.float32)
        for channel in range(3):
            np.add(rgbe[:, channel], np.float32(0.5), out=planes[channel], dtype=np.float32)
            planes[channel] *= scale
        if self._factors is not None:
            planes /= self._factors[:, None, None]
        if self._is_xyze:
            planes = np.tensordot(_XYZ_TO_REC709, planes, axes=1)
        return planes

    def _oriented(self, scan: int, planes: np.ndarray) -> tuple[int, int, np.ndarray]:
        """Place stored scanlines ``scan``, ``scan + 1``, ... in the image, as rows or columns."""
        count = planes.shape[1]
        if self._slow_axis == "X":
            planes = planes.transpose(0, 2, 1)
        if self._y_sign == "+":
            planes = planes[:, ::-1]
        if self._x_sign == "-":
            planes = planes[:, :, ::-1]
        planes = np.ascontiguousarray(planes)
        if self._slow_axis == "Y":
            return (scan if self._y_sign == "-" else self.height - scan - count), 0, planes
        return 0, (scan if self._x_sign == "+" else self.width - scan - count), planes


def _hdr_variables(lines: list[bytes]) -> tuple[bool, float, np.ndarray]:
    """(is XYZE, product of EXPOSURE values, (3,) product of COLORCORR values) of a header."""
    is_xyze = False
    exposure = 1.0
    color_correction = np.ones(3, dtype=np.float64)
    for raw in lines:
        line = raw.strip().decode("latin-1")
        key, sep, value = line.partition("=")
        if not sep or line.startswith("#"):
            continue
        key, value = key.strip().upper(), value.strip()
        if key == "FORMAT":
            if value not in ("32-bit_rle_rgbe", "32-bit_rle_xyze"):
                raise _Malformed(
                    f"unsupported Radiance FORMAT={value[:40]} "
                    f"(expected 32-bit_rle_rgbe or 32-bit_rle_xyze)"
                )
            is_xyze = value == "32-bit_rle_xyze"
        elif key == "EXPOSURE":
            exposure *= _positive_floats(value, 1, line)[0]
        elif key == "COLORCORR":
            color_correction *= _positive_floats(value, 3, line)
    if not (0.0 < exposure < math.inf) or not np.isfinite(color_correction).all():
        raise _Malformed("Radiance EXPOSURE / COLORCORR values multiply to an unusable factor")
    return is_xyze, exposure, color_correction


def _positive_floats(text: str, count: int, line: str) -> list[float]:
    try:
        values = [float(word) for word in text.split()]
    except ValueError:
        values = []
    if len(values) != count or not all(0.0 < v < math.inf for v in values):
        raise _Malformed(
            f"bad Radiance header line {line[:60]!r} (expected {count} positive numbers)"
        )
    return values


def _rle_blocks(
    stream: _ByteStream, n_scan: int, scan_len: int, block_scans: int
) -> Iterator[tuple[int, np.ndarray]]:
    """(first scanline, (n, 4, scan_len) uint8 planes) of a file whose first scanline is RLE.

    New-style RLE is parsed by :func:`_rle_controls` and expanded by :func:`_rle_expand`, as
    many scanlines at a time as the bytes read so far hold whole.
    """
    for first in range(0, n_scan, block_scans):
        count = min(block_scans, n_scan - first)
        planes = np.empty((count, 4, scan_len), dtype=np.uint8)
        done = 0
        while done < count:
            buffer = np.frombuffer(stream.data, dtype=np.uint8)
            wanted = min(count - done, max(1, _RLE_EXPAND_SAMPLES // (4 * scan_len)))
            controls, rle_rows, old_rows, parsed, stream.position = _rle_controls(
                buffer, stream.data, stream.position, first + done, wanted, scan_len
            )
            if rle_rows:
                expanded = _rle_expand(buffer, controls, len(rle_rows), scan_len, first + done)
                planes[[done + row for row in rle_rows]] = expanded
            for row, pixels in old_rows.items():
                planes[done + row] = pixels.T
            done += parsed
            del buffer
            if parsed < wanted:
                if stream.at_end:
                    raise _Malformed(
                        f"truncated Radiance HDR file (pixel data ends in scanline "
                        f"{first + done + 1} of {n_scan})"
                    )
                stream.more()
        yield first, planes


def _rle_controls(
    buffer: np.ndarray, data: bytes, position: int, first_scan: int, count: int, scan_len: int
) -> tuple[np.ndarray, list[int], dict[int, np.ndarray], int, int]:
    """Positions of the control bytes of up to ``count`` scanlines of new-style RLE.

    The byte stream can only be walked in order, so this is a Python loop kept to the
    minimum (one list append per run): a scanline's four channels are consecutive, so its runs
    form one chain covering 4 * scan_len samples; :func:`_rle_expand` checks the channel
    boundaries afterwards. Scanlines without a new-style header are old-style RLE, as in
    Radiance's ``freadcolrs``. The walk stops before the first scanline that ``data`` does not
    hold whole.

    Returns:
        control positions in file order, the rows (counted from ``first_scan``) they fill, in
        order, row -> (scan_len, 4) RGBE of the old-style rows, the number of scanlines read,
        and the position after them.
    """
    controls: list[int] = []
    append = controls.append
    rle_rows: list[int] = []
    old_rows: dict[int, np.ndarray] = {}
    target = 4 * scan_len
    end = len(data)
    for row in range(count):
        start, kept = position, len(controls)
        try:
            if not _is_rle_start(data, position):
                old_rows[row], position = _decode_old_rle(buffer, position, scan_len)
                continue
            if (data[position + 2] << 8) | data[position + 3] != scan_len:
                raise _Malformed(
                    f"corrupt Radiance RLE data (scanline {first_scan + row + 1} has the "
                    f"wrong length)"
                )
            position += 4
            filled = 0
            while filled < target:
                code = data[position]
                append(position)
                if code > 128:
                    filled += code - 128
                    position += 2
                else:
                    filled += code
                    position += code + 1
        except (IndexError, _OutOfData):
            position = end + 1
        if position > end:
            del controls[kept:]
            return np.asarray(controls, dtype=np.intp), rle_rows, old_rows, row, start
        if filled != target:
            scan = first_scan + row + 1
            raise _Malformed(f"corrupt Radiance RLE data (scanline {scan} overruns)")
        rle_rows.append(row)
    return np.asarray(controls, dtype=np.intp), rle_rows, old_rows, count, position


def _rle_expand(
    buffer: np.ndarray, controls: np.ndarray, n_rows: int, scan_len: int, first_scan: int
) -> np.ndarray:
    """Expand new-style RLE into (n_rows, 4, scan_len) uint8 channel planes.

    One gather: output sample k of control j is ``buffer[control_j + 1]`` for a run and
    ``buffer[control_j + 1 + k - first_j]`` for a literal, first_j being the control's first
    output sample.
    """
    codes = buffer[controls].astype(np.intp)
    is_run = codes > 128
    counts = np.where(is_run, codes - 128, codes)
    first = np.cumsum(counts) - counts
    # Radiance rejects a run that spills from one channel into the next.
    crossing = (counts > 0) & (first // scan_len != (first + counts - 1) // scan_len)
    if crossing.any():
        scan = first_scan + int(first[np.flatnonzero(crossing)[0]]) // (4 * scan_len)
        raise _Malformed(f"corrupt Radiance RLE data (scanline {scan + 1} overruns a channel)")
    base = np.where(is_run, controls + 1, controls + 1 - first)
    index = np.repeat(base, counts)
    index += np.arange(index.size) * np.repeat(~is_run, counts)
    return buffer[index].reshape(n_rows, 4, scan_len)


def _is_rle_start(data: bytes, position: int) -> bool:
    head = data[position : position + 3]
    return len(head) == 3 and head[0] == 2 and head[1] == 2 and head[2] < 128


def _old_rle_runs(
    stored: np.ndarray, previous: np.ndarray | None, repeats_before: int
) -> tuple[np.ndarray, np.ndarray]:
    """Values and counts of old-style RLE / flat pixels.

    A stored pixel (1, 1, 1, n) repeats the previous pixel n << shift times, the shift
    growing by 8 over consecutive repeat pixels (Radiance's ``oldreadcolrs``).

    Args:
        stored: (m, 4) uint8 stored pixels.
        previous: the pixel before them (None at the start of the data), which repeat pixels
            at the start of ``stored`` repeat; repeats_before: how many repeat pixels came
            just before ``stored`` (their shifts carry on).

    Returns:
        (m, 4) uint8 value and (m,) int64 count of output pixels of each stored pixel.
    """
    repeat = (stored[:, 0] == 1) & (stored[:, 1] == 1) & (stored[:, 2] == 1)
    if not repeat.any():
        return stored, np.ones(len(stored), dtype=np.int64)
    # Position of each repeat pixel within its run of consecutive repeat pixels.
    index = np.arange(len(stored))
    last_plain = np.maximum.accumulate(np.where(repeat, -1, index))
    in_run = np.where(last_plain < 0, repeats_before + index, index - last_plain - 1)
    shift = np.where(repeat, in_run, 0)
    if (previous is None and (repeat & (last_plain < 0)).any()) or (shift > 3).any():
        raise _Malformed("corrupt Radiance old-style RLE data (bad repeat count)")
    counts = np.where(repeat, stored[:, 3].astype(np.int64) << (8 * shift), 1)
    pool = stored if previous is None else np.concatenate((previous[None], stored))
    source = np.where(repeat, last_plain, index) + (previous is not None)
    return pool[source], counts


def _decode_old_rle(buffer: np.ndarray, position: int, n_pixels: int) -> tuple[np.ndarray, int]:
    """Decode one scanline of ``n_pixels`` old-style RLE / flat pixels at ``position``.

    Returns:
        (n_pixels, 4) uint8 RGBE and the position after the last byte used.

    Raises:
        _OutOfData: the buffer ends first.
    """
    available = min((len(buffer) - position) // 4, n_pixels)
    stored = buffer[position : position + 4 * available].reshape(-1, 4)
    values, counts = _old_rle_runs(stored, None, 0)
    produced = np.cumsum(counts)
    if available == 0 or produced[-1] < n_pixels:
        raise _OutOfData
    used = int(np.searchsorted(produced, n_pixels)) + 1
    counts = counts[:used].copy()
    counts[-1] -= int(produced[used - 1]) - n_pixels
    return np.repeat(values[:used], counts, axis=0), position + 4 * used


def _old_rle_blocks(
    stream: _ByteStream, n_scan: int, scan_len: int, block_scans: int
) -> Iterator[tuple[int, np.ndarray]]:
    """(first scanline, (n, 4, scan_len) uint8 planes) of a file of old-style RLE / flat pixels.

    The file is one stream of pixels (a repeat may run on into the next scanline), read a
    piece at a time; each piece's runs are expanded a block at a time, so a long repeat never
    takes more memory than a block.
    """
    total = n_scan * scan_len
    block_pixels = block_scans * scan_len
    block = np.empty((min(block_pixels, total), 4), dtype=np.uint8)
    filled = done = 0  # pixels in the block, and in the blocks handed out before it
    previous: np.ndarray | None = None
    repeats_before = 0
    while done + filled < total:
        # A piece of the file at a time (its runs take 20 bytes a pixel), and no more stored
        # pixels than output pixels remain: what follows the image is not read.
        wanted = min(max(1, _READ_BYTES // 16), total - done - filled)
        piece = stream.take(4 * wanted)
        if len(piece) < 4:
            raise _Malformed(_truncated_hdr(done + filled, total))
        stored = np.frombuffer(piece, dtype=np.uint8, count=len(piece) // 4 * 4).reshape(-1, 4)
        values, counts = _old_rle_runs(stored, previous, repeats_before)
        ends = np.cumsum(counts)  # output pixels of the piece up to each stored pixel
        emitted = 0
        while emitted < ends[-1] and done + filled < total:
            stop = min(int(ends[-1]), emitted + len(block) - filled)
            first = int(np.searchsorted(ends, emitted, side="right"))
            last = int(np.searchsorted(ends, stop, side="left")) + 1
            overlap = np.minimum(ends[first:last], stop) - np.maximum(
                ends[first:last] - counts[first:last], emitted
            )
            block[filled : filled + stop - emitted] = np.repeat(values[first:last], overlap, 0)
            filled += stop - emitted
            emitted = stop
            if filled == len(block):
                planes = block.reshape(-1, scan_len, 4).transpose(0, 2, 1)
                yield done // scan_len, planes
                done += filled
                filled = 0
                block = np.empty((min(block_pixels, total - done), 4), dtype=np.uint8)
        repeat = (stored[:, 0] == 1) & (stored[:, 1] == 1) & (stored[:, 2] == 1)
        plain = np.flatnonzero(~repeat)
        if plain.size:
            previous = stored[plain[-1]].copy()
            repeats_before = len(stored) - 1 - int(plain[-1])
        else:
            repeats_before += len(stored)


def _truncated_hdr(decoded: int, total: int) -> str:
    return f"truncated Radiance HDR file (pixel data ends after {decoded} of {total} pixels)"


# --- Radiance RGBE: writing -------------------------------------------------------------


def _parse_orientation(text: str) -> tuple[tuple[str, str], tuple[str, str]] | None:
    match = re.fullmatch(r"\s*([+-])([XY])\s+([+-])([XY])\s*", text.upper())
    if match is None or match[2] == match[4]:
        return None
    return (match[1], match[2]), (match[3], match[4])


def _float_to_rgbe(pixels: np.ndarray, name: str) -> np.ndarray:
    """(H, W, 3) float -> (H, W, 4) uint8 RGBE, as Radiance's ``setcolr``."""
    rgb = np.maximum(pixels.astype(np.float64), 0.0)
    largest = rgb.max(axis=-1)
    mantissa, exponent = np.frexp(largest)
    if (exponent > 127).any():
        raise LightfitError(f"{name}: values of 2**127 or more do not fit in an RGBE file")
    visible = largest > 1e-32
    scale = np.where(visible, mantissa * 255.9999 / np.where(visible, largest, 1.0), 0.0)
    rgbe = np.zeros(pixels.shape[:2] + (4,), dtype=np.uint8)
    rgbe[..., :3] = (rgb * scale[..., None]).astype(np.uint8)
    rgbe[..., 3] = np.where(visible, exponent + 128, 0).astype(np.uint8)
    return rgbe


def _rle_encode(scanlines: np.ndarray) -> bytes:
    """New-style RLE bytes of (n_scan, scan_len, 4) uint8 RGBE scanlines."""
    scan_len = scanlines.shape[1]
    header = bytes((2, 2, scan_len >> 8, scan_len & 0xFF))
    out = bytearray()
    for scanline in scanlines:
        out += header
        for component in scanline.T:
            out += _rle_encode_row(component)
    return bytes(out)


def _rle_encode_row(row: np.ndarray) -> bytes:
    """Runs of >= 4 equal bytes as (128 + n, byte), everything else as literals of <= 128."""
    raw = row.tobytes()
    change = np.flatnonzero(row[1:] != row[:-1]) + 1
    starts = np.concatenate(([0], change)).tolist()
    ends = np.concatenate((change, [len(raw)])).tolist()
    out = bytearray()
    literal_from = 0

    def flush_literal(stop: int) -> None:
        for begin in range(literal_from, stop, 128):
            chunk = raw[begin : min(begin + 128, stop)]
            out.append(len(chunk))
            out.extend(chunk)

    for start, end in zip(starts, ends, strict=True):
        if end - start < _RLE_MIN_RUN:
            continue
        flush_literal(start)
        for begin in range(start, end, 127):
            out += bytes((128 + min(127, end - begin), raw[start]))
        literal_from = end
    flush_literal(len(raw))
    return bytes(out)
