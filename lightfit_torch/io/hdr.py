"""The Radiance RGBE (.hdr) path of the reader, decoded here with numpy.

Scanline blocks at a time from a file read in pieces: ``#?RADIANCE`` / ``#?RGBE`` headers,
``FORMAT=32-bit_rle_rgbe`` or ``32-bit_rle_xyze`` (XYZ converted to linear Rec. 709 RGB with
the standard D65 matrix), new-style adaptive RLE, old-style RLE and flat scanlines (mixed per
scanline, as Radiance allows), and all eight orientations of the resolution line (a
column-major file streams in blocks of whole columns). Following the Radiance file-format
specification, ``EXPOSURE=`` values are cumulative multipliers already applied to the pixels,
so pixels are divided by their product; ``COLORCORR=`` is undone the same way, per channel.
RGBE samples decode as ``(mantissa + 0.5) * 2**(exponent - 136)``, as Radiance's
``colr_color`` does.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from typing import BinaryIO

import numpy as np

from lightfit_torch.io.common import Malformed, OutOfData, read_at

__all__ = ["RLE_MAX_LEN", "RLE_MIN_LEN", "HdrSource"]

_HDR_PROGRAMS = (b"RADIANCE", b"RGBE")
# Largest image decoded, in pixels (16384 x 16384): guards against absurd sizes in headers.
_MAX_PIXELS = 1 << 28
# Bytes of a Radiance file read at a time, and the most its header may take.
_READ_BYTES = 1 << 22
# New-style RLE samples expanded at a time (the gather takes 25 bytes a sample).
_RLE_EXPAND_SAMPLES = 1 << 18
# XYZ -> linear Rec. 709 / sRGB (D65 white), IEC 61966-2-1.
_XYZ_TO_REC709 = np.array(
    [
        [3.2404542, -1.5371385, -0.4985314],
        [-0.9692660, 1.8760108, 0.0415560],
        [0.0556434, -0.2040259, 1.0572252],
    ],
    dtype=np.float32,
)
# Radiance scanline limits for new-style RLE (MINELEN, MAXELEN): scanlines of other lengths
# are stored flat or old-style.
RLE_MIN_LEN, RLE_MAX_LEN = 8, 0x7FFF

# RGBE exponent -> scale of (mantissa + 0.5): 2**(e - 136), and 0 for e == 0.
_RGBE_SCALE = np.array([0.0] + [math.ldexp(1.0, e - 136) for e in range(1, 256)], np.float32)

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
            raise Malformed(f"cannot read file: {error.strerror or error}") from None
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


class HdrSource:
    """A Radiance RGBE / XYZE file, decoded here a block of scanlines at a time.

    A ``read.PixelSource``: ``height``, ``width``, ``pixel_type`` (``rgbe``),
    ``blocks(max_pixels)``, ``close()``.

    Args:
        file: the open file, unbuffered, which this source now owns.
        size: its size in bytes.
        head: its first bytes, as read by the reader (more are read if the header needs them).

    Raises:
        Malformed: for a bad header, FORMAT, EXPOSURE / COLORCORR, or resolution line, or a
            size too large to read.
    """

    pixel_type = "rgbe"

    def __init__(self, file: BinaryIO, size: int, head: bytes) -> None:
        self._file = file
        data = head
        while True:
            header_end = data.find(b"\n\n")
            resolution_end = data.find(b"\n", header_end + 2) if header_end >= 0 else -1
            if resolution_end >= 0 or len(data) >= min(size, _READ_BYTES):
                break
            data = read_at(file, 0, min(size, _READ_BYTES, 4 * len(data)))
        if header_end < 0:
            raise Malformed("truncated or malformed Radiance HDR header (no blank line ends it)")
        lines = data[:header_end].split(b"\n")
        program = lines[0][2:].strip()
        if program not in _HDR_PROGRAMS:
            raise Malformed(
                f"unsupported Radiance header {lines[0][:40].decode('latin-1')!r} "
                f"(expected #?RADIANCE or #?RGBE)"
            )
        self._is_xyze, exposure, color_correction = _hdr_variables(lines[1:])
        factors = exposure * color_correction
        self._factors = factors.astype(np.float32) if (factors != 1.0).any() else None
        if resolution_end < 0:
            raise Malformed("truncated Radiance HDR file (no resolution line)")
        resolution = data[header_end + 2 : resolution_end].strip()
        match = _RESOLUTION.fullmatch(resolution)
        if match is None or match[2] == match[5]:
            raise Malformed(
                f"bad Radiance resolution line {resolution[:40].decode('latin-1')!r} "
                f"(expected e.g. '-Y 512 +X 1024')"
            )
        slow_sign, self._slow_axis, n_scan, fast_sign, _, scan_len = (
            group.decode("ascii") for group in match.groups()
        )
        self._n_scan, self._scan_len = int(n_scan), int(scan_len)
        if self._n_scan * self._scan_len > _MAX_PIXELS:
            raise Malformed(f"image of {n_scan}x{scan_len} pixels is too large to read")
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
        new_style = RLE_MIN_LEN <= self._scan_len <= RLE_MAX_LEN and _is_rle_start(first, 0)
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
                raise Malformed(
                    f"unsupported Radiance FORMAT={value[:40]} "
                    f"(expected 32-bit_rle_rgbe or 32-bit_rle_xyze)"
                )
            is_xyze = value == "32-bit_rle_xyze"
        elif key == "EXPOSURE":
            exposure *= _positive_floats(value, 1, line)[0]
        elif key == "COLORCORR":
            color_correction *= _positive_floats(value, 3, line)
    if not (0.0 < exposure < math.inf) or not np.isfinite(color_correction).all():
        raise Malformed("Radiance EXPOSURE / COLORCORR values multiply to an unusable factor")
    return is_xyze, exposure, color_correction


def _positive_floats(text: str, count: int, line: str) -> list[float]:
    try:
        values = [float(word) for word in text.split()]
    except ValueError:
        values = []
    if len(values) != count or not all(0.0 < v < math.inf for v in values):
        raise Malformed(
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
                    raise Malformed(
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
                raise Malformed(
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
        except (IndexError, OutOfData):
            position = end + 1
        if position > end:
            del controls[kept:]
            return np.asarray(controls, dtype=np.intp), rle_rows, old_rows, row, start
        if filled != target:
            scan = first_scan + row + 1
            raise Malformed(f"corrupt Radiance RLE data (scanline {scan} overruns)")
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
        raise Malformed(f"corrupt Radiance RLE data (scanline {scan + 1} overruns a channel)")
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
        raise Malformed("corrupt Radiance old-style RLE data (bad repeat count)")
    counts = np.where(repeat, stored[:, 3].astype(np.int64) << (8 * shift), 1)
    pool = stored if previous is None else np.concatenate((previous[None], stored))
    source = np.where(repeat, last_plain, index) + (previous is not None)
    return pool[source], counts


def _decode_old_rle(buffer: np.ndarray, position: int, n_pixels: int) -> tuple[np.ndarray, int]:
    """Decode one scanline of ``n_pixels`` old-style RLE / flat pixels at ``position``.

    Returns:
        (n_pixels, 4) uint8 RGBE and the position after the last byte used.

    Raises:
        OutOfData: the buffer ends first.
    """
    available = min((len(buffer) - position) // 4, n_pixels)
    stored = buffer[position : position + 4 * available].reshape(-1, 4)
    values, counts = _old_rle_runs(stored, None, 0)
    produced = np.cumsum(counts)
    if available == 0 or produced[-1] < n_pixels:
        raise OutOfData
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
            raise Malformed(_truncated_hdr(done + filled, total))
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
