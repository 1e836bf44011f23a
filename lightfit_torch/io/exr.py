"""The OpenEXR path of the reader: header and chunk table checked here, pixels by the bindings.

OpenEXR is decoded by the official ``OpenEXR`` bindings, through their scanline reader
(``OpenEXR.InputFile``, kept by the 3.x bindings for compatibility), which reads any range of
rows of a scanline or tiled file: every compression they support, half / float / uint
channels, single or multi-part (the first part is used; tiled files at their full-size
level). It is asked for whole chunks (1 to 256 rows, a row of tiles), so no chunk is decoded
twice, and they are handed out in blocks. Channels R, G, B (alpha and other channels
ignored) or a lone Y (grey, replicated to R, G, B); layer-prefixed names such as
``diffuse.R`` are used when the file holds exactly one such set, and the default (unprefixed)
layer wins over named layers. The size read is the data window's. The header is read here
(``_exr_header``), not by the bindings.

Truncated EXR files are caught by checking the file's own chunk offset table before the
bindings see it. The bindings print some warnings through Python's ``sys.stdout``, which is
redirected (process-wide, for the duration of each call) so the CLI's stdout stays clean;
their C library may still write to the process's stderr for corrupt chunk data.
"""

from __future__ import annotations

import contextlib
import struct
import warnings as _warnings
from collections.abc import Iterator, Sequence
from io import StringIO

import Imath
import numpy as np
import OpenEXR
import torch

from lightfit_torch.io.common import STDOUT_LOCK, FileView, Malformed, OutOfData, one_line

__all__ = ["ExrSource"]

# Scanlines per chunk of the compressions stable since OpenEXR 2.2, keyed by the file's
# compression byte; newer codecs are left to the library's own checks.
_EXR_LINES_PER_CHUNK = {0: 1, 1: 1, 2: 1, 3: 16, 4: 32, 5: 16, 6: 32, 7: 32, 8: 32, 9: 256}
# Rows per block of a scanline file of another codec: every codec's chunk height divides it.
_EXR_LINES_FALLBACK = 256
# Channel pixel types of the file format (UINT, HALF, FLOAT).
_EXR_UINT, _EXR_HALF, _EXR_FLOAT = 0, 1, 2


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


@contextlib.contextmanager
def _exr_library_call() -> Iterator[None]:
    """Around every call into the bindings: their prints kept off stdout, errors one line.

    The bindings print their warnings with Python's print: stdout must stay clean for the
    CLI's JSON, so what they said goes into the error message instead.
    """
    log = StringIO()
    try:
        with STDOUT_LOCK, contextlib.redirect_stdout(log):
            yield
    except Malformed:
        raise
    except Exception as error:  # the bindings raise OSError, RuntimeError, TypeError...
        said = one_line(f"{log.getvalue()} {error}".replace("Warning: ", ""))
        raise Malformed(f"corrupt OpenEXR file ({said})") from None


class ExrSource:
    """The first part of an OpenEXR file, decoded by the bindings a block of chunks at a time.

    A ``read.PixelSource``: ``height``, ``width``, ``pixel_type`` (``half`` where every RGB
    channel is, else ``float``), ``blocks(max_pixels)``, ``close()``.

    Args:
        name: the file's path; the bindings open it themselves.
        view: the open file's first bytes and size, to check its header and chunk table.
        warnings: the reader's notes, appended to (a luminance / chroma image read as grey).

    Raises:
        Malformed: for a truncated or corrupt file, a deep or cube-map image, or channels it
            cannot read as R, G, B (none, subsampled, or several candidate layers).
    """

    def __init__(self, name: str, view: FileView, warnings: list[str]) -> None:
        attributes, tiled = _check_exr_structure(view)
        window = attributes.get("dataWindow", b"")
        if len(window) != 16:
            raise Malformed("corrupt OpenEXR header (no valid dataWindow)")
        x_min, self._y_min, x_max, y_max = struct.unpack("<4i", window)
        self.width, self.height = x_max - x_min + 1, y_max - self._y_min + 1
        if attributes.get("envmap", b"\x00")[:1] == b"\x01":
            raise Malformed("is a cube-map environment, expected a latitude-longitude panorama")
        channels = _exr_channel_list(attributes.get("channels", b""))
        names = _exr_rgb_names(list(channels), warnings)
        self._names = list(dict.fromkeys(names))  # Y once for a grey image
        self._planes = [self._names.index(name) for name in names]
        for channel in self._names:
            pixel_type, x_sampling, y_sampling = channels[channel]
            if (x_sampling, y_sampling) != (1, 1):
                raise Malformed(
                    f"channel {channel} holds {self.width // max(x_sampling, 1)}x"
                    f"{self.height // max(y_sampling, 1)} samples but the data window is "
                    f"{self.width}x{self.height} (subsampled channels are not supported)"
                )
        half = all(channels[channel][0] == _EXR_HALF for channel in self._names)
        self._pixel_type = Imath.PixelType(Imath.PixelType.HALF if half else Imath.PixelType.FLOAT)
        self._dtype = np.float16 if half else np.float32
        self.pixel_type = "half" if half else "float"
        if tiled:
            tiles = attributes.get("tiles", b"")
            if len(tiles) != 9:
                raise Malformed("corrupt OpenEXR header (tiled image without tile description)")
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
            raise Malformed("corrupt OpenEXR header (bad channel list)")
        pixel_type, _, x_sampling, y_sampling = struct.unpack_from("<iI2i", value, name_end + 1)
        if pixel_type not in (_EXR_UINT, _EXR_HALF, _EXR_FLOAT):
            raise Malformed("corrupt OpenEXR header (bad channel list)")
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
            raise Malformed(
                f"holds several {what} layers ({', '.join(candidates)}); cannot tell which to use"
            )
        return candidates[0] if candidates else None

    rgb_layer = layer_with({"R", "G", "B"}, "RGB")
    if rgb_layer is not None:
        return [f"{rgb_layer}.{c}" if rgb_layer else c for c in "RGB"]
    grey_layer = layer_with({"Y"}, "Y")
    if grey_layer is None:
        found = ", ".join(sorted(names)) or "none"
        raise Malformed(f"has no R, G, B or Y channels (channels: {found})")
    if {"RY", "BY"} & layers[grey_layer]:
        warnings.append("luminance/chroma image: read its luminance (Y) only, as grey")
    return [f"{grey_layer}.Y" if grey_layer else "Y"] * 3


