"""Image files made for tests: good ones from arrays, bad ones byte by byte (seeded)."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np


def png(rgba: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgba, "RGBA" if rgba.shape[-1] == 4 else "RGB").save(buf, format="PNG")
    return buf.getvalue()


def encoded(rgba: np.ndarray, fmt: str, **kw: object) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    mode = "RGBA" if fmt != "JPEG" else "RGB"
    Image.fromarray(rgba[..., :4] if mode == "RGBA" else rgba[..., :3], mode).save(
        buf, format=fmt, **kw
    )
    return buf.getvalue()


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def huge_png_header(width: int = 30000, height: int = 30000) -> bytes:
    """A valid-looking PNG of a few dozen bytes that claims ``width`` × ``height`` pixels."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 6, 0, 0, 0)  # 8-bit RGBA
    idat = zlib.compress(b"\x00" * 64)
    return (
        b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", idat) + _chunk(b"IEND", b"")
    )


def truncated_png(rgba: np.ndarray) -> bytes:
    data = png(rgba)
    return data[: len(data) // 2]


def disc(size: int = 64, radius: float = 0.35, alpha: bool = True) -> np.ndarray:
    """(size,size,4) uint8: a grey disc on transparent black (or on white when not alpha)."""
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    inside = np.hypot(xx - size / 2, yy - size / 2) <= radius * size
    img = np.zeros((size, size, 4), np.uint8)
    if alpha:
        img[inside] = (128, 128, 128, 255)
    else:
        img[...] = (255, 255, 255, 255)
        img[inside] = (60, 60, 60, 255)
    return img
