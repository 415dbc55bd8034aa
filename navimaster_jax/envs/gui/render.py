"""Draws a `Screen` into an RGB screenshot with PIL.

Drawing is a pure function of the screen value and the geometry (no clocks, no randomness beyond what
the screen carries), so equal states give byte-identical screenshots. The bundled Aileron font of
`ImageFont.load_default(size=...)` covers ASCII only, so labels stick to ASCII.
"""

from __future__ import annotations

import dataclasses
import functools
import zlib

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from navimaster_jax.envs.gui.layout import Box, Element, Geometry, Screen

_TEXT = (32, 33, 36)
_SUBTEXT = (95, 99, 104)
_DIVIDER = (224, 224, 224)
_ACCENT = (26, 115, 232)


@functools.lru_cache(maxsize=64)
def font(px: int) -> ImageFont.FreeTypeFont:
    """The default font at `px` pixels (cached: building a FreeType font is slow)."""
    return ImageFont.load_default(size=max(6, int(px)))


def _fit(draw: ImageDraw.ImageDraw, text: str, f: ImageFont.FreeTypeFont, max_w: float) -> str:
    """Truncates `text` with '..' so it fits `max_w` pixels."""
    if draw.textlength(text, font=f) <= max_w:
        return text
    while text and draw.textlength(text + "..", font=f) > max_w:
        text = text[:-1]
    return text + ".."


def _text(
    draw: ImageDraw.ImageDraw,
    xy: tuple[float, float],
    text: str,
    px: float,
    fill,
    max_w: float,
    anchor: str = "lm",
) -> None:
    f = font(round(px))
    draw.text(xy, _fit(draw, text, f, max_w), font=f, fill=fill, anchor=anchor)


def _status_bar(draw: ImageDraw.ImageDraw, g: Geometry, switches: dict[str, bool], dark: bool) -> None:
    _, y0, x1, y1 = g.status_bar
    fg = (240, 240, 240) if dark else _TEXT
    cy = (y0 + y1) / 2
    _text(draw, (g.dp(16), cy), "12:30", g.dp(12), fg, g.dp(60))
    x = x1 - g.dp(16)
    # battery, then the radio indicators the settings switches control (visible feedback of a toggle)
    draw.rectangle((x - g.dp(14), cy - g.dp(5), x, cy + g.dp(5)), outline=fg, width=max(1, round(g.dp(1))))
    draw.rectangle((x - g.dp(12), cy - g.dp(3), x - g.dp(4), cy + g.dp(3)), fill=fg)
    x -= g.dp(22)
    for name, glyph in (("airplane", "A"), ("bluetooth", "B"), ("wifi", "W")):
        if switches.get(name):
            _text(draw, (x, cy), glyph, g.dp(11), fg, g.dp(14), anchor="rm")
            x -= g.dp(14)


def _nav_bar(draw: ImageDraw.ImageDraw, g: Geometry, dark: bool) -> None:
    x0, y0, x1, y1 = g.nav_bar
    draw.rectangle((x0, y0, x1, y1), fill=(20, 20, 20) if dark else (240, 240, 240))
    fg = (200, 200, 200) if dark else (80, 80, 80)
    cy, r = (y0 + y1) / 2, g.dp(7)
    for cx, shape in ((g.width * 0.25, "back"), (g.width * 0.5, "home"), (g.width * 0.75, "recent")):
        if shape == "back":
            draw.polygon([(cx + r, cy - r), (cx + r, cy + r), (cx - r, cy)], outline=fg)
        elif shape == "home":
            draw.ellipse((cx - r, cy - r, cx + r, cy + r), outline=fg, width=max(1, round(g.dp(1.5))))
        else:
            draw.rectangle(
                (cx - r * 0.8, cy - r * 0.8, cx + r * 0.8, cy + r * 0.8),
                outline=fg,
                width=max(1, round(g.dp(1.5))),
            )


