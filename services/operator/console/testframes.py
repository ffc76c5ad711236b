"""Synthetic FPV frames for the console's tests, benchmark and screenshot.

Each frame is a drone's-eye scene (sky, floor grid, a racing gate that comes closer as
``seq`` grows) with ``seq`` written into a strip of black / white blocks along the bottom
edge, so a test can read back which frame the page is showing.
"""
from __future__ import annotations

import functools
import io

import numpy as np
from PIL import Image, ImageDraw, ImageFont

__all__ = ["CODE_BITS", "CODE_BLOCK", "render_test_frame", "read_seq_code"]

CODE_BITS = 16  # seq is encoded modulo 2**16
CODE_BLOCK = 8  # px; one bit per 8 x 8 block, aligned with JPEG's 8 x 8 DCT blocks


@functools.lru_cache(maxsize=4)
def _background(width: int, height: int) -> Image.Image:
    horizon = int(height * 0.46)
    y = np.arange(height, dtype=np.float32)[:, None]
    sky_t = np.clip(y / max(horizon, 1), 0, 1)
    sky = (1 - sky_t)[..., None] * np.array([38, 62, 104]) + sky_t[..., None] * np.array([132, 164, 196])
    ground_t = np.clip((y - horizon) / max(height - horizon, 1), 0, 1)
    ground = (1 - ground_t)[..., None] * np.array([58, 84, 52]) + ground_t[..., None] * np.array([34, 58, 30])
    rgb = np.where((y < horizon)[..., None], sky, ground)
    rgb = np.broadcast_to(rgb, (height, width, 3)).astype(np.uint8)
    image = Image.fromarray(np.ascontiguousarray(rgb))
    draw = ImageDraw.Draw(image)
    cx = width / 2
    for k in range(-12, 13):  # field lines converging at the horizon
        draw.line([(cx + k * width * 0.02, horizon), (cx + k * width * 0.25, height)], fill=(70, 100, 64), width=1)
    for i in range(1, 9):
        yy = horizon + (height - horizon) * (i / 9) ** 2
        draw.line([(0, yy), (width, yy)], fill=(70, 100, 64), width=1)
    return image


def render_test_frame(seq: int, width: int = 640, height: int = 480, fmt: str = "jpeg", quality: int = 85) -> bytes:
    """One encoded (JPEG or PNG) ``width`` x ``height`` test frame showing ``seq``."""
    image = _background(width, height).copy()
    draw = ImageDraw.Draw(image)
    horizon = height * 0.46
    phase = (seq % 60) / 60.0  # the gate approaches, then the next one appears
    size = height * (0.18 + 0.5 * phase)
    gx = width * (0.5 + 0.12 * np.sin(seq / 23.0))
    gy = horizon - size * 0.15
    bar = max(3, int(size * 0.09))
    draw.rectangle([gx - size / 2, gy - size / 2, gx + size / 2, gy + size / 2], outline=(255, 120, 30), width=bar)
    draw.rectangle([gx - size / 2 - bar, gy + size / 2, gx - size / 2, horizon + size * 0.55], fill=(200, 90, 25))
    draw.rectangle([gx + size / 2, gy + size / 2, gx + size / 2 + bar, horizon + size * 0.55], fill=(200, 90, 25))
    draw.rectangle([width * 0.16, horizon - height * 0.1, width * 0.16 + 26, horizon + height * 0.08], fill=(90, 90, 98))
    font = ImageFont.load_default(size=max(10, height // 32))
    label = f"test frame {seq}"
    draw.text((width - 10, height - 10), label, fill=(235, 235, 235), font=font, anchor="rb")
    bits = seq % (1 << CODE_BITS)
    for i in range(CODE_BITS):  # most significant bit first, bottom-left corner
        on = (bits >> (CODE_BITS - 1 - i)) & 1
        x0 = i * CODE_BLOCK
        draw.rectangle([x0, height - CODE_BLOCK, x0 + CODE_BLOCK - 1, height - 1], fill=(255, 255, 255) if on else (0, 0, 0))
    out = io.BytesIO()
    if fmt == "png":
        image.save(out, format="PNG")
    else:
        image.save(out, format="JPEG", quality=quality)
    return out.getvalue()


def read_seq_code(rgba: np.ndarray) -> int:
    """Decode ``seq % 2**16`` from an image array (H, W, 3 or 4), uint8, at the frame's
    native resolution."""
    height = rgba.shape[0]
    y = height - CODE_BLOCK // 2
    bits = 0
    for i in range(CODE_BITS):
        x = i * CODE_BLOCK + CODE_BLOCK // 2
        bits = (bits << 1) | int(rgba[y, x, :3].mean() > 127)
    return bits
