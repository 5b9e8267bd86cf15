"""Label colours: one distinct RGB colour per segment label."""

from __future__ import annotations

import numpy as np

# Tableau-like palette: distinct at a glance; further colours come from the golden-ratio hue walk.
_PALETTE = np.array([
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
    (174, 199, 232), (255, 187, 120), (152, 223, 138), (255, 152, 150), (197, 176, 213),
    (196, 156, 148), (247, 182, 210), (199, 199, 199), (219, 219, 141), (158, 218, 229),
], dtype=np.uint8)


def label_colors(n: int) -> np.ndarray:
    """(n, 3) uint8 RGB colours, one per label, distinct for the first 20."""
    if n <= len(_PALETTE):
        return _PALETTE[:n].copy()
    hue = (np.arange(n - len(_PALETTE)) * 0.618033988749895) % 1.0
    extra = _hsv_to_rgb(hue, 0.65, 0.9)
    return np.concatenate([_PALETTE, extra])


def _hsv_to_rgb(h: np.ndarray, s: float, v: float) -> np.ndarray:
    k = (np.array([5.0, 3.0, 1.0]) + 6.0 * h[:, None]) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return np.round(255 * rgb).astype(np.uint8)