def _map(draw: ImageDraw.ImageDraw, box: Box, g: Geometry, seed_text: str) -> None:
    """A street map: blocks, two roads and a park, laid out from a hash of `seed_text`."""
    x0, y0, x1, y1 = box
    draw.rectangle(box, fill=(232, 234, 237))
    rng = np.random.default_rng(zlib.crc32(seed_text.encode()))
    step = g.dp(48)
    y = y0
    while y < y1:
        x = x0
        while x < x1:
            shade = (218, 220, 224) if rng.random() < 0.8 else (200, 230, 201)
            draw.rectangle(
                (x + g.dp(4), y + g.dp(4), min(x + step - g.dp(4), x1), min(y + step - g.dp(4), y1)),
                fill=shade,
            )
            x += step
        y += step
    ry = y0 + (y1 - y0) * float(rng.uniform(0.3, 0.7))
    draw.line((x0, ry, x1, ry - g.dp(30)), fill=(255, 255, 255), width=max(1, round(g.dp(8))))
    rx = x0 + (x1 - x0) * float(rng.uniform(0.3, 0.7))
    draw.line((rx, y0, rx + g.dp(20), y1), fill=(253, 226, 147), width=max(1, round(g.dp(8))))


def _element(draw: ImageDraw.ImageDraw, e: Element, g: Geometry, dark: bool) -> None:
    x0, y0, x1, y1 = e.box
    w, h = x1 - x0, y1 - y0
    cy = (y0 + y1) / 2
    fg = (236, 236, 236) if dark else _TEXT
    sub_fg = (170, 170, 170) if dark else _SUBTEXT
    pad = g.dp(16)
    k = e.kind
    if k == "icon":
        s = min(w, h) * 0.62
        cx = (x0 + x1) / 2
        top = y0 + g.dp(6)
        draw.rounded_rectangle((cx - s / 2, top, cx + s / 2, top + s), radius=s * 0.28, fill=e.color)
        _text(draw, (cx, top + s / 2), e.label[:1], s * 0.55, (255, 255, 255), s, anchor="mm")
        _text(
            draw, (cx, top + s + g.dp(9)), e.label, g.dp(11), (255, 255, 255), w, anchor="mm"
        )  # on the wallpaper
    elif k in ("row", "toggle_row"):
        lead = e.value if k == "row" else None
        tx = x0 + pad
        if lead in ("avatar", "file", "place"):
            r = min(h * 0.32, g.dp(20))
            cx = x0 + pad + r
            if lead == "avatar":
                draw.ellipse((cx - r, cy - r, cx + r, cy + r), fill=e.color)
                _text(draw, (cx, cy), e.label[:1], r, (255, 255, 255), 2 * r, anchor="mm")
            elif lead == "file":
                draw.rounded_rectangle(
                    (cx - r * 0.75, cy - r, cx + r * 0.75, cy + r), radius=r * 0.2, fill=e.color
                )
            else:
                draw.ellipse((cx - r * 0.6, cy - r, cx + r * 0.6, cy + r * 0.2), fill=(234, 67, 53))
            tx = cx + r + g.dp(14)
        right = x1 - pad - (g.dp(48) if k == "toggle_row" else 0)
        if e.sub:
            _text(draw, (tx, cy - h * 0.16), e.label, g.dp(15), fg, right - tx)
            _text(draw, (tx, cy + h * 0.18), e.sub, g.dp(12), sub_fg, right - tx)
        else:
            _text(draw, (tx, cy), e.label, g.dp(15), fg, right - tx)
        draw.line((tx, y1 - 1, x1, y1 - 1), fill=(60, 60, 60) if dark else _DIVIDER)
        if k == "toggle_row":
            sw, sh = g.dp(36), g.dp(20)
            sx1 = x1 - pad
            on = bool(e.value)
            track = (138, 180, 248) if on else (189, 193, 198)
            draw.rounded_rectangle((sx1 - sw, cy - sh / 2, sx1, cy + sh / 2), radius=sh / 2, fill=track)
            kx = sx1 - sh / 2 if on else sx1 - sw + sh / 2
            draw.ellipse(
                (kx - sh * 0.45, cy - sh * 0.45, kx + sh * 0.45, cy + sh * 0.45),
                fill=_ACCENT if on else (250, 250, 250),
            )
    elif k in ("button", "fab", "key", "chip", "tab", "text_button"):
        if k == "fab":
            draw.rounded_rectangle(e.box, radius=min(w, h) * 0.3, fill=e.color)
            _text(draw, (x0 + w / 2, cy), e.label, g.dp(14), (255, 255, 255), w - g.dp(8), anchor="mm")
        elif k == "key":
            draw.ellipse((x0 + w * 0.06, y0 + h * 0.06, x1 - w * 0.06, y1 - h * 0.06), fill=e.color)
            _text(draw, (x0 + w / 2, cy), e.label, g.dp(22), fg, w, anchor="mm")
        elif k == "chip":
            draw.rounded_rectangle(e.box, radius=h / 2, fill=(255, 255, 255), outline=(200, 200, 200))
            _text(draw, (x0 + w / 2, cy), e.label, g.dp(12), fg, w - g.dp(8), anchor="mm")
        elif k == "tab":
            _text(draw, (x0 + w / 2, cy), e.label, g.dp(13), _ACCENT if e.value else sub_fg, w, anchor="mm")
            if e.value:
                draw.rectangle((x0 + w * 0.2, y1 - g.dp(3), x1 - w * 0.2, y1), fill=_ACCENT)
        elif k == "text_button":
            _text(draw, (x0 + w / 2, cy), e.label, g.dp(14), e.color, w, anchor="mm")
        else:
            draw.rounded_rectangle(e.box, radius=h / 2, fill=e.color)
            _text(draw, (x0 + w / 2, cy), e.label, g.dp(14), (255, 255, 255), w - g.dp(8), anchor="mm")
    elif k == "text_field":
        focused = e.sub == "focused"
        draw.rounded_rectangle(
            e.box,
            radius=h / 2,
            fill=(255, 255, 255) if not dark else (48, 48, 48),
            outline=_ACCENT if focused else (190, 190, 190),
            width=max(1, round(g.dp(1.5 if focused else 1))),
        )
        shown, col = (e.value, fg) if e.value else (e.label, sub_fg)
        _text(draw, (x0 + g.dp(16), cy), shown, g.dp(14), col, w - g.dp(32))
    elif k == "text":
        size = float(e.value or 14)
        _text(draw, (x0, cy), e.label, g.dp(size), e.color if e.sub == "accent" else fg, w)
    elif k == "title":
        draw.rectangle(e.box, fill=(32, 33, 36) if dark else (255, 255, 255))
        _text(draw, (x0 + g.dp(56 if e.sub == "back" else 16), cy), e.label, g.dp(20), fg, w - g.dp(72))
        if e.sub == "back":
            ax = x0 + g.dp(22)
            draw.line((ax, cy, ax + g.dp(14), cy), fill=fg, width=max(1, round(g.dp(2))))
            draw.line((ax, cy, ax + g.dp(6), cy - g.dp(6)), fill=fg, width=max(1, round(g.dp(2))))
            draw.line((ax, cy, ax + g.dp(6), cy + g.dp(6)), fill=fg, width=max(1, round(g.dp(2))))
    elif k == "bubble":
        mine = bool(e.value)
        draw.rounded_rectangle(e.box, radius=g.dp(14), fill=_ACCENT if mine else (232, 234, 237))
        _text(draw, (x0 + g.dp(12), cy), e.label, g.dp(14), (255, 255, 255) if mine else _TEXT, w - g.dp(20))
    elif k == "dialog":
        draw.rounded_rectangle(e.box, radius=g.dp(24), fill=(255, 255, 255))
        _text(draw, (x0 + g.dp(24), y0 + g.dp(32)), e.label, g.dp(18), _TEXT, w - g.dp(48))
        _text(draw, (x0 + g.dp(24), y0 + g.dp(64)), e.sub, g.dp(13), _SUBTEXT, w - g.dp(48))
    elif k == "map":
        _map(draw, e.box, g, e.label)
    elif k == "pin":
        r = min(w, h) / 2
        draw.ellipse((x0, y0, x1, y0 + 2 * r), fill=(234, 67, 53))
        draw.ellipse((x0 + r * 0.6, y0 + r * 0.6, x1 - r * 0.6, y0 + r * 1.4), fill=(255, 255, 255))
    elif k == "dots":
        n, cur = e.value
        r = g.dp(3)
        for i in range(n):
            cx = (x0 + x1) / 2 + (i - (n - 1) / 2) * g.dp(14)
            draw.ellipse(
                (cx - r, cy - r, cx + r, cy + r), fill=(255, 255, 255) if i == cur else (120, 120, 120)
            )
    elif k == "panel":
        draw.rectangle(e.box, fill=e.color)
    elif k == "nav":
        pass  # the nav bar keys are drawn with the bar


