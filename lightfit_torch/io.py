"""Reading panoramas (.exr, .hdr) with validation, and writing .exr / .hdr images.

The first stage of the flow: a file on disk becomes an (H, W, 3) float32 tensor of linear
radiance, or a :class:`~lightfit_torch.errors.LightfitError` whose one-line message is
``"<path>: <reason>"``. Nothing else escapes :func:`read_panorama`: no library exception, no
traceback, no half-read image.

Convention:
    Pixels come back as the file means them, in the layout of ``frames``: row 0 is the top
    (up) of the panorama, column 0 its left edge, channels linear R, G, B (Rec. 709 / sRGB
    primaries, whatever units the file holds). A panorama must be equirectangular with
    W = 2 H exactly.

Formats:
    OpenEXR is read with the official ``OpenEXR`` bindings: every compression they support,
    half / float / uint channels, scanline or tiled (the top level), single or multi-part
    (the first part is used). Channels R, G, B (alpha and other channels ignored) or a lone Y
    (grey, replicated to R, G, B); layer-prefixed names such as ``diffuse.R`` are used when the
    file holds exactly one such set, and the default (unprefixed) layer wins over named
    layers. The size read is the data window's.

    Radiance RGBE (.hdr) is decoded here with numpy: ``#?RADIANCE`` / ``#?RGBE`` headers,
    ``FORMAT=32-bit_rle_rgbe`` or ``32-bit_rle_xyze`` (XYZ converted to linear Rec. 709 RGB
    with the standard D65 matrix), new-style adaptive RLE, old-style RLE and flat scanlines
    (mixed per scanline, as Radiance allows), and all eight orientations of the resolution
    line. Following the Radiance file-format specification, ``EXPOSURE=`` values are
    cumulative multipliers already applied to the pixels, so pixels are divided by their
    product; ``COLORCORR=`` is undone the same way, per channel. RGBE samples decode as
    ``(mantissa + 0.5) * 2**(exponent - 136)``, as Radiance's ``colr_color`` does.

    The format is told by the file's first bytes, never by its name alone. Negative values
    are clamped to zero with a note in :attr:`Panorama.warnings`; NaN or infinite values and
    any size other than 2:1 are errors.

    Truncated EXR files are caught by checking the file's own chunk offset table before the
    bindings see it. The bindings print some warnings through Python's ``sys.stdout``, which
    is redirected (process-wide, for the duration of the call) so the CLI's stdout stays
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
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import OpenEXR
import torch

from lightfit_torch.errors import LightfitError

__all__ = [
    "PANORAMA_SUFFIXES",
    "Panorama",
    "find_panoramas",
    "load_panorama",
    "read_panorama",
    "write_exr",
    "write_hdr",
]

PANORAMA_SUFFIXES = (".exr", ".hdr")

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


@dataclass
class Panorama:
    """A validated panorama.

    Attributes:
        path: the path it was read from, as given.
        pixels: (H, W, 3) float32 linear RGB radiance, finite and >= 0, W = 2 H; row 0 is up.
        warnings: one-line notes about what was repaired or ignored while reading.
    """

    path: str
    pixels: torch.Tensor
    warnings: list[str] = field(default_factory=list)


class _Malformed(Exception):
    """A decoding failure; :func:`read_panorama` prefixes the path to its reason."""


def read_panorama(path: str | os.PathLike[str]) -> Panorama:
    """Read and validate an equirectangular HDR panorama (.exr or .hdr).

    Negative pixel values are clamped to zero, with a note in ``warnings``.

    Args:
        path: the file; its format is told by its first bytes.

    Returns:
        The :class:`Panorama`, pixels (H, W, 3) float32 with W = 2 H.

    Raises:
        LightfitError: ``"<path>: <reason>"`` (one line) for a missing, empty, unreadable,
            truncated or corrupt file, an unknown format, a size other than 2:1, or NaN or
            infinite pixels.
    """
    name = os.fspath(path)
    data = _read_file(name)
    warnings: list[str] = []
    try:
        if data.startswith(_EXR_MAGIC):
            _check_suffix(name, ".exr", "an OpenEXR file", warnings)
            pixels = _decode_exr(data, warnings)
        elif data.startswith(_HDR_MAGIC):
            _check_suffix(name, ".hdr", "a Radiance HDR file", warnings)
            pixels = _decode_hdr(data)
        else:
            raise _Malformed(_unknown_format_reason(name, data))
        _validate_pixels(pixels, warnings)
    except _Malformed as error:
        raise LightfitError(f"{name}: {_one_line(str(error))}") from None
    return Panorama(name, torch.from_numpy(pixels), warnings)


def load_panorama(path: str | os.PathLike[str]) -> torch.Tensor:
    """Pixels of :func:`read_panorama`: (H, W, 3) float32 linear RGB, W = 2 H, row 0 up."""
    return read_panorama(path).pixels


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


def _read_file(name: str) -> bytes:
    if os.path.isdir(name):
        raise LightfitError(f"{name}: is a directory, expected a panorama file")
    try:
        with open(name, "rb") as file:
            data = file.read()
    except FileNotFoundError:
        raise LightfitError(f"{name}: no such file or directory") from None
    except OSError as error:
        raise LightfitError(f"{name}: cannot read file: {error.strerror or error}") from None
    if not data:
        raise LightfitError(f"{name}: file is empty")
    return data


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


def _validate_pixels(pixels: np.ndarray, warnings: list[str]) -> None:
    height, width = pixels.shape[:2]
    if height == 0 or width == 0:
        raise _Malformed(f"image has zero size ({width}x{height})")
    if width != 2 * height:
        raise _Malformed(
            f"image is {width}x{height} (W x H); an equirectangular panorama needs W = 2 H exactly"
        )
    if not np.isfinite(pixels).all():
        nan_pixels = int(np.isnan(pixels).any(axis=-1).sum())
        inf_pixels = int(np.isinf(pixels).any(axis=-1).sum())
        raise _Malformed(
            f"image holds {nan_pixels} NaN and {inf_pixels} infinite pixels (of {height * width})"
        )
    if pixels.min() < 0:
        negative = int((pixels < 0).sum())
        np.maximum(pixels, 0.0, out=pixels)
        warnings.append(f"clamped {negative} negative pixel values to zero")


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


# --- OpenEXR ----------------------------------------------------------------------------


def _decode_exr(data: bytes, warnings: list[str]) -> np.ndarray:
    """(H, W, 3) float32 pixels of the first part of an OpenEXR file held in ``data``."""
    _check_exr_structure(data)
    log = _stdio.StringIO()
    try:
        # The bindings print their warnings with Python's print: keep stdout clean for the
        # CLI's JSON and report what they said instead.
        with _STDOUT_LOCK, contextlib.redirect_stdout(log):
            exr = OpenEXR.File(_stdio.BytesIO(data), separate_channels=True)
            if not exr.parts:
                said = _one_line(log.getvalue().replace("Warning: ", ""))
                raise _Malformed(f"corrupt OpenEXR file ({said})")
            part = exr.parts[0]
            header = part.header
            planes = {name: channel.pixels for name, channel in part.channels.items()}
    except _Malformed:
        raise
    except Exception as error:  # the bindings raise RuntimeError, ValueError, TypeError...
        said = _one_line(f"{log.getvalue()} {error}".replace("Warning: ", ""))
        raise _Malformed(f"corrupt OpenEXR file ({said})") from None
    if header.get("envmap") == OpenEXR.ENVMAP_CUBE:
        raise _Malformed("is a cube-map environment, expected a latitude-longitude panorama")
    low, high = (np.asarray(corner, dtype=np.int64) for corner in header["dataWindow"])
    width, height = (int(n) for n in high - low + 1)
    return _exr_rgb(_split_interleaved(planes), height, width, warnings)


def _split_interleaved(planes: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Channel name -> (H, W) plane, splitting the (H, W, 3 | 4) arrays of grouped channels.

    With ``separate_channels=False`` the bindings group R, G, B (, A) into one array named
    "RGB" / "RGBA", or named after their layer ("diffuse" for diffuse.R, diffuse.G, ...).
    """
    flat: dict[str, np.ndarray] = {}
    for name, plane in planes.items():
        if plane.ndim == 2:
            flat[name] = plane
            continue
        depth = plane.shape[2] if plane.ndim == 3 else 0
        if depth not in (3, 4):
            raise _Malformed(f"channel {name} has unexpected sample shape {plane.shape}")
        prefix, _, letters = name.rpartition(".")
        if letters.upper() in ("RGB", "RGBA") and len(letters) == depth:
            suffixes = letters
        else:
            prefix, suffixes = name, "RGBA"[:depth]
        for i, suffix in enumerate(suffixes):
            flat[f"{prefix}.{suffix}" if prefix else suffix] = plane[:, :, i]
    return flat


