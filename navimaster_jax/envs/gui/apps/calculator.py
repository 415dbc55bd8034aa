"""Calculator: a display and a 4x5 keypad; "=" evaluates with the usual precedence.

Keys use ASCII ("x" multiplies, "/" divides) because the bundled font has no math glyphs.
"""

from __future__ import annotations

from navimaster_jax.envs.gui.layout import Element, Route, Screen

KEYS = (
    ("C", "%", "DEL", "/"),
    ("7", "8", "9", "x"),
    ("4", "5", "6", "-"),
    ("1", "2", "3", "+"),
    ("0", ".", "00", "="),
)
OPS = "+-x/"


def evaluate_expression(expr: str) -> str:
    """Evaluates `expr` (numbers and + - x /, left to right within a precedence level).

    Args:
      expr: the display text.

    Returns:
      The result as the display shows it ("19", "2.5"), or "Error".
    """
    tokens: list[str] = []
    num = ""
    for ch in expr:
        if ch.isdigit() or ch == ".":
            num += ch
        elif ch in OPS and num:
            tokens += [num, ch]
            num = ""
        else:
            return "Error"
    if not num:
        return "Error"
    tokens.append(num)
    try:
        vals = [float(tokens[0])]
        ops: list[str] = []
        for op, t in zip(tokens[1::2], tokens[2::2]):
            v = float(t)
            if op in "x/":
                vals[-1] = vals[-1] * v if op == "x" else vals[-1] / v
            else:
                ops.append(op)
                vals.append(v)
        total = vals[0]
        for op, v in zip(ops, vals[1:]):
            total = total + v if op == "+" else total - v
    except (ValueError, ZeroDivisionError):
        return "Error"
    if total == int(total) and abs(total) < 1e15:
        return str(int(total))
    return f"{total:.10g}"


def press(key: str):
    def effect(s) -> None:
        w = s.world
        if key == "C":
            w.calc_expr, w.calc_done = "", False
        elif key == "DEL":
            w.calc_expr, w.calc_done = w.calc_expr[:-1], False
        elif key == "=":
            if w.calc_expr:
                w.calc_expr, w.calc_done = evaluate_expression(w.calc_expr), True
        else:
            # typing a digit right after a result starts a new number; an operator continues from it
            start = "" if (w.calc_done and key not in OPS) or w.calc_expr == "Error" else w.calc_expr
            w.calc_expr, w.calc_done = start + key, False

    return effect


def build(sim, route: Route) -> Screen:
    """The calculator (one page)."""
    g = sim.geometry
    w = sim.world
    top = g.content_top
    pad_top = top + (g.content_bottom - top) * 0.38
    els = [Element("panel:display", "panel", (0.0, top, float(g.width), pad_top), color=(241, 243, 244))]
    els.append(
        Element(
            "text:display",
            "text",
            (g.dp(16), pad_top - g.dp(72), g.width - g.dp(16), pad_top - g.dp(16)),
            label=w.calc_expr or "0",
            value=36,
        )
    )
    kw = g.width / 4
    kh = (g.content_bottom - pad_top) / len(KEYS)
    for r, row in enumerate(KEYS):
        for c, key in enumerate(row):
            box = (c * kw, pad_top + r * kh, (c + 1) * kw, pad_top + (r + 1) * kh)
            color = (
                (26, 115, 232)
                if key == "="
                else (211, 227, 253)
                if key in OPS or key in ("C", "%", "DEL")
                else (232, 234, 237)
            )
            els.append(Element(f"key:{key}", "key", box, label=key, color=color, on_click=press(key)))
    return Screen(route.screen_id, "Calculator", "Calculator", els)
