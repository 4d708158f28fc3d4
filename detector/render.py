"""Bird's-eye-view pictures of a frame and its boxes (PNG), for people to see what the data holds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from .boxes import bev_corners

CLASS_COLOURS = {
    "Car": (60, 220, 60),
    "Van": (230, 200, 40),
    "Truck": (230, 130, 40),
    "Pedestrian": (230, 60, 230),
    "Cyclist": (60, 200, 230),
    "DontCare": (120, 120, 120),
}


def render_bev(
    points: np.ndarray,
    boxes: np.ndarray,
    classes: list[str],
    extent: tuple[float, float, float, float] = (-20.0, 80.0, -40.0, 40.0),
    pixels_per_metre: float = 8.0,
    detections: np.ndarray | None = None,
) -> Image.Image:
    """Points coloured by height (x up the image, y to the left), label boxes by class, detections in red."""
    x0, x1, y0, y1 = extent
    w = int((y1 - y0) * pixels_per_metre)
    h = int((x1 - x0) * pixels_per_metre)
    img = np.zeros((h, w, 3), dtype=np.uint8)
    p = np.asarray(points)
    col = ((y1 - p[:, 1]) * pixels_per_metre).astype(np.int64)
    row = ((x1 - p[:, 0]) * pixels_per_metre).astype(np.int64)
    ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    # height above the lowest tenth of the cloud (about the ground): dark blue ground, bright objects
    zg = float(np.percentile(p[:, 2], 10)) if len(p) else 0.0
    z = np.clip((p[ok, 2] - zg - 0.15) / 2.0, 0, 1)
    rgb = np.stack([40 + 215 * z, 60 + 195 * np.sqrt(z), 140 + 60 * (1 - z)], -1).astype(np.uint8)
    order = np.argsort(z)  # objects drawn over the ground
    img[row[ok][order], col[ok][order]] = rgb[order]
    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)

    def poly(corners: np.ndarray, colour: tuple[int, int, int], width: int) -> None:
        pts = [((y1 - c[1]) * pixels_per_metre, (x1 - c[0]) * pixels_per_metre) for c in corners]
        draw.line(pts + [pts[0]], fill=colour, width=width)
        draw.line([pts[0], pts[1]], fill=(255, 255, 255), width=width)  # the front edge

    if len(boxes):
        for c, cls in zip(bev_corners(boxes), classes, strict=True):
            poly(c, CLASS_COLOURS.get(cls, (200, 200, 200)), 2)
    if detections is not None and len(detections):
        for c in bev_corners(detections):
            poly(c, (255, 40, 40), 1)
    ego = [
        (-y0 * pixels_per_metre - 6, x1 * pixels_per_metre),
        (-y0 * pixels_per_metre + 6, x1 * pixels_per_metre),
    ]
    draw.line(ego, fill=(255, 255, 255), width=3)
    return im


def save_bev(path: str | Path, *args, **kwargs) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    render_bev(*args, **kwargs).save(path)
    return path
