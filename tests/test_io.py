"""Tests of lightfit_torch/io/: reading, validating and writing .exr / .hdr panoramas."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
import torch

from lightfit_torch import io as lio
from lightfit_torch.errors import LightfitError
from lightfit_torch.io import hdr, read
from lightfit_torch.io.write import rle_encode

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "hdri"
H, W = 16, 32

# Relative tolerance of a decoded RGBE sample against its pixel's largest channel:
# 0.5 / 128 from the 8-bit mantissa, with margin.
RGBE_RTOL = 0.005
# Lossy EXR codecs on the smooth test image.
LOSSY_RTOL = {"dwaa": 0.02, "dwab": 0.02, "b44": 0.01, "b44a": 0.01, "pxr24": 1e-4}

XYZ_TO_REC709 = np.array(
    [
        [3.2404542, -1.5371385, -0.4985314],
        [-0.9692660, 1.8760108, 0.0415560],
        [0.0556434, -0.2040259, 1.0572252],
    ]
)


def hdr_image(h: int = H, w: int = W, seed: int = 0) -> np.ndarray:
    """(h, w, 3) float32 radiance from 1e-3 to 1e4, channels within 0.6-1x of each other."""
    rng = np.random.default_rng(seed)
    level = 10.0 ** rng.uniform(-3.0, 4.0, size=(h, w, 1))
    tint = rng.uniform(0.6, 1.0, size=(h, w, 3))
    image = (level * tint).astype(np.float32)
    image[0, 0], image[-1, -1] = 1e-3, 1e4
    return image


def smooth_image(h: int = H, w: int = W) -> np.ndarray:
    """(h, w, 3) float32 smooth positive image, kind to lossy codecs."""
    v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    channels = (1 + 0.5 * np.sin(2 * np.pi * u), 2 + np.cos(np.pi * v), 0.5 + u * v)
    return np.stack(channels, axis=-1).astype(np.float32)


def rgbe_to_float(rgbe: np.ndarray) -> np.ndarray:
    """Reference decoding of RGBE bytes: (m + 0.5) * 2**(e - 136), zero where e == 0."""
    exponent = rgbe[..., 3:].astype(np.float64)
    scale = np.where(exponent > 0, np.exp2(exponent - 136.0), 0.0)
    return ((rgbe[..., :3] + 0.5) * scale).astype(np.float32)


def hdr_bytes(resolution: str, body: bytes, header: tuple[str, ...] = ()) -> bytes:
    lines = ["#?RADIANCE", "FORMAT=32-bit_rle_rgbe", *header]
    return ("\n".join(lines) + "\n\n" + resolution + "\n").encode("ascii") + body


def random_rgbe(shape: tuple[int, int], seed: int = 0) -> np.ndarray:
    """(..., 4) uint8 RGBE pixels with normalised mantissas (largest channel >= 128)."""
    rng = np.random.default_rng(seed)
    rgbe = rng.integers(0, 256, size=(*shape, 4), dtype=np.uint8)
    rgbe[..., 0] |= 0x80
    rgbe[..., 3] = rng.integers(120, 140, size=shape)
    return rgbe


def assert_one_line_error(excinfo: pytest.ExceptionInfo[LightfitError], path: Path) -> str:
    message = str(excinfo.value)
    assert message.startswith(f"{path}: "), message
    assert "\n" not in message and len(message) > len(f"{path}: ") + 5, message
    assert "Traceback" not in message
    return message[len(f"{path}: ") :]


def read_error(path: Path) -> str:
    with pytest.raises(LightfitError) as excinfo:
        lio.read_panorama(path)
    return assert_one_line_error(excinfo, path)


# --- OpenEXR ----------------------------------------------------------------------------


@pytest.mark.parametrize("compression", ["none", "rle", "zips", "zip", "piz"])
@pytest.mark.parametrize("half", [False, True])
def test_exr_lossless_round_trip(tmp_path: Path, compression: str, half: bool) -> None:
    image = hdr_image()
    path = tmp_path / f"pano_{compression}.exr"
    lio.write_exr(path, image, half=half, compression=compression)
    panorama = lio.read_panorama(path)
    expected = image.astype(np.float16).astype(np.float32) if half else image
    assert panorama.path == str(path)
    assert panorama.pixels.dtype == torch.float32 and panorama.pixels.shape == (H, W, 3)
    np.testing.assert_array_equal(panorama.pixels.numpy(), expected)
    assert panorama.warnings == []


@pytest.mark.parametrize(
    ("compression", "half"),
    [("dwaa", False), ("dwab", False), ("b44", True), ("b44a", True), ("pxr24", False)],
)
def test_exr_lossy_round_trip(tmp_path: Path, compression: str, half: bool) -> None:
    image = smooth_image()
    path = tmp_path / "pano.exr"
    lio.write_exr(path, image, half=half, compression=compression)
    np.testing.assert_allclose(
        lio.load_panorama(path).numpy(), image, rtol=LOSSY_RTOL[compression], atol=0
    )


def test_exr_rgba_drops_alpha(tmp_path: Path) -> None:
    image = hdr_image()
    rgba = np.concatenate((image, np.full((H, W, 1), 0.25, np.float32)), axis=-1)
    lio.write_exr(tmp_path / "rgba.exr", rgba, channels="RGBA")
    np.testing.assert_array_equal(lio.load_panorama(tmp_path / "rgba.exr").numpy(), image)


@pytest.mark.parametrize("half", [False, True])
def test_exr_grey_y_channel_is_replicated(tmp_path: Path, half: bool) -> None:
    grey = smooth_image()[:, :, 1:2]
    lio.write_exr(tmp_path / "grey.exr", grey, channels="Y", half=half)
    pixels = lio.load_panorama(tmp_path / "grey.exr").numpy()
    expected = grey.astype(np.float16).astype(np.float32) if half else grey
    np.testing.assert_array_equal(pixels, np.repeat(expected, 3, axis=-1))


def test_exr_uint_channels(tmp_path: Path) -> None:
    counts = np.arange(H * W * 3, dtype=np.uint32).reshape(H, W, 3)
    planes = {c: np.ascontiguousarray(counts[:, :, i]) for i, c in enumerate("RGB")}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION}, planes).write(str(tmp_path / "u.exr"))
    np.testing.assert_array_equal(
        lio.load_panorama(tmp_path / "u.exr").numpy(), counts.astype(np.float32)
    )


def test_exr_layer_prefixed_channels(tmp_path: Path) -> None:
    image = hdr_image()
    path = tmp_path / "layer.exr"
    lio.write_exr(path, image, channels=["diffuse.R", "diffuse.G", "diffuse.B"])
    np.testing.assert_array_equal(lio.load_panorama(path).numpy(), image)


def test_exr_default_layer_wins_over_named_layers(tmp_path: Path) -> None:
    image = hdr_image()
    both = np.concatenate((image, 2 * image), axis=-1)
    path = tmp_path / "layers.exr"
    lio.write_exr(path, both, channels=["R", "G", "B", "spec.R", "spec.G", "spec.B"])
    np.testing.assert_array_equal(lio.load_panorama(path).numpy(), image)


def test_exr_several_named_layers_is_an_error(tmp_path: Path) -> None:
    both = np.concatenate((hdr_image(), hdr_image(seed=1)), axis=-1)
    path = tmp_path / "layers.exr"
    names = ["diffuse.R", "diffuse.G", "diffuse.B", "spec.R", "spec.G", "spec.B"]
    lio.write_exr(path, both, channels=names)
    reason = read_error(path)
    assert "diffuse" in reason and "spec" in reason


def test_exr_luminance_chroma_reads_luminance_with_a_warning(tmp_path: Path) -> None:
    image = smooth_image()
    path = tmp_path / "yc.exr"
    lio.write_exr(path, image, channels=["Y", "RY", "BY"])
    panorama = lio.read_panorama(path)
    np.testing.assert_array_equal(panorama.pixels.numpy(), np.repeat(image[:, :, :1], 3, -1))
    assert "luminance" in panorama.warnings[0]


def test_exr_cube_map_is_an_error(tmp_path: Path) -> None:
    planes = {c: np.ones((6 * 8, 8), np.float32) for c in "RGB"}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "envmap": OpenEXR.ENVMAP_CUBE}
    OpenEXR.File(header, planes).write(str(tmp_path / "cube.exr"))
    assert "cube-map" in read_error(tmp_path / "cube.exr")


def test_exr_without_colour_channels_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "depth.exr"
    lio.write_exr(path, smooth_image()[:, :, :1], channels="Z")
    assert "no R, G, B or Y channels" in read_error(path)


def test_exr_layer_prefixed_rgba_drops_alpha(tmp_path: Path) -> None:
    image = np.concatenate((hdr_image(), smooth_image()[:, :, :1]), axis=-1)
    path = tmp_path / "pano.exr"
    lio.write_exr(path, image, channels=[f"beauty.{c}" for c in "RGBA"])
    np.testing.assert_array_equal(lio.load_panorama(path).numpy(), image[:, :, :3])


def test_exr_multi_part_reads_first_part(tmp_path: Path) -> None:
    image = hdr_image()
    first = {c: np.ascontiguousarray(image[:, :, i]) for i, c in enumerate("RGB")}
    second = {c: np.ascontiguousarray(2 * image[:, :, i]) for i, c in enumerate("RGB")}
    parts = [
        OpenEXR.Part({"compression": OpenEXR.ZIP_COMPRESSION}, first, "beauty"),
        OpenEXR.Part({"compression": OpenEXR.PIZ_COMPRESSION}, second, "other"),
    ]
    OpenEXR.File(parts).write(str(tmp_path / "multi.exr"))
    np.testing.assert_array_equal(lio.load_panorama(tmp_path / "multi.exr").numpy(), image)


def test_exr_data_window_sets_the_size(tmp_path: Path) -> None:
    image = hdr_image()
    header = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        "dataWindow": (np.array([10, 20], np.int32), np.array([10 + W - 1, 20 + H - 1], np.int32)),
        "displayWindow": (np.array([0, 0], np.int32), np.array([99, 99], np.int32)),
    }
    planes = {c: np.ascontiguousarray(image[:, :, i]) for i, c in enumerate("RGB")}
    OpenEXR.File(header, planes).write(str(tmp_path / "window.exr"))
    np.testing.assert_array_equal(lio.load_panorama(tmp_path / "window.exr").numpy(), image)


def test_exr_tiled(tmp_path: Path) -> None:
    image = hdr_image()
    tiles = OpenEXR.TileDescription()
    tiles.xSize, tiles.ySize, tiles.mode = 8, 8, OpenEXR.ONE_LEVEL
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.tiledimage, "tiles": tiles}
    planes = {c: np.ascontiguousarray(image[:, :, i]) for i, c in enumerate("RGB")}
    OpenEXR.File(header, planes).write(str(tmp_path / "tiled.exr"))
    np.testing.assert_array_equal(lio.load_panorama(tmp_path / "tiled.exr").numpy(), image)


@pytest.mark.parametrize("compression", ["none", "zip", "piz", "dwab"])
def test_exr_truncated_at_many_points(tmp_path: Path, capfd, compression: str) -> None:
    source = tmp_path / "whole.exr"
    lio.write_exr(source, hdr_image(32, 64), compression=compression)
    data = source.read_bytes()
    cuts = sorted({1, 4, 7, 8, 20, 100, *np.linspace(200, len(data) - 1, 12).astype(int)})
    for cut in cuts:
        path = tmp_path / f"cut{cut}.exr"
        path.write_bytes(data[:cut])
        reason = read_error(path)
        assert "truncated" in reason or "not an OpenEXR" in reason, (cut, reason)
    # Neither the library nor we printed anything: stdout carries the CLI's JSON.
    assert capfd.readouterr() == ("", "")


@pytest.mark.parametrize("name", ["city.exr", "forest.exr"])
def test_real_exr_truncated_at_many_points(tmp_path: Path, name: str) -> None:
    data = (EXAMPLES / name).read_bytes()
    for cut in np.linspace(10, len(data) - 1, 8).astype(int):
        path = tmp_path / f"{cut}.exr"
        path.write_bytes(data[:cut])
        assert "truncated" in read_error(path)


def test_exr_corrupt_chunk_is_a_clean_error(tmp_path: Path, capsys) -> None:
    path = tmp_path / "corrupt.exr"
    lio.write_exr(path, smooth_image(64, 128), compression="zip")
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 16] = bytes(b ^ 0x5A for b in data[middle : middle + 16])
    path.write_bytes(bytes(data))
    assert "corrupt OpenEXR file" in read_error(path)
    assert capsys.readouterr().out == ""


def test_exr_offset_table_with_unset_entries(tmp_path: Path) -> None:
    path = tmp_path / "unfinished.exr"
    lio.write_exr(path, hdr_image(), compression="none")
    data = bytearray(path.read_bytes())
    # Uncompressed: the table of 16 offsets, then 16 chunks of (y, size, one scanline).
    table = len(data) - 16 * (8 + W * 3 * 4) - 8 * 16
    assert int.from_bytes(data[table : table + 8], "little") == table + 8 * 16
    data[table : table + 8 * 16] = bytes(8 * 16)
    path.write_bytes(bytes(data))
    assert "incomplete OpenEXR file (16 of 16 chunk offsets are unset)" in read_error(path)


def test_exr_nan_and_inf_are_counted(tmp_path: Path) -> None:
    image = hdr_image()
    image[1, 2, 0] = image[3, 4, :] = image[5, 6, 2] = np.nan
    image[7, 8, 1] = np.inf
    image[9, 10, 0] = -np.inf
    path = tmp_path / "bad.exr"
    lio.write_exr(path, image)
    assert "3 NaN and 2 infinite pixels" in read_error(path)


def test_negative_values_are_clamped_with_a_warning(tmp_path: Path) -> None:
    image = hdr_image()
    image[0, :12, 1] = -0.5
    path = tmp_path / "negative.exr"
    lio.write_exr(path, image)
    panorama = lio.read_panorama(path)
    assert panorama.warnings == ["clamped 12 negative pixel values to zero"]
    expected = np.maximum(image, 0)
    np.testing.assert_array_equal(panorama.pixels.numpy(), expected)


@pytest.mark.parametrize("path", sorted(EXAMPLES.glob("*.exr")), ids=lambda p: p.name)
def test_bundled_samples_load(path: Path) -> None:
    pixels = lio.load_panorama(path)
    assert pixels.shape == (512, 1024, 3) and pixels.dtype == torch.float32
    assert torch.isfinite(pixels).all() and (pixels >= 0).all()
    assert pixels.max() > 1.0  # high dynamic range, not a clipped LDR image


def test_bundled_samples_exist() -> None:
    assert len(sorted(EXAMPLES.glob("*.exr"))) >= 8


# --- Radiance RGBE ----------------------------------------------------------------------

ORIENTATIONS = ["-Y +X", "+Y +X", "-Y -X", "+Y -X", "+X -Y", "+X +Y", "-X -Y", "-X +Y"]


@pytest.mark.parametrize("rle", [True, False])
@pytest.mark.parametrize("orientation", ORIENTATIONS)
def test_hdr_round_trip(tmp_path: Path, rle: bool, orientation: str) -> None:
    image = hdr_image()
    path = tmp_path / "pano.hdr"
    lio.write_hdr(path, image, rle=rle, orientation=orientation)
    resolution = path.read_bytes().split(b"\n\n", 1)[1].split(b"\n", 1)[0]
    sizes = {"Y": H, "X": W}
    (s1, a1), (s2, a2) = orientation.split()
    assert resolution.decode() == f"{s1}{a1} {sizes[a1]} {s2}{a2} {sizes[a2]}"
    pixels = lio.load_panorama(path).numpy()
    assert pixels.shape == (H, W, 3)
    np.testing.assert_allclose(pixels, image, rtol=1e-2, atol=0)
    largest = image.max(axis=-1, keepdims=True)
    assert (np.abs(pixels - image) <= RGBE_RTOL * largest).all()


def test_hdr_rle_is_smaller_and_same_as_flat(tmp_path: Path) -> None:
    image = smooth_image()
    image[:, : W // 2] = 1.0  # long runs
    lio.write_hdr(tmp_path / "rle.hdr", image, rle=True)
    lio.write_hdr(tmp_path / "flat.hdr", image, rle=False)
    assert (tmp_path / "rle.hdr").stat().st_size < (tmp_path / "flat.hdr").stat().st_size
    np.testing.assert_array_equal(
        lio.load_panorama(tmp_path / "rle.hdr"), lio.load_panorama(tmp_path / "flat.hdr")
    )


def test_hdr_zero_pixels_stay_zero(tmp_path: Path) -> None:
    image = hdr_image()
    image[2:5] = 0.0
    lio.write_hdr(tmp_path / "zeros.hdr", image)
    assert (lio.load_panorama(tmp_path / "zeros.hdr")[2:5] == 0).all()


# Hand-built files: the stored scanlines and what the image must look like.
@pytest.mark.parametrize(
    ("resolution", "to_image"),
    [
        ("-Y 4 +X 8", lambda s: s),
        ("+Y 4 +X 8", lambda s: s[::-1]),
        ("-Y 4 -X 8", lambda s: s[:, ::-1]),
        ("+Y 4 -X 8", lambda s: s[::-1, ::-1]),
        ("+X 8 -Y 4", lambda s: s.transpose(1, 0, 2)),
        ("-X 8 -Y 4", lambda s: s.transpose(1, 0, 2)[:, ::-1]),
        ("+X 8 +Y 4", lambda s: s.transpose(1, 0, 2)[::-1]),
        ("-X 8 +Y 4", lambda s: s.transpose(1, 0, 2)[::-1, ::-1]),
    ],
)
def test_hdr_hand_built_orientation(tmp_path: Path, resolution: str, to_image) -> None:
    slow, fast = int(resolution.split()[1]), int(resolution.split()[3])
    stored = random_rgbe((slow, fast))
    path = tmp_path / "oriented.hdr"
    path.write_bytes(hdr_bytes(resolution, stored.tobytes()))
    pixels = lio.load_panorama(path).numpy()
    np.testing.assert_array_equal(pixels, rgbe_to_float(to_image(stored)))


def test_hdr_mirrored_reads_mirrored(tmp_path: Path) -> None:
    """A single bright pixel stored first in a "-X" scanline lands in the right column."""
    stored = np.zeros((4, 8, 4), dtype=np.uint8)
    stored[0, 0] = (128, 128, 128, 130)  # 128.5 * 2**(130 - 136) = 2.0078125
    path = tmp_path / "mirrored.hdr"
    path.write_bytes(hdr_bytes("-Y 4 -X 8", stored.tobytes()))
    pixels = lio.load_panorama(path).numpy()
    assert pixels[0, 7].tolist() == [2.0078125] * 3
    assert np.count_nonzero(pixels) == 3


def test_hdr_hand_built_rle(tmp_path: Path) -> None:
    """New-style RLE written by hand: a run and a literal per channel."""
    width = 8
    scanline = bytearray((2, 2, 0, width))
    expected = np.zeros((width, 4), dtype=np.uint8)
    for channel, value in enumerate((200, 100, 50, 130)):
        literal = [value, value + 1, value + 2]
        scanline += bytes((128 + 5, value)) + bytes((3, *literal))
        expected[:, channel] = [value] * 5 + literal
    path = tmp_path / "rle.hdr"
    path.write_bytes(hdr_bytes("-Y 4 +X 8", bytes(scanline) * 4))
    np.testing.assert_array_equal(
        lio.load_panorama(path).numpy(), rgbe_to_float(np.stack([expected] * 4))
    )


def test_hdr_old_style_rle_repeats(tmp_path: Path) -> None:
    """(1, 1, 1, n) repeats the previous pixel; consecutive repeats shift by 8 bits."""
    first, second = (200, 150, 100, 130), (180, 20, 130, 125)
    # 1 + 255 + (3 << 8) = 1024 pixels of each colour: the image is 32 x 64.
    body = bytes((*first, 1, 1, 1, 255, 1, 1, 1, 3, *second, 1, 1, 1, 255, 1, 1, 1, 3))
    path = tmp_path / "old.hdr"
    path.write_bytes(hdr_bytes("-Y 32 +X 64", body))
    pixels = lio.load_panorama(path).numpy()
    stored = np.array([first] * 1024 + [second] * 1024, dtype=np.uint8).reshape(32, 64, 4)
    np.testing.assert_array_equal(pixels, rgbe_to_float(stored))


def test_hdr_mixed_rle_and_flat_scanlines(tmp_path: Path) -> None:
    """Radiance decides per scanline: a flat scanline may sit between RLE ones."""
    stored = random_rgbe((H, W))
    rle = rle_encode(stored)
    per_line = [rle_encode(stored[i : i + 1]) for i in range(H)]
    assert b"".join(per_line) == rle
    per_line[5] = stored[5].tobytes()  # first byte is >= 128: not a (2, 2) header
    path = tmp_path / "mixed.hdr"
    path.write_bytes(hdr_bytes(f"-Y {H} +X {W}", b"".join(per_line)))
    np.testing.assert_array_equal(lio.load_panorama(path).numpy(), rgbe_to_float(stored))


def test_hdr_xyze_is_converted_to_rec709(tmp_path: Path) -> None:
    rgb = hdr_image()
    xyz = (rgb.astype(np.float64) @ np.linalg.inv(XYZ_TO_REC709).T).astype(np.float32)
    xyz[0, 0] = (0.95047, 1.0, 1.08883)  # D65 white
    lio.write_hdr(tmp_path / "xyz.hdr", xyz)
    data = (tmp_path / "xyz.hdr").read_bytes()
    data = data.replace(b"FORMAT=32-bit_rle_rgbe", b"FORMAT=32-bit_rle_xyze")
    (tmp_path / "xyz.hdr").write_bytes(data)
    pixels = lio.load_panorama(tmp_path / "xyz.hdr").numpy()
    np.testing.assert_allclose(pixels[0, 0], [1.0, 1.0, 1.0], rtol=0.01)
    expected = rgb.copy()
    expected[0, 0] = 1.0
    largest = expected.max(axis=-1, keepdims=True)
    assert (np.abs(pixels - expected) <= 0.02 * largest).all()


def test_hdr_exposure_and_colorcorr_are_undone(tmp_path: Path) -> None:
    stored = random_rgbe((H, W))
    header = ("EXPOSURE=2.0", "# a comment", "EXPOSURE= 4", "COLORCORR=1 0.5 2")
    path = tmp_path / "exposed.hdr"
    path.write_bytes(hdr_bytes(f"-Y {H} +X {W}", stored.tobytes(), header))
    expected = rgbe_to_float(stored) / (8.0 * np.array([1.0, 0.5, 2.0], np.float32))
    np.testing.assert_allclose(lio.load_panorama(path).numpy(), expected, rtol=1e-6)


def test_hdr_rgbe_program_name_is_accepted(tmp_path: Path) -> None:
    stored = random_rgbe((H, W))
    data = hdr_bytes(f"-Y {H} +X {W}", stored.tobytes()).replace(b"#?RADIANCE", b"#?RGBE")
    (tmp_path / "rgbe.hdr").write_bytes(data)
    np.testing.assert_array_equal(
        lio.load_panorama(tmp_path / "rgbe.hdr").numpy(), rgbe_to_float(stored)
    )


@pytest.mark.parametrize("rle", [True, False])
def test_hdr_truncated_at_many_points(tmp_path: Path, rle: bool) -> None:
    source = tmp_path / "whole.hdr"
    lio.write_hdr(source, hdr_image(), rle=rle)
    data = source.read_bytes()
    pixels_at = data.index(b"\n", data.index(b"\n\n") + 2) + 1
    cuts = [3, 12, pixels_at - 5, pixels_at - 1, pixels_at, pixels_at + 1]
    cuts += np.linspace(pixels_at + 2, len(data) - 1, 10).astype(int).tolist()
    for cut in cuts:
        path = tmp_path / f"cut{cut}.hdr"
        path.write_bytes(data[:cut])
        reason = read_error(path)
        assert "truncated" in reason or "resolution" in reason, (cut, reason)


def test_hdr_real_panorama_round_trips(tmp_path: Path) -> None:
    """A real 1024 x 512 panorama as RLE RGBE (about 85k runs) decodes within RGBE precision."""
    image = lio.load_panorama(EXAMPLES / "forest.exr").numpy()
    path = tmp_path / "forest.hdr"
    lio.write_hdr(path, image)
    pixels = lio.load_panorama(path).numpy()
    largest = image.max(axis=-1, keepdims=True)
    assert (np.abs(pixels - image) <= RGBE_RTOL * largest).all()


@pytest.mark.parametrize(
    ("header", "resolution", "reason"),
    [
        (("FORMAT=32-bit_rle_foo",), "-Y 16 +X 32", "unsupported Radiance FORMAT"),
        (("EXPOSURE=abc",), "-Y 16 +X 32", "EXPOSURE"),
        (("EXPOSURE=0",), "-Y 16 +X 32", "EXPOSURE"),
        ((), "-Y 16 -Y 32", "bad Radiance resolution line"),
        ((), "16 32", "bad Radiance resolution line"),
        ((), "-Y 0 +X 0", "zero size"),
    ],
)
def test_hdr_bad_headers(tmp_path: Path, header, resolution: str, reason: str) -> None:
    path = tmp_path / "bad.hdr"
    path.write_bytes(hdr_bytes(resolution, random_rgbe((H, W)).tobytes(), header))
    assert reason in read_error(path)


def test_hdr_unknown_program_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "odd.hdr"
    path.write_bytes(hdr_bytes("-Y 16 +X 32", b"").replace(b"#?RADIANCE", b"#?SOMETHING"))
    assert "expected #?RADIANCE or #?RGBE" in read_error(path)


# --- validation common to both formats -------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    assert read_error(tmp_path / "nope.exr") == "no such file or directory"


def test_directory(tmp_path: Path) -> None:
    assert "is a directory" in read_error(tmp_path)


def test_empty_file(tmp_path: Path) -> None:
    (tmp_path / "empty.hdr").write_bytes(b"")
    assert read_error(tmp_path / "empty.hdr") == "file is empty"


@pytest.mark.parametrize(
    ("name", "reason"),
    [
        ("noise.exr", "not an OpenEXR file"),
        ("noise.hdr", "not a Radiance HDR file"),
        ("noise.bin", "unknown file format"),
    ],
)
def test_random_bytes(tmp_path: Path, name: str, reason: str) -> None:
    data = b"\x00\x17" + np.random.default_rng(0).bytes(4000)
    (tmp_path / name).write_bytes(data)
    assert reason in read_error(tmp_path / name)


def test_png_is_named(tmp_path: Path) -> None:
    (tmp_path / "photo.exr").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    assert "PNG" in read_error(tmp_path / "photo.exr")


def test_format_is_told_by_content_not_name(tmp_path: Path) -> None:
    image = hdr_image()
    lio.write_exr(tmp_path / "really_exr.hdr", image)
    panorama = lio.read_panorama(tmp_path / "really_exr.hdr")
    np.testing.assert_array_equal(panorama.pixels.numpy(), image)
    assert "OpenEXR" in panorama.warnings[0]
    lio.write_hdr(tmp_path / "really_hdr.exr", image)
    np.testing.assert_allclose(lio.load_panorama(tmp_path / "really_hdr.exr"), image, rtol=1e-2)


# 32 x 17 is a row off 2:1, read as latlong (below); 32 x 18 two rows off, refused.
@pytest.mark.parametrize(("height", "width"), [(16, 48), (16, 16), (18, 32)])
@pytest.mark.parametrize("suffix", [".exr", ".hdr"])
def test_not_two_to_one(tmp_path: Path, height: int, width: int, suffix: str) -> None:
    path = tmp_path / f"wrong{suffix}"
    writer = lio.write_exr if suffix == ".exr" else lio.write_hdr
    writer(path, hdr_image(height, width))
    reason = read_error(path)
    assert f"{width}x{height}" in reason and "W = 2 H" in reason


# --- writers ----------------------------------------------------------------------------


def test_write_exr_checks_its_arguments(tmp_path: Path) -> None:
    path = tmp_path / "out.exr"
    with pytest.raises(LightfitError, match="expected an image of shape"):
        lio.write_exr(path, np.zeros((H, W, 3), np.float32), channels="RGBA")
    with pytest.raises(LightfitError, match="unknown EXR compression"):
        lio.write_exr(path, np.zeros((H, W, 3), np.float32), compression="gzip9")
    with pytest.raises(LightfitError, match="cannot write EXR file"):
        lio.write_exr(tmp_path / "no" / "dir.exr", np.zeros((H, W, 3), np.float32))


def test_write_exr_accepts_tensors(tmp_path: Path) -> None:
    image = torch.from_numpy(hdr_image())
    lio.write_exr(tmp_path / "t.exr", image)
    assert torch.equal(lio.load_panorama(tmp_path / "t.exr"), image)


def test_write_hdr_checks_its_arguments(tmp_path: Path) -> None:
    path = tmp_path / "out.hdr"
    with pytest.raises(LightfitError, match="unknown orientation"):
        lio.write_hdr(path, hdr_image(), orientation="-Y -Y")
    with pytest.raises(LightfitError, match="expected an image of shape"):
        lio.write_hdr(path, np.zeros((H, W, 4), np.float32))
    with pytest.raises(LightfitError, match="NaN or infinite"):
        lio.write_hdr(path, np.full((H, W, 3), math.inf, np.float32))


# --- find_panoramas ---------------------------------------------------------------------


def test_find_panoramas(tmp_path: Path) -> None:
    shots = tmp_path / "shots"
    (shots / "b" / "deep").mkdir(parents=True)
    (shots / "a").mkdir()
    for name in ("b/deep/z.hdr", "b/x.EXR", "a/y.exr", "top.Hdr", "notes.txt", "a/y.exr.bak"):
        (shots / name).write_bytes(b"")
    (tmp_path / "empty").mkdir()
    (tmp_path / "holds_no_panoramas").mkdir()
    (tmp_path / "holds_no_panoramas" / "readme.md").write_text("hi")
    (tmp_path / "photo.png").write_bytes(b"")
    args = [
        str(tmp_path / "photo.png"),
        str(shots),
        str(tmp_path / "empty"),
        str(tmp_path / "missing.exr"),
        str(tmp_path / "holds_no_panoramas"),
    ]
    found = lio.find_panoramas(args)
    expected_files = sorted(
        os.path.join(str(shots), name) for name in ("a/y.exr", "b/deep/z.hdr", "b/x.EXR", "top.Hdr")
    )
    assert found == [
        (str(tmp_path / "photo.png"), None),
        *[(name, None) for name in expected_files],
        (args[2], f"{args[2]}: directory holds no .exr or .hdr files"),
        (args[3], f"{args[3]}: no such file or directory"),
        (args[4], f"{args[4]}: directory holds no .exr or .hdr files"),
    ]


def test_find_panoramas_keeps_order_and_duplicates(tmp_path: Path) -> None:
    for name in ("b.exr", "a.exr"):
        (tmp_path / name).write_bytes(b"")
    args = [str(tmp_path / "b.exr"), str(tmp_path / "a.exr"), str(tmp_path / "b.exr")]
    assert lio.find_panoramas(args) == [(arg, None) for arg in args]


# --- streaming: open_panorama / PanoramaReader.blocks ----------------------------------


def streamed(path: Path, max_pixels: int) -> tuple[np.ndarray, list[lio.PixelBlock], list[str]]:
    """The image gathered from ``blocks(max_pixels)``, the blocks, and the warnings."""
    with lio.open_panorama(path) as reader:
        blocks = list(reader.blocks(max_pixels))
        image = np.full((reader.height, reader.width, 3), np.nan, dtype=np.float32)
        covered = np.zeros((reader.height, reader.width), dtype=np.int64)
        for block in blocks:
            assert block.planes.dtype == np.float32 and block.planes.shape[0] == 3
            rows, cols = block.planes.shape[1:]
            image[block.row : block.row + rows, block.col : block.col + cols] = (
                block.planes.transpose(1, 2, 0)
            )
            covered[block.row : block.row + rows, block.col : block.col + cols] += 1
        assert (covered == 1).all()  # every pixel exactly once
        return image, blocks, reader.warnings


def exr_tiled(path: Path, image: np.ndarray, tile: tuple[int, int], half: bool = False) -> None:
    tiles = OpenEXR.TileDescription()
    tiles.xSize, tiles.ySize, tiles.mode = *tile, OpenEXR.ONE_LEVEL
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.tiledimage, "tiles": tiles}
    dtype = np.float16 if half else np.float32
    planes = {c: np.ascontiguousarray(image[:, :, i], dtype) for i, c in enumerate("RGB")}
    OpenEXR.File(header, planes).write(str(path))


class _CountingDecoder:
    """Stands in for the bindings' reader, noting every range of rows asked of it."""

    def __init__(self, decoder: OpenEXR.InputFile) -> None:
        self.decoder, self.ranges = decoder, []

    def channels(self, names, pixel_type, first, last):
        self.ranges.append((first, last))
        return self.decoder.channels(names, pixel_type, first, last)

    def close(self) -> None:
        self.decoder.close()