def _exr_rgb(
    planes: dict[str, np.ndarray], height: int, width: int, warnings: list[str]
) -> np.ndarray:
    """Pick the R, G, B (or Y) planes and stack them into (H, W, 3) float32."""
    layers: dict[str, set[str]] = {}
    for name in planes:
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
        names = [f"{rgb_layer}.{c}" if rgb_layer else c for c in "RGB"]
    else:
        grey_layer = layer_with({"Y"}, "Y")
        if grey_layer is None:
            found = ", ".join(sorted(planes)) or "none"
            raise _Malformed(f"has no R, G, B or Y channels (channels: {found})")
        names = [f"{grey_layer}.Y" if grey_layer else "Y"] * 3
        if {"RY", "BY"} & layers[grey_layer]:
            warnings.append("luminance/chroma image: read its luminance (Y) only, as grey")
    for name in dict.fromkeys(names):
        if planes[name].shape != (height, width):
            raise _Malformed(
                f"channel {name} holds {planes[name].shape[1]}x{planes[name].shape[0]} "
                f"samples but the data window is {width}x{height} (subsampled channels are "
                f"not supported)"
            )
    pixels = np.empty((height, width, 3), dtype=np.float32)
    for i, name in enumerate(names):
        pixels[:, :, i] = planes[name]
    return pixels


