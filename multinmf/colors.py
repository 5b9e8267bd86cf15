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
    return colors_of(np.arange(n))


def colors_of(labels: np.ndarray) -> np.ndarray:
    """(len(labels), 3) uint8 colour of each label value (>= 0): the palette for the first 20, then a
    golden-ratio walk in hue. A colour depends on the value alone, so huge label ids cost nothing."""
    labels = np.asarray(labels, dtype=np.int64)
    palette = labels < len(_PALETTE)
    rgb = np.empty((len(labels), 3), dtype=np.uint8)
    rgb[palette] = _PALETTE[labels[palette]]
    rest = labels[~palette] - len(_PALETTE)
    rgb[~palette] = _hsv_to_rgb((rest * 0.618033988749895) % 1.0, 0.65, 0.9)
    return rgb


def _hsv_to_rgb(h: np.ndarray, s: float, v: float) -> np.ndarray:
    k = (np.array([5.0, 3.0, 1.0]) + 6.0 * h[:, None]) % 6.0
    rgb = v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)
    return np.round(255 * rgb).astype(np.uint8)
