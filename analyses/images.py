"""Plain-NumPy figures that `hvc analyse --out` writes: a matrix as a heatmap, groups of
2-D points as a scatter, and PNGs written atomically."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def write_png(path: Path, img: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG, atomically (a reader never sees half a file)."""
    import imageio.v2 as imageio
    from hvc_core.io import atomic_path
    with atomic_path(path) as tmp:
        imageio.imwrite(tmp, np.asarray(img, np.uint8), format="PNG")


def upscale(img: np.ndarray, scale: int) -> np.ndarray:
    """Each pixel as a scale × scale block (nearest neighbour, no blur)."""
    return np.repeat(np.repeat(img, scale, 0), scale, 1)


def heatmap(values: np.ndarray, scale: int, rows=(), cols=()) -> np.ndarray:
    """A [0, 1] matrix as an RGB image, with white lines before the given rows and columns."""
    from analyses.saliency import colourise
    img = upscale(colourise(values), scale)
    for b in rows:
        img[b * scale, :] = 255
    for b in cols:
        img[:, b * scale] = 255
    return img


def scatter(groups: list[tuple[np.ndarray, tuple]], size: int = 480, dot: int = 3) -> np.ndarray:
    """Points (n, 2) of each group as coloured dots on a white square, one shared scale."""
    pts = np.concatenate([g for g, _ in groups if len(g)])
    lo, hi = pts.min(0), pts.max(0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    img = np.full((size, size, 3), 255, np.uint8)
    for g, colour in groups:
        for x, y in g:
            c = int(dot + (x - lo[0]) / span[0] * (size - 1 - 2 * dot))
            r = int(size - 1 - dot - (y - lo[1]) / span[1] * (size - 1 - 2 * dot))
            img[max(r - dot, 0):r + dot + 1, max(c - dot, 0):c + dot + 1] = colour
    return img
