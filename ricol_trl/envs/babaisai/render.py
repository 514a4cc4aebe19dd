"""A small PNG picture of a BabaIsAI state, for docs and debugging.

One coloured cell per object (the top of each stack; a small dot in the corner marks a cell with
something underneath), rule blocks drawn as light tiles with their word: nouns in purple, ``IS`` in
black, properties in red.
"""

from __future__ import annotations

import io
from typing import Any

from PIL import Image, ImageDraw, ImageFont

from .engine import BabaIsAIGame

__all__ = ["render_png", "render_image", "COLORS"]

#: RGB colours of the object kinds and of the ball / key / door colour names.
COLORS: dict[str, tuple[int, int, int]] = {
    "background": (20, 20, 28),
    "grid": (45, 45, 55),
    "border": (90, 90, 100),
    "wall": (150, 150, 160),
    "baba": (245, 245, 245),
    "red": (220, 50, 50),
    "blue": (60, 110, 235),
    "green": (60, 190, 80),
    "rule_tile": (235, 235, 235),
    "rule_noun": (120, 40, 170),
    "rule_is": (10, 10, 10),
    "rule_property": (200, 30, 30),
    "stacked": (255, 200, 0),
}
_DEFAULT_OBJECT_COLORS = {"ball": "green", "key": "blue", "door": "red"}


def _as_game(state_or_game: Any) -> BabaIsAIGame:
    if isinstance(state_or_game, BabaIsAIGame):
        return state_or_game
    game = getattr(state_or_game, "game", None)
    if isinstance(game, BabaIsAIGame):
        return game
    return BabaIsAIGame.from_state(state_or_game)


def render_image(state_or_game: Any, cell: int = 32) -> Image.Image:
    """Draw a game, env or ``info["state"]`` snapshot as a PIL image (``cell`` pixels per cell)."""
    game = _as_game(state_or_game)
    image = Image.new("RGB", (game.width * cell, game.height * cell), COLORS["background"])
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default()
    pad = max(2, cell // 10)
    for y in range(game.height):
        for x in range(game.width):
            x0, y0, x1, y1 = x * cell, y * cell, (x + 1) * cell - 1, (y + 1) * cell - 1
            draw.rectangle((x0, y0, x1, y1), outline=COLORS["grid"])
            stack = game.stack(x, y)
            if not stack:
                continue
            top = stack[-1]
            box = (x0 + pad, y0 + pad, x1 - pad, y1 - pad)
            if top == "border":
                draw.rectangle((x0, y0, x1, y1), fill=COLORS["border"])
            elif top == "wall":
                draw.rectangle(box, fill=COLORS["wall"])
            elif top == "baba":
                draw.ellipse(box, fill=COLORS["baba"])
            elif top in ("ball", "key", "door"):
                color = COLORS[game.colors.get(top, _DEFAULT_OBJECT_COLORS[top])]
                if top == "ball":
                    draw.ellipse(box, fill=color)
                elif top == "door":
                    draw.rectangle(box, fill=color)
                else:
                    draw.polygon(
                        [((x0 + x1) / 2, y0 + pad), (x1 - pad, (y0 + y1) / 2), ((x0 + x1) / 2, y1 - pad), (x0 + pad, (y0 + y1) / 2)],
                        fill=color,
                    )
            else:  # rule block
                word = top.split(":", 1)[1]
                kind = "rule_is" if word == "is" else ("rule_property" if word in ("you", "win", "stop") else "rule_noun")
                draw.rectangle(box, fill=COLORS["rule_tile"])
                label = word.upper()
                left, top_px, right, bottom = draw.textbbox((0, 0), label, font=font)
                tx = x0 + (cell - (right - left)) / 2 - left
                ty = y0 + (cell - (bottom - top_px)) / 2 - top_px
                draw.text((tx, ty), label, fill=COLORS[kind], font=font)
            if len(stack) > 1 and top != "border":
                draw.ellipse((x1 - pad - 3, y0 + 1, x1 - 1, y0 + pad + 2), fill=COLORS["stacked"])
    return image


def render_png(state_or_game: Any, path: str | None = None, cell: int = 32) -> bytes:
    """Render a game, env or state snapshot to PNG bytes; also write them to ``path`` if given."""
    buffer = io.BytesIO()
    render_image(state_or_game, cell=cell).save(buffer, format="PNG")
    data = buffer.getvalue()
    if path is not None:
        with open(path, "wb") as handle:
            handle.write(data)
    return data