def _check_exr_structure(view: FileView) -> tuple[dict[str, bytes], bool]:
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
        raise Malformed("truncated OpenEXR file (no version field)")
    flags = int.from_bytes(view.head[4:8], "little")
    single_tiled, deep, multipart = bool(flags & 0x200), bool(flags & 0x800), bool(flags & 0x1000)
    while True:
        try:
            headers, position = _exr_headers(view.head, multipart)
            break
        except OutOfData as error:
            if not view.grow_head():
                raise Malformed(str(error)) from None
    first_type = headers[0].get("type", b"tiledimage" if single_tiled else b"scanlineimage")
    if deep or first_type.startswith(b"deep"):
        raise Malformed("deep OpenEXR images are not supported")
    first_tiled = _exr_is_tiled(headers[0], single_tiled)
    chunk_counts = [_exr_chunk_count(attributes, single_tiled) for attributes in headers]
    if None in chunk_counts:
        return headers[0], first_tiled
    if min(chunk_counts) < 0:
        raise Malformed("corrupt OpenEXR header (negative chunkCount)")
    table_end = position + 8 * sum(chunk_counts)
    if table_end > size:
        raise Malformed(
            f"truncated OpenEXR file ({size} bytes, ends inside its chunk offset table)"
        )
    table = view.read(position, table_end - position)
    offsets = np.frombuffer(table, dtype="<u8").astype(np.int64)  # >= 2**63 turns negative
    missing = int((offsets == 0).sum())
    if missing:
        raise Malformed(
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
        raise Malformed(
            f"truncated OpenEXR file ({size} bytes): chunk {chunk + 1} of {offsets.size} "
            f"lies past its end"
        )
    return headers[0], first_tiled


def _exr_data_sizes(view: FileView, size_at: np.ndarray) -> np.ndarray:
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
            raise OutOfData("truncated OpenEXR file (inside the headers)")
        if data[position] == 0:
            return headers, position + 1


def _exr_header(data: bytes, position: int) -> tuple[dict[str, bytes], int]:
    """Attributes (name -> raw value) of one header starting at ``position``, and its end."""
    attributes: dict[str, bytes] = {}
    size = len(data)
    while True:
        if position >= size:
            raise OutOfData("truncated OpenEXR file (inside its header)")
        if data[position] == 0:
            return attributes, position + 1
        name_end = data.find(b"\x00", position)
        type_end = data.find(b"\x00", name_end + 1) if name_end >= 0 else -1
        if type_end < 0 or type_end + 5 > size:
            raise OutOfData("truncated OpenEXR file (inside its header)")
        (length,) = struct.unpack_from("<i", data, type_end + 1)
        value_start = type_end + 5
        if length < 0:
            raise Malformed("truncated OpenEXR file (inside its header)")
        if value_start + length > size:
            raise OutOfData("truncated OpenEXR file (inside its header)")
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
            raise Malformed("corrupt OpenEXR header (bad chunkCount)")
        return struct.unpack("<i", attributes["chunkCount"])[0]
    window = attributes.get("dataWindow", b"")
    if len(window) != 16:
        raise Malformed("corrupt OpenEXR header (no valid dataWindow)")
    x_min, y_min, x_max, y_max = struct.unpack("<4i", window)
    width, height = x_max - x_min + 1, y_max - y_min + 1
    if width <= 0 or height <= 0:
        raise Malformed(f"image has zero size (data window {width}x{height})")
    if _exr_is_tiled(attributes, single_tiled):
        tiles = attributes.get("tiles", b"")
        if len(tiles) != 9:
            raise Malformed("corrupt OpenEXR header (tiled image without tile description)")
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