def _keyboard(draw: ImageDraw.ImageDraw, box: Box, g: Geometry) -> None:
    x0, y0, x1, y1 = box
    draw.rectangle(box, fill=(232, 234, 237))
    rows = ("qwertyuiop", "asdfghjkl", "zxcvbnm")
    kh = (y1 - y0 - g.dp(8)) / 4
    for r, keys in enumerate(rows):
        kw = (x1 - x0) / 10
        off = x0 + (10 - len(keys)) * kw / 2
        for i, ch in enumerate(keys):
            kx, ky = off + i * kw, y0 + g.dp(4) + r * kh
            draw.rounded_rectangle(
                (kx + g.dp(2), ky + g.dp(3), kx + kw - g.dp(2), ky + kh - g.dp(3)),
                radius=g.dp(4),
                fill=(255, 255, 255),
            )
            _text(draw, (kx + kw / 2, ky + kh / 2), ch, g.dp(14), _TEXT, kw, anchor="mm")
    ky = y0 + g.dp(4) + 3 * kh
    draw.rounded_rectangle(
        (x0 + (x1 - x0) * 0.25, ky + g.dp(3), x0 + (x1 - x0) * 0.75, ky + kh - g.dp(3)),
        radius=g.dp(4),
        fill=(255, 255, 255),
    )


