"""What a screenshot of the subject's view shows, counted in pixels of the scene's colours
(:data:`app.scene.COLORS` as the default lights shade them in Chromium's software WebGL)."""
from __future__ import annotations

import numpy as np


def load(path) -> np.ndarray:
    from PIL import Image
    return np.asarray(Image.open(path).convert("RGB"), dtype=int)


def masks(img: np.ndarray) -> dict:
    """Where each thing of the view is (boolean images)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return {
        "reference": (r > 190) & (r - g > 90) & (r - b > 100),
        "tip": (b > 150) & (b - r > 80) & (b - g > 40),
        "tractor": (g - r > 55) & (g - b > 35),
        "boom": (r > 200) & (g > 120) & (g < 215) & (b < 120) & (r - b > 110),
        "road": (abs(r - g) < 8) & (abs(g - b) < 10) & (r > 180) & (r < 250),
        "ground": (g - r > 8) & (g - r < 40) & (g - b > 20) & (g > 130),
        "white": (r > 250) & (g > 250) & (b > 250),
    }


def classes(img: np.ndarray) -> dict:
    """Pixel counts of each thing in the view."""
    return {k: int(m.sum()) for k, m in masks(img).items()}


def centroid(img: np.ndarray, what: str, *, erode: int = 0) -> np.ndarray:
    """(row, column) of the middle of one thing's pixels; with ``erode``, of what is left
    after that many erosions (the tip's disc without the trail's thin line, its colour)."""
    m = masks(img)[what]
    if erode:
        from scipy.ndimage import binary_erosion
        m = binary_erosion(m, iterations=erode)
    rows, cols = np.nonzero(m)
    assert len(rows), f"no {what} in the view"
    return np.array([rows.mean(), cols.mean()])


def shows_the_scene(img: np.ndarray) -> dict:
    """The counts, asserted: the reference, the tip, the tractor, the boom, road and ground
    are all in frame, and no white panel covers it."""
    c = classes(img)
    n = img.shape[0] * img.shape[1]
    f = min(1.0, n / (896 * 520))   # the counts below are for a view of 896 × 520 pixels
    assert c["reference"] > 150 * f, c
    assert c["tip"] > 40 * f, c
    assert c["tractor"] > 150 * f, c
    assert c["boom"] > 30 * f, c
    assert c["road"] > 0.02 * n, c
    assert c["ground"] > 0.2 * n, c
    assert c["white"] < 0.002 * n, c   # viser's white panels and toasts are hidden
    return c
