"""Images for the wire: bytes as given, a file's bytes, or a numpy array encoded as PNG.

The server decodes JPEG and PNG. An array is encoded here as a lossless PNG (zlib only, no
imaging library needed), so what the server sees is exactly the array's pixels.
"""

from __future__ import annotations

import os
import struct
import zlib
from typing import Any, Union

ImageLike = Union[bytes, bytearray, memoryview, str, "os.PathLike[str]", Any]


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return (struct.pack(">I", len(data)) + kind + data +
            struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))


def encode_png(array: Any, color: str = "bgr") -> bytes:
    """A PNG of an 8-bit array: HxW (grey), HxWx1, HxWx3 or HxWx4 (alpha dropped).

    `color` names the channel order of a 3- or 4-channel array: "bgr" (OpenCV's, the default)
    or "rgb" (PIL's, matplotlib's). Anything else raises ValueError naming what is wrong.
    """
    import numpy as np  # only when an array is given

    a = np.asarray(array)
    if a.dtype != np.uint8:
        raise ValueError(f"image array has dtype {a.dtype}, must be uint8")
    if color not in ("bgr", "rgb"):
        raise ValueError(f"color is {color!r}, must be 'bgr' or 'rgb'")
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 3 and a.shape[2] == 4:
        a = a[:, :, :3]
    if a.ndim == 2:
        colour_type = 0
    elif a.ndim == 3 and a.shape[2] == 3:
        colour_type = 2
        if color == "bgr":
            a = a[:, :, ::-1]
    else:
        raise ValueError(f"image array has shape {a.shape}, must be HxW, HxWx1, HxWx3 or HxWx4")
    height, width = a.shape[0], a.shape[1]
    if height == 0 or width == 0:
        raise ValueError(f"image array has shape {a.shape}: empty")
    rows = np.ascontiguousarray(a).reshape(height, -1)
    raw = np.zeros((height, rows.shape[1] + 1), dtype=np.uint8)  # filter byte 0 per row
    raw[:, 1:] = rows
    header = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", header) +
            _png_chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)) + _png_chunk(b"IEND", b""))


def image_bytes(image: ImageLike, color: str = "bgr") -> bytes:
    """The bytes to send for `image`: bytes-like as is, a path's contents, an array as PNG."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
    elif isinstance(image, (str, os.PathLike)):
        with open(image, "rb") as f:
            data = f.read()
    elif hasattr(image, "__array_interface__") or hasattr(image, "__array__"):
        return encode_png(image, color)
    else:
        raise TypeError(f"image is a {type(image).__name__}: give bytes, a path or a numpy array")
    if not data:
        raise ValueError("image is empty")
    return data
