r"""Writes a self-contained, browsable HTML page of a trajectory dataset (GUI and embodied alike).

    python experiments/show_dataset.py DIR --out=PAGE.html [--max_episodes=20] [--thumb=320]

Each step shows its observation as an embedded (base64 PNG) thumbnail with the visual target drawn (the
point as a red circle, a scroll as a red finger arrow from start to end point, or a content-direction arrow
from the centre when only a direction is known; the target box in green; the target mask outline in
yellow), its depth map when it has one, and the thought and the action JSON. The page opens with the
dataset's counts per domain, source and action type. Expect a few hundred KB per episode.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from collections.abc import Iterator
from itertools import islice

import numpy as np
from absl import app, flags
from PIL import Image, ImageDraw

from navimaster_jax.actions import ActionType, Direction
from navimaster_jax.data.dataset import DatasetReader, summary
from navimaster_jax.data.trajectory import Step, Trajectory

_OUT = flags.DEFINE_string("out", "dataset.html", "Output HTML file.")
_MAX_EPISODES = flags.DEFINE_integer("max_episodes", 20, "Episodes to show (from the start of the index).")
_THUMB = flags.DEFINE_integer("thumb", 320, "Longest thumbnail side in pixels.")
_ON_ERROR = flags.DEFINE_enum("on_error", "raise", ["raise", "skip"], "Corrupt records: raise or skip.")

_DIR_VEC = {Direction.UP: (0, -1), Direction.DOWN: (0, 1), Direction.LEFT: (-1, 0), Direction.RIGHT: (1, 0)}


def _arrow(draw: ImageDraw.ImageDraw, start, end, color: str, width: int) -> None:
    draw.line([start, end], fill=color, width=width)
    ang = math.atan2(end[1] - start[1], end[0] - start[0])
    head = 4 * width + 6
    for da in (2.6, -2.6):
        draw.line(
            [end, (end[0] + head * math.cos(ang + da), end[1] + head * math.sin(ang + da))],
            fill=color,
            width=width,
        )


def _mask_outline(mask: np.ndarray) -> np.ndarray:
    """Boundary pixels of a bool mask (inside pixels with an outside 4-neighbour)."""
    m = np.pad(mask.astype(bool), 1)
    inner = m[1:-1, 1:-1] & m[:-2, 1:-1] & m[2:, 1:-1] & m[1:-1, :-2] & m[1:-1, 2:]
    return mask.astype(bool) & ~inner


def draw_step(step: Step) -> Image.Image:
    """The step's observation with its visual target drawn, at full resolution.

    Args:
      step: the step.
    Returns:
      An RGB PIL image.
    """
    img = np.array(step.image, dtype=np.uint8)  # copy: the step's array stays untouched
    if step.target_mask is not None:
        img[_mask_outline(step.target_mask)] = (255, 220, 0)
    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    w, h = im.size
    lw = max(2, round(max(w, h) / 200))
    if step.target_box is not None:
        draw.rectangle(list(step.target_box), outline=(0, 200, 0), width=lw)
    a = step.action
    if a.type == ActionType.SCROLL and a.point is not None and a.end_point is not None:
        _arrow(draw, a.point, a.end_point, "red", lw)  # the finger motion
    elif a.type == ActionType.SCROLL and a.direction in _DIR_VEC:
        # Only a content direction is known: arrow from the centre towards the content it reveals (the
        # finger moves the opposite way).
        dx, dy = _DIR_VEC[Direction(a.direction)]
        c, r = (w / 2, h / 2), min(w, h) / 4
        _arrow(draw, c, (c[0] + dx * r, c[1] + dy * r), "orange", lw)
    elif a.point is not None:
        x, y = a.point
        r = 3 * lw + 4
        draw.ellipse([x - r, y - r, x + r, y + r], outline="red", width=lw)
        draw.line([(x - 2 * r, y), (x + 2 * r, y)], fill="red", width=max(1, lw // 2))
        draw.line([(x, y - 2 * r), (x, y + 2 * r)], fill="red", width=max(1, lw // 2))
    return im


def _png_b64(im: Image.Image, thumb: int) -> str:
    im = im.copy()
    im.thumbnail((thumb, thumb))
    buf = io.BytesIO()
    im.save(buf, format="PNG", optimize=True)
    return base64.b64encode(buf.getvalue()).decode()


def _depth_image(depth: np.ndarray) -> Image.Image:
    d = np.nan_to_num(np.asarray(depth, np.float32))
    span = float(d.max() - d.min()) or 1.0
    return Image.fromarray(((d - d.min()) / span * 255).astype(np.uint8))


def _count_table(title: str, counts: dict[str, int]) -> str:
    rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{v}</td></tr>" for k, v in sorted(counts.items()))
    return f"<table><tr><th>{html.escape(title)}</th><th>steps</th></tr>{rows}</table>"


def _episode_html(t: Trajectory, thumb: int) -> str:
    head = (
        f"<h2>{html.escape(t.source)} / {html.escape(t.episode_id)} "
        f"<small>({t.domain.name.lower()}, {len(t)} steps)</small></h2>"
        f"<p class=instr>{html.escape(t.instruction)}</p>"
        f"<p class=meta>{html.escape(json.dumps(t.meta, ensure_ascii=False))}</p>"
    )
    cells = []
    for i, s in enumerate(t.steps):
        depth = ""
        if s.depth is not None:
            depth = (
                f'<img alt="depth" src="data:image/png;base64,{_png_b64(_depth_image(s.depth), thumb // 2)}">'
            )
        act = html.escape(json.dumps(s.action.to_dict(), ensure_ascii=False))
        cells.append(
            f"<div class=step><div class=idx>step {i} · {s.image_size[0]}×{s.image_size[1]}</div>"
            f'<img alt="step {i}" src="data:image/png;base64,{_png_b64(draw_step(s), thumb)}">{depth}'
            f"<div class=act>{act}</div><div class=thought>{html.escape(s.thought) or '<i>(no thought)</i>'}</div>"
            f"</div>"
        )
    return f"<section>{head}<div class=steps>{''.join(cells)}</div></section>"


_CSS = (
    "body{font-family:sans-serif;margin:1em}table{border-collapse:collapse;display:inline-table;margin:0 1em 1em 0}"
    "td,th{border:1px solid #ccc;padding:2px 6px}.steps{display:flex;flex-wrap:wrap;gap:10px}"
    ".step{width:min-content;border:1px solid #ddd;padding:4px}.act{font-family:monospace;font-size:12px;"
    "word-break:break-all}.thought{font-size:12px;color:#333}.idx{font-size:11px;color:#777}"
    ".instr{font-weight:bold}.meta{font-size:11px;color:#777}section{border-top:2px solid #999;margin-top:1em}"
)


def render_page(root: str, *, max_episodes: int = 20, thumb: int = 320, on_error: str = "raise") -> str:
    """The whole HTML page for a dataset directory.

    Args:
      root: dataset directory (see navimaster_jax/data/dataset.py).
      max_episodes: how many trajectories to render.
      thumb: longest thumbnail side.
      on_error: "raise" or "skip" corrupt records (skips are listed on the page).
    Returns:
      The HTML text.
    """
    summ = summary(root, on_error=on_error)
    reader = DatasetReader(root, on_error=on_error)
    episodes: Iterator[Trajectory] = islice(iter(reader), max_episodes)
    body = "".join(_episode_html(t, thumb) for t in episodes)
    tables = _count_table("domain", summ.by_domain) + _count_table("source", summ.by_source)
    tables += "".join(_count_table(f"{d} action", c) for d, c in summ.by_action.items())
    skipped = ""
    if reader.skipped or summ.skipped:
        items = "".join(
            f"<li>line {s.line}: {html.escape(s.reason)}</li>" for s in reader.skipped or summ.skipped
        )
        skipped = f"<h3>skipped records</h3><ul>{items}</ul>"
    return (
        f"<!doctype html><html><head><meta charset=utf-8><title>{html.escape(str(root))}</title>"
        f"<style>{_CSS}</style></head><body><h1>{html.escape(str(root))}</h1>"
        f"<p>{summ.trajectories} trajectories, {summ.steps} steps; showing {min(max_episodes, summ.trajectories)}.</p>"
        f"{tables}{skipped}{body}</body></html>"
    )


def main(argv: list[str]) -> None:
    if len(argv) != 2:
        raise app.UsageError("usage: show_dataset.py DIR --out=PAGE.html")
    page = render_page(
        argv[1], max_episodes=_MAX_EPISODES.value, thumb=_THUMB.value, on_error=_ON_ERROR.value
    )
    with open(_OUT.value, "w", encoding="utf-8") as f:
        f.write(page)
    print(f"wrote {_OUT.value} ({len(page) / 1e6:.2f} MB)")


if __name__ == "__main__":
    app.run(main)
