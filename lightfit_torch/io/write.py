"""Writing images: OpenEXR with the official bindings, Radiance RGBE (.hdr) encoded here.

:func:`write_exr` writes one part of scanlines, half or float, any codec the bindings know;
:func:`write_hdr` encodes as Radiance's ``setcolr`` does, new-style RLE or flat pixels, in
any of the eight orientations of the resolution line. Errors are
:class:`~lightfit_torch.errors.LightfitError` with a one-line ``"<path>: <reason>"``.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import tempfile
from collections.abc import Sequence
from io import StringIO
from pathlib import Path

import numpy as np
import OpenEXR
import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.io.common import STDOUT_LOCK, one_line
from lightfit_torch.io.hdr import RLE_MAX_LEN, RLE_MIN_LEN

__all__ = [
    "ExrRows",
    "float_to_rgbe",
    "rle_encode",
    "temporary_beside",
    "writable_folder",
    "write_exr",
    "write_hdr",
]

_EXR_COMPRESSIONS = {
    member.name.removesuffix("_COMPRESSION").lower(): member
    for member in OpenEXR.Compression.__members__.values()
    if member.name.endswith("_COMPRESSION")
}
_EXR_COMPRESSIONS["none"] = _EXR_COMPRESSIONS.pop("no")

# The shortest run the encoder emits as a run (Radiance's MINRUN); shorter repeats are cheaper
# as literals.
_RLE_MIN_RUN = 4


def temporary_beside(path: str | os.PathLike[str]) -> Path:
    """A hidden name beside ``path`` for a file to be renamed over it once whole: the same
    folder, so the same file system and an atomic rename; distinct per process and call."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp")


def _exr_compression(name: str, compression: str) -> OpenEXR.Compression:
    """The bindings' codec of ``compression`` (case-insensitive), or a one-line error."""
    if compression.lower() not in _EXR_COMPRESSIONS:
        known = ", ".join(sorted(_EXR_COMPRESSIONS))
        raise LightfitError(f"{name}: unknown EXR compression {compression!r} (known: {known})")
    return _EXR_COMPRESSIONS[compression.lower()]


