"""PNG pictures from numpy arrays, with the standard library only (no imaging dependency for
the env client): RGB as is, depth through a colour map, labels as flat colours."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

# Label colours: target, obstacle, robot, table/background (the server's label values 0..3).
LABEL_COLOURS = np.array([[230, 60, 50], [60, 120, 230], [150, 150, 150], [25, 25, 25]], np.uint8)


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Writes a uint8 (H, W) grey or (H, W, 3) RGB image."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    if img.ndim == 2:
        colour_type, channels = 0, 1
    elif img.ndim == 3 and img.shape[2] == 3:
        colour_type, channels = 2, 3
    else:
        raise ValueError(f"expected (H, W) or (H, W, 3), got {img.shape}")
    h, w = img.shape[:2]
    rows = np.concatenate([np.zeros((h, 1), np.uint8), img.reshape(h, w * channels)], axis=1)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
        )

    header = struct.pack(">IIBBBBB", w, h, 8, colour_type, 0, 0, 0)
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
    png += chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)) + chunk(b"IEND", b"")
    Path(path).write_bytes(png)


def depth_to_rgb(depth_m: np.ndarray, far_m: float | None = None) -> np.ndarray:
    """Near = bright yellow, far = dark blue; pixels with no depth (0) are black."""
    valid = depth_m > 0
    if not valid.any():
        return np.zeros(depth_m.shape + (3,), np.uint8)
    lo = float(depth_m[valid].min())
    hi = float(far_m or depth_m[valid].max())
    t = np.clip((depth_m - lo) / max(hi - lo, 1e-6), 0, 1)
    rgb = np.stack([255 * (1 - t), 220 * (1 - t) ** 2 + 30 * t, 60 + 140 * t], axis=-1)
    rgb[~valid] = 0
    return rgb.astype(np.uint8)


def labels_to_rgb(labels: np.ndarray) -> np.ndarray:
    return LABEL_COLOURS[np.minimum(labels, len(LABEL_COLOURS) - 1)]


def to_rgb(kind: str, image: np.ndarray) -> np.ndarray:
    """A uint8 (H, W, 3) picture of one image of ``kind`` (rgb, overview, depth, labels)."""
    if kind in ("rgb", "overview"):
        return np.asarray(image, dtype=np.uint8)
    if kind == "depth":
        return depth_to_rgb(image)
    if kind == "labels":
        return labels_to_rgb(image)
    raise ValueError(f"unknown image kind {kind!r}")


def side_by_side(images: list[tuple[str, np.ndarray]]) -> np.ndarray:
    """``(kind, image)`` pictures of one height next to each other, uint8 (H, sum W, 3)."""
    pictures = [to_rgb(kind, image) for kind, image in images]
    if len(pictures) == 1:
        return np.array(pictures[0])  # a copy: the caller may keep or draw on it
    return np.concatenate(pictures, axis=1)
