"""Drawing the marks the thought-generation prompts refer to (paper appendix A).

* `draw_corner_label(image, "before")`: the text label on the bottom right of a screenshot / view.
* `draw_point_marker(image, (x, y), "Next point")`: the moveto target on the embodied before-image.

Both return a new uint8 (H, W, 3) array and never modify the input. Sizes scale with the image so the
marks read the same on a 270-px CPU screenshot and a 1080×2400 phone frame.
"""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw, ImageFont


def _font(px: int) -> ImageFont.FreeTypeFont:
    return ImageFont.load_default(size=max(8, int(px)))


def _as_pil(image: np.ndarray) -> Image.Image:
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ValueError(f"image must be uint8 (H, W, 3), got {arr.dtype} {arr.shape}")
    return Image.fromarray(arr).copy()


def draw_corner_label(image: np.ndarray, text: str) -> np.ndarray:
    """Draws `text` in a white box with a black outline at the bottom-right corner.

    Args:
      image: uint8 (H, W, 3).
      text: the label ("before" / "after").

    Returns:
      A labelled copy, uint8 (H, W, 3).
    """
    img = _as_pil(image)
    w, h = img.size
    px = max(10, round(0.045 * min(w, h)))
    f = _font(px)
    draw = ImageDraw.Draw(img)
    x0, y0, x1, y1 = draw.textbbox((0, 0), text, font=f)
    pad = max(3, px // 3)
    bw, bh = x1 - x0 + 2 * pad, y1 - y0 + 2 * pad
    margin = max(2, px // 4)
    bx1, by1 = w - margin, h - margin
    bx0, by0 = max(0, bx1 - bw), max(0, by1 - bh)
    draw.rectangle((bx0, by0, bx1, by1), fill=(255, 255, 255), outline=(0, 0, 0), width=max(1, px // 10))
    draw.text((bx0 + pad - x0, by0 + pad - y0), text, font=f, fill=(0, 0, 0))
    return np.asarray(img, dtype=np.uint8)


def draw_point_marker(image: np.ndarray, point: tuple[float, float], label: str = "Next point") -> np.ndarray:
    """Draws a red ringed dot at `point` and `label` beside it (kept inside the image).

    Args:
      image: uint8 (H, W, 3).
      point: (x, y) pixels of `image`; clamped to the frame (a target on the border still shows).
      label: the text next to the dot.

    Returns:
      A marked copy, uint8 (H, W, 3).
    """
    img = _as_pil(image)
    w, h = img.size
    if not (np.isfinite(point[0]) and np.isfinite(point[1])):
        raise ValueError(f"point must be finite, got {point}")
    x = float(np.clip(point[0], 0, w - 1))
    y = float(np.clip(point[1], 0, h - 1))
    r = max(3.0, 0.015 * min(w, h))
    draw = ImageDraw.Draw(img)
    draw.ellipse(
        (x - 2 * r, y - 2 * r, x + 2 * r, y + 2 * r), outline=(255, 255, 255), width=max(1, round(r / 2))
    )
    draw.ellipse((x - r, y - r, x + r, y + r), fill=(255, 0, 0), outline=(255, 255, 255))
    px = max(10, round(0.04 * min(w, h)))
    f = _font(px)
    tx0, ty0, tx1, ty1 = draw.textbbox((0, 0), label, font=f)
    tw, th = tx1 - tx0, ty1 - ty0
    # right of the dot unless that leaves the frame, then left; above unless at the top
    lx = x + 2.5 * r if x + 2.5 * r + tw < w else x - 2.5 * r - tw
    ly = y - 2.5 * r - th if y - 2.5 * r - th > 0 else y + 2.5 * r
    lx, ly = float(np.clip(lx, 0, max(0, w - tw))), float(np.clip(ly, 0, max(0, h - th)))
    pad = max(2, px // 5)
    draw.rectangle((lx - pad, ly - pad, lx + tw + pad, ly + th + pad), fill=(255, 255, 255))
    draw.text((lx - tx0, ly - ty0), label, font=f, fill=(255, 0, 0))
    return np.asarray(img, dtype=np.uint8)
