"""Reading prompt images safely: bytes in, an RGBA array out, or a clear error.

What is refused, and why, before any pixel is decoded where possible:

* more bytes than ``max_bytes``;
* anything that is not PNG, JPEG or WebP, judged by its first bytes (a text file named
  ``.png`` is "not a PNG, JPEG or WebP image"), never by its name;
* more pixels than ``max_pixels`` or a side longer than ``max_side``, read from the header
  (a 30000×30000 PNG of a few kilobytes is refused without allocating 3.6 GB) — Pillow's
  own decompression-bomb check is kept as a second line;
* truncated or corrupt data, found by decoding fully (Pillow's lenient
  ``LOAD_TRUNCATED_IMAGES`` is not used).

EXIF orientation is applied, so a phone photo comes out upright. Pillow and numpy only: the
client calls this at submit time.
"""

from __future__ import annotations

import io
import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

RGBA = NDArray[np.uint8]

_MAGIC = (
    (b"\x89PNG\r\n\x1a\n", "png"),
    (b"\xff\xd8\xff", "jpeg"),
)


@dataclass(frozen=True)
class ImageLimits:
    max_bytes: int = 32 * 1024 * 1024
    max_pixels: int = 4096 * 4096
    max_side: int = 8192

    @classmethod
    def within(cls, max_prompt_bytes: int) -> ImageLimits:
        """The default limits, the bytes capped also by ``MESHRAG_MAX_PROMPT_MB`` (a
        smaller prompt limit lowers the image limit; a larger one does not raise it)."""
        return cls(max_bytes=min(cls.max_bytes, max_prompt_bytes))


def sniff_format(data: bytes) -> str | None:
    """'png', 'jpeg' or 'webp' from the magic bytes, else None."""
    for magic, name in _MAGIC:
        if data.startswith(magic):
            return name
    if len(data) >= 12 and data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "webp"
    return None


def read_image(data: bytes, limits: ImageLimits | None = None, name: str = "image") -> RGBA:
    """Decode a PNG, JPEG or WebP image -> rgba : (h,w,4) uint8, EXIF orientation applied.

    Raises ValueError naming ``name`` and the problem.
    """
    from PIL import Image, ImageOps, UnidentifiedImageError

    limits = limits or ImageLimits()
    if not data:
        raise ValueError(f"{name} is empty (0 bytes)")
    if len(data) > limits.max_bytes:
        raise ValueError(
            f"{name} is {len(data) / 2**20:.1f} MiB; "
            f"the limit is {limits.max_bytes / 2**20:.0f} MiB"
        )
    fmt = sniff_format(data)
    if fmt is None:
        head = data[:8]
        raise ValueError(f"{name} is not a PNG, JPEG or WebP image (it starts with {head!r})")
    if fmt == "png" and len(data) >= 24 and data[12:16] == b"IHDR":
        # the size is in the first chunk: refuse a bomb before Pillow sees it
        _check_size(name, fmt, int.from_bytes(data[16:20]), int.from_bytes(data[20:24]), limits)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data), formats=[fmt.upper()]) as im:
                w, h = im.size
                _check_size(name, fmt, w, h, limits)
                im.load()
                upright = ImageOps.exif_transpose(im)
                rgba = np.asarray(upright.convert("RGBA"), dtype=np.uint8)
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        raise ValueError(f"{name}: too many pixels ({exc})") from None
    except UnidentifiedImageError:
        raise ValueError(f"{name} is not a readable {fmt.upper()} image") from None
    except (OSError, SyntaxError, EOFError) as exc:
        # Pillow reports truncation as OSError("image file is truncated ...")
        raise ValueError(f"{name} is a truncated or corrupt {fmt.upper()} image: {exc}") from None
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.shape[0] < 1 or rgba.shape[1] < 1:
        raise ValueError(f"{name} decoded to an unexpected shape {rgba.shape}")
    return np.ascontiguousarray(rgba)


def _check_size(name: str, fmt: str, w: int, h: int, limits: ImageLimits) -> None:
    if w < 1 or h < 1:
        raise ValueError(f"{name} has no pixels ({w}x{h})")
    if max(w, h) > limits.max_side or w * h > limits.max_pixels:
        raise ValueError(
            f"{name} is a {w}x{h} {fmt.upper()} ({w * h / 1e6:.1f} Mpx); the limits are "
            f"{limits.max_side} px a side and {limits.max_pixels / 1e6:.1f} Mpx"
        )


def encode_png(rgba: RGBA) -> bytes:
    """rgba : (h,w,4) uint8 -> PNG bytes (for renders and tests)."""
    from PIL import Image

    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
        raise ValueError(f"rgba must be (h,w,4) uint8, got {rgba.shape} {rgba.dtype}")
    buf = io.BytesIO()
    Image.fromarray(rgba, "RGBA").save(buf, format="PNG")
    return buf.getvalue()