def _check_exr_structure(data: bytes) -> None:
    """Check that every chunk the offset tables point to lies inside the file.

    Truncated files are reported here, by our own reading of the layout (OpenEXR file
    format, "File Layout"), rather than left to the library, which writes its complaints to
    the process's stderr. Layouts this does not know (new codecs without a ``chunkCount``
    attribute) pass through to the library.
    """
    size = len(data)
    if size < 8:
        raise _Malformed("truncated OpenEXR file (no version field)")
    flags = int.from_bytes(data[4:8], "little")
    single_tiled, deep, multipart = bool(flags & 0x200), bool(flags & 0x800), bool(flags & 0x1000)
    position = 8
    headers = []
    while True:
        attributes, position = _exr_header(data, position)
        headers.append(attributes)
        if not multipart:
            break
        if position >= size:
            raise _Malformed("truncated OpenEXR file (inside the headers)")
        if data[position] == 0:
            position += 1
            break
    first_type = headers[0].get("type", b"tiledimage" if single_tiled else b"scanlineimage")
    if deep or first_type.startswith(b"deep"):
        raise _Malformed("deep OpenEXR images are not supported")
    chunk_counts = [_exr_chunk_count(attributes, single_tiled) for attributes in headers]
    if None in chunk_counts:
        return
    if min(chunk_counts) < 0:
        raise _Malformed("corrupt OpenEXR header (negative chunkCount)")
    table_end = position + 8 * sum(chunk_counts)
    if table_end > size:
        raise _Malformed(
            f"truncated OpenEXR file ({size} bytes, ends inside its chunk offset table)"
        )
    offsets = np.frombuffer(data, dtype="<u8", count=(table_end - position) // 8, offset=position)
    offsets = offsets.astype(np.int64)  # a corrupt offset >= 2**63 turns negative: outside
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
        buffer = np.frombuffer(data, dtype=np.uint8)
        packed = sum(
            buffer[size_at.astype(np.int64) + k].astype(np.int64) << (8 * k) for k in range(4)
        )
        outside = (packed > 0x7FFFFFFF) | (size_at + 4 + packed > size)
    if outside.any():
        chunk = int(np.flatnonzero(outside)[0])
        raise _Malformed(
            f"truncated OpenEXR file ({size} bytes): chunk {chunk + 1} of {offsets.size} "
            f"lies past its end"
        )


def _exr_header(data: bytes, position: int) -> tuple[dict[str, bytes], int]:
    """Attributes (name -> raw value) of one header starting at ``position``, and its end."""
    attributes: dict[str, bytes] = {}
    size = len(data)
    while True:
        if position >= size:
            raise _Malformed("truncated OpenEXR file (inside its header)")
        if data[position] == 0:
            return attributes, position + 1
        name_end = data.find(b"\x00", position)
        type_end = data.find(b"\x00", name_end + 1) if name_end >= 0 else -1
        if type_end < 0 or type_end + 5 > size:
            raise _Malformed("truncated OpenEXR file (inside its header)")
        (length,) = struct.unpack_from("<i", data, type_end + 1)
        value_start = type_end + 5
        if length < 0 or value_start + length > size:
            raise _Malformed("truncated OpenEXR file (inside its header)")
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


def _decode_hdr(data: bytes) -> np.ndarray:
    """(H, W, 3) float32 linear RGB of a Radiance RGBE / XYZE file held in ``data``."""
    header_end = data.find(b"\n\n")
    if header_end < 0:
        raise _Malformed("truncated or malformed Radiance HDR header (no blank line ends it)")
    lines = data[:header_end].split(b"\n")
    program = lines[0][2:].strip()
    if program not in _HDR_PROGRAMS:
        raise _Malformed(
            f"unsupported Radiance header {lines[0][:40].decode('latin-1')!r} "
            f"(expected #?RADIANCE or #?RGBE)"
        )
    is_xyze, exposure, color_correction = _hdr_variables(lines[1:])

    resolution_end = data.find(b"\n", header_end + 2)
    if resolution_end < 0:
        raise _Malformed("truncated Radiance HDR file (no resolution line)")
    resolution = data[header_end + 2 : resolution_end].strip()
    match = _RESOLUTION.fullmatch(resolution)
    if match is None or match[2] == match[5]:
        raise _Malformed(
            f"bad Radiance resolution line {resolution[:40].decode('latin-1')!r} "
            f"(expected e.g. '-Y 512 +X 1024')"
        )
    slow_sign, slow_axis, n_scan, fast_sign, _, scan_len = (
        group.decode("ascii") for group in match.groups()
    )
    n_scan, scan_len = int(n_scan), int(scan_len)
    if n_scan * scan_len > _MAX_PIXELS:
        raise _Malformed(f"image of {n_scan}x{scan_len} pixels is too large to read")

    planes = _decode_scanlines(data, resolution_end + 1, n_scan, scan_len)
    pixels = np.empty((n_scan, scan_len, 3), dtype=np.float32)
    scale = _RGBE_SCALE[planes[:, 3]]
    for channel in range(3):
        np.add(planes[:, channel], np.float32(0.5), out=pixels[..., channel], dtype=np.float32)
        pixels[..., channel] *= scale
    factors = exposure * color_correction
    if (factors != 1.0).any():
        pixels /= factors.astype(np.float32)
    if is_xyze:
        pixels = pixels @ _XYZ_TO_REC709.T

    y_sign, x_sign = (slow_sign, fast_sign) if slow_axis == "Y" else (fast_sign, slow_sign)
    if slow_axis == "X":
        pixels = pixels.transpose(1, 0, 2)
    if y_sign == "+":
        pixels = pixels[::-1]
    if x_sign == "-":
        pixels = pixels[:, ::-1]
    return np.ascontiguousarray(pixels)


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


def _decode_scanlines(data: bytes, position: int, n_scan: int, scan_len: int) -> np.ndarray:
    """(n_scan, 4, scan_len) uint8: the R, G, B and E planes of each stored scanline.

    New-style RLE is parsed by :func:`_rle_controls` and expanded by :func:`_rle_expand`;
    a file whose first scanline is not new-style is read as old-style RLE / flat throughout.
    """
    if n_scan == 0 or scan_len == 0:
        return np.zeros((n_scan, 4, scan_len), dtype=np.uint8)
    buffer = np.frombuffer(data, dtype=np.uint8)
    total = n_scan * scan_len
    if not (_RLE_MIN_LEN <= scan_len <= _RLE_MAX_LEN) or not _is_rle_start(data, position):
        pixels, _ = _decode_old_rle(buffer, position, total, 0, total)
        return pixels.reshape(n_scan, scan_len, 4).transpose(0, 2, 1)
    controls, rle_rows, old_rows = _rle_controls(buffer, data, position, n_scan, scan_len)
    planar = _rle_expand(buffer, controls, len(rle_rows), scan_len)
    if not old_rows:
        return planar
    planes = np.empty((n_scan, 4, scan_len), dtype=np.uint8)
    planes[rle_rows] = planar
    for scan, row in old_rows.items():
        planes[scan] = row.T
    return planes


def _rle_controls(
    buffer: np.ndarray, data: bytes, position: int, n_scan: int, scan_len: int
) -> tuple[np.ndarray, list[int], dict[int, np.ndarray]]:
    """Positions of the control bytes of new-style RLE pixel data.

    The byte stream can only be walked in order, so this is a Python loop kept to the
    minimum (one list append per run): a scanline's four channels are consecutive, so its runs
    form one chain covering 4 * scan_len samples; :func:`_rle_expand` checks the channel
    boundaries afterwards. Scanlines without a new-style header are old-style RLE, as in
    Radiance's ``freadcolrs``.

    Returns:
        control positions in file order, the rows they fill (in order), and
        row -> (scan_len, 4) RGBE of the old-style rows.
    """
    controls: list[int] = []
    append = controls.append
    rle_rows: list[int] = []
    old_rows: dict[int, np.ndarray] = {}
    target = 4 * scan_len
    scan = 0
    try:
        for scan in range(n_scan):
            if not _is_rle_start(data, position):
                old_rows[scan], position = _decode_old_rle(
                    buffer, position, scan_len, scan * scan_len, n_scan * scan_len
                )
                continue
            if (data[position + 2] << 8) | data[position + 3] != scan_len:
                raise _Malformed(
                    f"corrupt Radiance RLE data (scanline {scan + 1} has the wrong length)"
                )
            position += 4
            rle_rows.append(scan)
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
            if filled != target:
                raise _Malformed(f"corrupt Radiance RLE data (scanline {scan + 1} overruns)")
    except IndexError:
        position = len(data) + 1
    if position > len(data):
        raise _Malformed(
            f"truncated Radiance HDR file (pixel data ends in scanline {scan + 1} of {n_scan})"
        )
    return np.asarray(controls, dtype=np.intp), rle_rows, old_rows


def _rle_expand(buffer: np.ndarray, controls: np.ndarray, n_rows: int, scan_len: int) -> np.ndarray:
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
        scan = int(first[np.flatnonzero(crossing)[0]]) // (4 * scan_len)
        raise _Malformed(f"corrupt Radiance RLE data (scanline {scan + 1} overruns a channel)")
    base = np.where(is_run, controls + 1, controls + 1 - first)
    index = np.repeat(base, counts)
    index += np.arange(index.size) * np.repeat(~is_run, counts)
    return buffer[index].reshape(n_rows, 4, scan_len)


def _is_rle_start(data: bytes, position: int) -> bool:
    head = data[position : position + 3]
    return len(head) == 3 and head[0] == 2 and head[1] == 2 and head[2] < 128


def _decode_old_rle(
    buffer: np.ndarray, position: int, n_pixels: int, done: int, total: int
) -> tuple[np.ndarray, int]:
    """Decode ``n_pixels`` old-style RLE / flat pixels at ``position``.

    A stored pixel (1, 1, 1, n) repeats the previous pixel n << shift times, the shift
    growing by 8 over consecutive repeat pixels (Radiance's ``oldreadcolrs``).

    Returns:
        (n_pixels, 4) uint8 RGBE and the position after the last byte used.
    """
    available = min((len(buffer) - position) // 4, n_pixels)
    stored = buffer[position : position + 4 * available].reshape(-1, 4)
    repeat = (stored[:, 0] == 1) & (stored[:, 1] == 1) & (stored[:, 2] == 1)
    if not repeat.any():
        if available < n_pixels:
            raise _Malformed(_truncated_hdr(done + available, total))
        return stored, position + 4 * n_pixels
    # Position of each repeat pixel within its run of consecutive repeat pixels.
    index = np.arange(available)
    last_plain = np.maximum.accumulate(np.where(repeat, -1, index))
    shift = np.where(repeat, index - last_plain - 1, 0)
    if (repeat & (last_plain < 0)).any() or (shift > 3).any():
        raise _Malformed("corrupt Radiance old-style RLE data (bad repeat count)")
    counts = np.where(repeat, stored[:, 3].astype(np.int64) << (8 * shift), 1)
    produced = np.cumsum(counts)
    if produced[-1] < n_pixels:
        raise _Malformed(_truncated_hdr(done + int(produced[-1]), total))
    used = int(np.searchsorted(produced, n_pixels)) + 1
    counts = counts[:used].copy()
    counts[-1] -= int(produced[used - 1]) - n_pixels
    values = stored[np.where(repeat, last_plain, index)[:used]]
    return np.repeat(values, counts, axis=0), position + 4 * used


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