def writable_folder(folder: str | os.PathLike[str]) -> Path:
    """``folder``, created if missing, once a file has been made and removed in it: checked
    before the work whose results go there, so an unwritable folder costs none of it.

    Raises:
        LightfitError: ``"<folder>: cannot write there (<reason>)"``.
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise LightfitError(f"{folder}: cannot write there ({reason})") from None
    return folder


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
    codec = _exr_compression(name, compression)
    dtype = np.float16 if half else np.float32
    planes = {
        channel: np.ascontiguousarray(pixels[:, :, i], dtype=dtype)
        for i, channel in enumerate(names)
    }
    header = {
        "compression": codec,
        "type": OpenEXR.scanlineimage,
    }
    try:
        with STDOUT_LOCK, contextlib.redirect_stdout(StringIO()):
            OpenEXR.File(header, planes).write(name)
    except Exception as error:  # the bindings raise assorted types
        raise LightfitError(f"{name}: cannot write EXR file: {one_line(str(error))}") from None


class ExrRows:
    """An RGB OpenEXR image written a block of rows at a time (scanlines, top row first), so
    that a large image never sits in memory whole: ``with ExrRows(path, w, h) as out:
    out.write(rows)`` for every block, in order. The legacy bindings' ``OutputFile``, which
    writes scanlines as they come.

    Args:
        path: the file to write.
        width, height: the image's size.
        half: 16-bit half floats instead of 32-bit floats.
        compression: as for :func:`write_exr`.

    Raises:
        LightfitError: ``"<path>: <reason>"`` for an unknown compression, a file that cannot
            be written, a block of the wrong shape or rows beyond the height.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        width: int,
        height: int,
        half: bool = False,
        compression: str = "zip",
    ) -> None:
        import Imath

        self.name = os.fspath(path)
        codec = _exr_compression(self.name, compression)
        self.width, self.height, self.rows = width, height, 0
        self.dtype = np.float16 if half else np.float32
        kind = Imath.PixelType(Imath.PixelType.HALF if half else Imath.PixelType.FLOAT)
        header = OpenEXR.Header(width, height)
        header["compression"] = Imath.Compression(int(codec))
        header["channels"] = {channel: Imath.Channel(kind) for channel in "RGB"}
        try:
            with STDOUT_LOCK, contextlib.redirect_stdout(StringIO()):
                self._file = OpenEXR.OutputFile(self.name, header)
        except Exception as error:  # the bindings raise assorted types
            raise LightfitError(
                f"{self.name}: cannot write EXR file: {one_line(str(error))}"
            ) from None

    def write(self, rows: np.ndarray | torch.Tensor) -> None:
        """The next (n, W, 3) rows, converted to the file's pixel type."""
        pixels = _as_numpy(rows, self.name)
        if pixels.ndim != 3 or pixels.shape[1:] != (self.width, 3):
            raise LightfitError(
                f"{self.name}: expected rows of shape (n, {self.width}, 3), got {pixels.shape}"
            )
        if self.rows + len(pixels) > self.height:
            raise LightfitError(f"{self.name}: more than {self.height} rows written")
        planes = {
            channel: np.ascontiguousarray(pixels[:, :, i], dtype=self.dtype).tobytes()
            for i, channel in enumerate("RGB")
        }
        try:
            with STDOUT_LOCK, contextlib.redirect_stdout(StringIO()):
                self._file.writePixels(planes, len(pixels))
        except Exception as error:
            raise LightfitError(
                f"{self.name}: cannot write EXR file: {one_line(str(error))}"
            ) from None
        self.rows += len(pixels)

    def close(self) -> None:
        """Finish the file (every row must have been written)."""
        file, self._file = self._file, None
        if file is None:
            return
        try:
            with STDOUT_LOCK, contextlib.redirect_stdout(StringIO()):
                file.close()
        except Exception as error:
            raise LightfitError(
                f"{self.name}: cannot write EXR file: {one_line(str(error))}"
            ) from None
        if self.rows != self.height:
            raise LightfitError(f"{self.name}: {self.rows} of {self.height} rows written")

    def __enter__(self) -> ExrRows:
        return self

    def __exit__(self, kind: type[BaseException] | None, *exc_info: object) -> None:
        if kind is None:
            self.close()
        elif self._file is not None:  # failed on the way: the file is the caller's to remove
            file, self._file = self._file, None
            with contextlib.suppress(Exception):
                file.close()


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
    rgbe = float_to_rgbe(pixels, name)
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
    if rle and RLE_MIN_LEN <= scan_len <= RLE_MAX_LEN:
        body = rle_encode(scanlines)
    else:
        body = scanlines.tobytes()
    try:
        with open(name, "wb") as file:
            file.write(header.encode("ascii") + body)
    except OSError as error:
        raise LightfitError(f"{name}: cannot write HDR file: {error.strerror}") from None


def _as_numpy(image: np.ndarray | torch.Tensor, name: str) -> np.ndarray:
    if isinstance(image, torch.Tensor):
        tensor = image.detach().cpu()
        return (tensor.float() if tensor.dtype == torch.bfloat16 else tensor).numpy()
    if isinstance(image, np.ndarray):
        return image
    raise LightfitError(
        f"{name}: expected a numpy array or torch tensor, got {type(image).__name__}"
    )


def _parse_orientation(text: str) -> tuple[tuple[str, str], tuple[str, str]] | None:
    match = re.fullmatch(r"\s*([+-])([XY])\s+([+-])([XY])\s*", text.upper())
    if match is None or match[2] == match[4]:
        return None
    return (match[1], match[2]), (match[3], match[4])


def float_to_rgbe(pixels: np.ndarray, name: str) -> np.ndarray:
    """Encode linear RGB as RGBE pixels, as Radiance's ``setcolr`` (mantissas truncated).

    Args:
        pixels: (H, W, 3) finite linear RGB, any float dtype; negative values encode as zero.
        name: the file being written, to prefix the error message.

    Returns:
        (H, W, 4) uint8 R, G, B mantissas and the shared exponent E (0 for black).

    Raises:
        LightfitError: ``"<name>: <reason>"`` for values of 2**127 or more.
    """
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


def rle_encode(scanlines: np.ndarray) -> bytes:
    """New-style (adaptive) RLE bytes of RGBE scanlines, the body of a Radiance file.

    Args:
        scanlines: (n_scan, scan_len, 4) uint8 RGBE in file order; the format needs
            :data:`~lightfit_torch.io.hdr.RLE_MIN_LEN` <= scan_len <= ``RLE_MAX_LEN``.

    Returns:
        Each scanline's 4-byte header, then its R, G, B, E channels as runs and literals.
    """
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