def render(screen: Screen, g: Geometry, switches: dict[str, bool]) -> np.ndarray:
    """Draws `screen` with the status and navigation bars.

    Args:
      screen: the screen to draw.
      g: the pixel frame.
      switches: settings switches (the status bar shows Wi-Fi / Bluetooth / airplane; dark theme).

    Returns:
      uint8 (H, W, 3) RGB screenshot.
    """
    dark = bool(switches.get("dark_theme")) and screen.app == "Settings"
    bg = (24, 24, 24) if dark else screen.background
    img = Image.new("RGB", (g.width, g.height), bg)
    draw = ImageDraw.Draw(img)
    dialog_start = next((i for i, e in enumerate(screen.elements) if e.kind == "dialog"), None)
    layer = None  # a copy of the frame that a scrolled list is drawn on, then cut to its viewport
    for i, e in enumerate(screen.elements):
        if layer is not None and e.clip != layer[1]:
            img.paste(layer[0].crop(tuple(round(v) for v in layer[1])), tuple(round(v) for v in layer[1][:2]))
            draw, layer = ImageDraw.Draw(img), None
        if i == dialog_start:
            # scrim over everything drawn so far: the screen below a dialog is dimmed, not gone
            arr = np.asarray(img, dtype=np.uint16) * 2 // 5
            img.paste(Image.fromarray(arr.astype(np.uint8)))
            draw = ImageDraw.Draw(img)
        if e.clip is not None and layer is None:
            layer = (img.copy(), e.clip)
            draw = ImageDraw.Draw(layer[0])
        _element(draw, e if e.full_box is None else dataclasses.replace(e, box=e.full_box), g, dark)
    if layer is not None:
        img.paste(layer[0].crop(tuple(round(v) for v in layer[1])), tuple(round(v) for v in layer[1][:2]))
        draw = ImageDraw.Draw(img)
    if screen.keyboard_box is not None:
        _keyboard(draw, screen.keyboard_box, g)
    _status_bar(draw, g, switches, dark or screen.app == "home")
    _nav_bar(draw, g, dark)
    return np.asarray(img, dtype=np.uint8)
