"""Panorama files: reading .exr / .hdr with validation, writing .exr / .hdr, the layouts.

The first stage of the flow: a file on disk becomes linear radiance, (H, W, 3) float32 with
row 0 the top, or a one-line :class:`~lightfit_torch.errors.LightfitError`.

- ``read``: the reader API: :func:`read_panorama`, :func:`load_panorama`,
  :func:`open_panorama` (streaming, :class:`PanoramaReader`), :func:`find_panoramas`, and
  the validation of every pixel block.
- ``exr``: the OpenEXR path: header and chunk table checked, pixels by the bindings.
- ``hdr``: the Radiance RGBE path: header, new-style and old-style RLE, all orientations.
- ``write``: the writers: :func:`write_exr`, :class:`ExrRows` (an EXR a block of rows at a
  time), :func:`write_hdr` (RGBE encoding, RLE), and
  :func:`writable_folder` (an output folder checked before the work).
- ``common``: what the readers and writers share: the decoding error, file reads.
- ``layouts``: the other layouts: angular map, mirror ball, cube crosses and strip: pixel
  directions and exact solid angles.
"""

from lightfit_torch.io.read import (
    BLOCK_PIXELS,
    PANORAMA_SUFFIXES,
    Panorama,
    PanoramaReader,
    PixelBlock,
    find_panoramas,
    load_panorama,
    open_panorama,
    read_panorama,
)
from lightfit_torch.io.write import (
    ExrRows,
    temporary_beside,
    writable_folder,
    write_exr,
    write_hdr,
)

__all__ = [
    "BLOCK_PIXELS",
    "PANORAMA_SUFFIXES",
    "ExrRows",
    "Panorama",
    "PanoramaReader",
    "PixelBlock",
    "find_panoramas",
    "load_panorama",
    "open_panorama",
    "read_panorama",
    "temporary_beside",
    "writable_folder",
    "write_exr",
    "write_hdr",
]