def streamed_exr(path: Path, max_pixels: int) -> tuple[np.ndarray, list, list]:
    """Like ``streamed``, and the ranges of rows the bindings were asked to decode."""
    opened = lio.open_panorama

    def counting(name):
        reader = opened(name)
        reader._source._file = counting.decoder = _CountingDecoder(reader._source._file)
        return reader

    lio.open_panorama = counting
    try:
        gathered, blocks, _ = streamed(path, max_pixels)
    finally:
        lio.open_panorama = opened
    return gathered, blocks, counting.decoder.ranges


@pytest.mark.parametrize(
    ("compression", "half", "chunk_rows"),
    [("none", False, 1), ("zip", True, 16), ("piz", True, 32), ("dwab", False, 256)],
)
@pytest.mark.parametrize("block_rows", [1, 40, 10_000])
def test_exr_is_decoded_in_whole_chunks_and_handed_out_in_blocks(
    tmp_path: Path, compression: str, half: bool, chunk_rows: int, block_rows: int
) -> None:
    image = smooth_image(256, 512) * hdr_image(256, 512)
    path = tmp_path / "pano.exr"
    lio.write_exr(path, image, half=half, compression=compression)
    gathered, blocks, ranges = streamed_exr(path, 512 * block_rows)
    # The bindings' whole-part reader agrees sample for sample, lossy codecs included.
    part = OpenEXR.File(str(path), separate_channels=True).parts[0]
    whole = np.stack([part.channels[c].pixels for c in "RGB"], axis=-1).astype(np.float32)
    np.testing.assert_array_equal(gathered, np.maximum(whole, 0))
    decoded = [last - first + 1 for first, last in ranges]
    unit = min(max(block_rows // chunk_rows, 1) * chunk_rows, 256)
    assert max(block.planes.shape[1] for block in blocks) == min(block_rows, unit)
    assert decoded[:-1] == [unit] * (len(decoded) - 1) and sum(decoded) == 256
    assert all(first % chunk_rows == 0 for first, _ in ranges)


@pytest.mark.parametrize("tile", [(16, 16), (64, 24), (512, 1)])
def test_exr_tiled_streams_by_rows_of_tiles(tmp_path: Path, tile: tuple[int, int]) -> None:
    image = hdr_image(128, 256)
    path = tmp_path / "tiled.exr"
    exr_tiled(path, image, tile, half=True)
    gathered, blocks, _ = streamed(path, 256 * 30)
    np.testing.assert_array_equal(gathered, image.astype(np.float16).astype(np.float32))
    assert all(block.planes.shape[1] % tile[1] == 0 or block is blocks[-1] for block in blocks)
    assert max(block.planes.shape[1] for block in blocks) <= max(30 // tile[1], 1) * tile[1]


def test_exr_streams_from_a_data_window_and_a_multi_part_file(tmp_path: Path) -> None:
    image = hdr_image(64, 128)
    planes = {c: np.ascontiguousarray(image[:, :, i]) for i, c in enumerate("RGB")}
    header = {
        "compression": OpenEXR.PIZ_COMPRESSION,
        "dataWindow": (np.array([-7, 33], np.int32), np.array([-7 + 127, 33 + 63], np.int32)),
        "displayWindow": (np.array([0, 0], np.int32), np.array([9, 9], np.int32)),
    }
    other = {c: np.ascontiguousarray(2 * image[:, :, i]) for i, c in enumerate("RGB")}
    second = {"displayWindow": header["displayWindow"]}  # parts must share the display window
    parts = [OpenEXR.Part(header, planes, "beauty"), OpenEXR.Part(second, other, "other")]
    OpenEXR.File(parts).write(str(tmp_path / "multi.exr"))
    gathered, blocks, _ = streamed(tmp_path / "multi.exr", 128 * 32)
    np.testing.assert_array_equal(gathered, image)
    assert [block.row for block in blocks] == [0, 32]


def test_exr_header_and_chunk_table_beyond_the_first_bytes(tmp_path: Path, monkeypatch) -> None:
    """Files larger than the bytes read first: the header grows, chunk sizes are read apart."""
    image = hdr_image(64, 128)
    lio.write_exr(tmp_path / "pano.exr", image, compression="none")
    data = (tmp_path / "pano.exr").read_bytes()
    monkeypatch.setattr(read, "_HEAD_BYTES", 24)
    np.testing.assert_array_equal(lio.load_panorama(tmp_path / "pano.exr").numpy(), image)
    (tmp_path / "cut.exr").write_bytes(data[: len(data) - 100])
    assert "truncated" in read_error(tmp_path / "cut.exr")
    (tmp_path / "header_cut.exr").write_bytes(data[:200])
    assert "truncated" in read_error(tmp_path / "header_cut.exr")


def test_exr_grey_streams_replicated(tmp_path: Path) -> None:
    grey = smooth_image(32, 64)[:, :, 1:2]
    lio.write_exr(tmp_path / "grey.exr", grey, channels="Y", half=True, compression="zip")
    gathered, _, _ = streamed(tmp_path / "grey.exr", 64 * 16)
    expected = np.repeat(grey.astype(np.float16).astype(np.float32), 3, axis=-1)
    np.testing.assert_array_equal(gathered, expected)


@pytest.mark.parametrize("orientation", ORIENTATIONS)
@pytest.mark.parametrize("rle", [True, False])
def test_hdr_streams_in_scanline_blocks(
    tmp_path: Path, monkeypatch, orientation: str, rle: bool
) -> None:
    """Column-major files stream in blocks of columns; tiny reads split scanlines."""
    image = hdr_image(32, 64)
    path = tmp_path / "pano.hdr"
    lio.write_hdr(path, image, rle=rle, orientation=orientation)
    whole = lio.load_panorama(path).numpy()
    monkeypatch.setattr(hdr, "_READ_BYTES", 61)
    monkeypatch.setattr(hdr, "_RLE_EXPAND_SAMPLES", 4 * 64 * 3)
    gathered, blocks, _ = streamed(path, 64 * 5)
    np.testing.assert_array_equal(gathered, whole)
    column_major = orientation.startswith(("+X", "-X"))
    assert len(blocks) == (-(-64 // 10) if column_major else -(-32 // 5))
    assert all((block.row == 0) if column_major else (block.col == 0) for block in blocks)


def test_hdr_old_style_repeats_stream_across_blocks_and_reads(tmp_path: Path, monkeypatch) -> None:
    """A repeat run longer than a block, split across reads, still expands to the image."""
    first, second = (200, 150, 100, 130), (180, 20, 130, 125)
    body = bytes((*first, 1, 1, 1, 255, 1, 1, 1, 3, *second, 1, 1, 1, 255, 1, 1, 1, 3))
    path = tmp_path / "old.hdr"
    path.write_bytes(hdr_bytes("-Y 32 +X 64", body))
    stored = np.array([first] * 1024 + [second] * 1024, dtype=np.uint8).reshape(32, 64, 4)
    monkeypatch.setattr(hdr, "_READ_BYTES", 8)
    for max_pixels in (64, 64 * 3, 64 * 32):
        gathered, _, _ = streamed(path, max_pixels)
        np.testing.assert_array_equal(gathered, rgbe_to_float(stored))


def test_hdr_mixed_rle_and_flat_scanlines_stream(tmp_path: Path, monkeypatch) -> None:
    stored = random_rgbe((H, W))
    per_line = [rle_encode(stored[i : i + 1]) for i in range(H)]
    per_line[5] = stored[5].tobytes()
    path = tmp_path / "mixed.hdr"
    path.write_bytes(hdr_bytes(f"-Y {H} +X {W}", b"".join(per_line)))
    monkeypatch.setattr(hdr, "_READ_BYTES", 50)
    gathered, _, _ = streamed(path, W * 3)
    np.testing.assert_array_equal(gathered, rgbe_to_float(stored))


@pytest.mark.parametrize("rle", [True, False])
def test_hdr_truncated_while_streaming(tmp_path: Path, monkeypatch, rle: bool) -> None:
    lio.write_hdr(tmp_path / "whole.hdr", hdr_image(32, 64), rle=rle)
    data = (tmp_path / "whole.hdr").read_bytes()
    monkeypatch.setattr(hdr, "_READ_BYTES", 100)
    for cut in np.linspace(len(data) // 3, len(data) - 1, 5).astype(int):
        (tmp_path / "cut.hdr").write_bytes(data[:cut])
        with pytest.raises(LightfitError) as excinfo, lio.open_panorama(tmp_path / "cut.hdr") as r:
            list(r.blocks(64 * 4))
        assert "truncated" in assert_one_line_error(excinfo, tmp_path / "cut.hdr")


def test_bad_values_are_counted_over_every_block(tmp_path: Path) -> None:
    image = hdr_image(64, 128)
    image[3, 5, 0] = image[40, 7] = np.nan
    image[60, 100, 2] = np.inf
    lio.write_exr(tmp_path / "bad.exr", image, compression="zip")
    with lio.open_panorama(tmp_path / "bad.exr") as reader:
        handed_out = []
        with pytest.raises(LightfitError, match=r"2 NaN and 1 infinite pixels \(of 8192\)"):
            for block in reader.blocks(128 * 16):
                handed_out.append(block.row)
    assert handed_out == []  # the first block already held a NaN


def test_negatives_are_clamped_and_counted_over_every_block(tmp_path: Path) -> None:
    image = hdr_image(64, 128)
    image[2, :7, 1] = image[50, 3:5] = -1.5
    image[63, 0, 2] = -0.0  # the sign bit alone is not negative
    lio.write_exr(tmp_path / "neg.exr", image, compression="zip")
    gathered, _, warnings = streamed(tmp_path / "neg.exr", 128 * 16)
    assert warnings == ["clamped 13 negative pixel values to zero"]
    np.testing.assert_array_equal(gathered, np.maximum(image, 0))


def test_open_panorama_checks_before_any_pixel(tmp_path: Path) -> None:
    lio.write_exr(tmp_path / "wide.exr", hdr_image(16, 48))
    with pytest.raises(LightfitError, match="W = 2 H"):
        lio.open_panorama(tmp_path / "wide.exr")
    lio.write_hdr(tmp_path / "pano.exr", hdr_image(16, 32), orientation="+X -Y")
    with lio.open_panorama(tmp_path / "pano.exr") as reader:
        assert (reader.height, reader.width) == (16, 32)
        assert "Radiance" in reader.warnings[0]


@pytest.mark.parametrize("shape", [(257, 512), (255, 512), (256, 513), (256, 511), (256, 514)])
@pytest.mark.parametrize("projection", ["auto", "latlong"])
def test_a_latlong_a_row_or_a_column_off_two_to_one_is_read_with_a_warning(
    tmp_path: Path, shape: tuple[int, int], projection: str
) -> None:
    """512 x 257 and the like: read as latlong (rows over 180 degrees, columns over 360), the
    warning saying so; the picture resampled to 2:1; the pixels' solid angles still 4 pi."""
    from lightfit_torch.io.layouts import pixel_geometry, to_latlong

    height, width = shape
    path = tmp_path / "near.exr"
    lio.write_exr(path, np.full((height, width, 3), 0.5, np.float32))
    panorama = lio.read_panorama(path, projection)
    assert panorama.projection == "latlong" and tuple(panorama.pixels.shape) == (*shape, 3)
    (warning,) = panorama.warnings
    assert f"{width}x{height}" in warning and "not 2:1" in warning and "latlong" in warning
    assert tuple(to_latlong(panorama.pixels, "latlong").shape) == (height, 2 * height, 3)
    _, omega = pixel_geometry("latlong", height, width)
    assert math.isclose(float(omega.sum()), 4 * math.pi, rel_tol=1e-12)


def test_the_warning_of_a_near_two_to_one_reaches_the_record(tmp_path: Path) -> None:
    from lightfit_torch.cli import main

    path, out = tmp_path / "near.exr", tmp_path / "lights.jsonl"
    lio.write_exr(path, np.full((33, 64, 3), 0.5, np.float32))
    argv = ["fit", str(path), "--lights", "1", "--probe-faces", "80", "--readers", "1"]
    assert main([*argv, "--no-progress", "--out", str(out)]) == 0
    import json

    (record,) = [json.loads(line) for line in out.read_text().splitlines()]
    assert record["projection"] == "latlong" and (record["width"], record["height"]) == (64, 33)
    assert any("not 2:1" in warning for warning in record["warnings"])
    assert math.isclose(record["ambient"][0], 0.5, rel_tol=1e-3)  # uniform: ambient c


@pytest.mark.parametrize("shape", [(300, 512), (253, 512), (64, 64)])
def test_a_shape_far_from_two_to_one_is_still_refused_as_latlong(
    tmp_path: Path, shape: tuple[int, int]
) -> None:
    height, width = shape
    path = tmp_path / "odd.exr"
    lio.write_exr(path, np.full((height, width, 3), 0.5, np.float32))
    with pytest.raises(LightfitError, match=f"{width}x{height}.*W = 2 H"):
        lio.read_panorama(path, "latlong")
