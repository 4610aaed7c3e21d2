"""Labelled contact sheets: a grid of rendered panels with a title, column headers and row labels."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["contact_sheet"]

_BACKGROUND = (24, 24, 24)
_TEXT = (235, 235, 235)
_MUTED = (170, 170, 170)
_GAP = 6  # pixels between panels


def contact_sheet(
    title: str,
    panels: Sequence[Sequence[np.ndarray]],
    column_labels: Sequence[str] = (),
    row_labels: Sequence[str] = (),
    captions: Sequence[Sequence[str]] | None = None,
    note: str = "",
) -> np.ndarray:
    """Lays out rendered images in a labelled grid.

    Args:
        title: the heading of the sheet.
        panels: rows of (H, W, 3) uint8 images, all of one size.
        column_labels: one header per column (or none).
        row_labels: one label per row, left of it (or none).
        captions: per-panel text under each image (or None).
        note: a smaller line under the title, e.g. the parameters shared by all panels.

    Returns:
        (H, W, 3) uint8 image of the sheet.
    """
    from PIL import Image, ImageDraw, ImageFont

    rows, cols = len(panels), max(len(r) for r in panels)
    ph, pw = panels[0][0].shape[:2]
    size = max(12, min(22, pw // 18))
    font = ImageFont.load_default(size=size)
    small = ImageFont.load_default(size=max(10, size - 4))
    line = size + 8
    left = _GAP + (max(_text_width(font, t) for t in row_labels) + 2 * _GAP if row_labels else 0)
    top = line + 4 + (line if note else 0) + (line if column_labels else 0)
    caption_h = line if captions else 0
    width = left + cols * (pw + _GAP)
    height = top + rows * (ph + caption_h + _GAP) + _GAP
    sheet = Image.new("RGB", (width, height), _BACKGROUND)
    draw = ImageDraw.Draw(sheet)
    draw.text((_GAP, 4), title, fill=_TEXT, font=font)
    y = line + 4
    if note:
        draw.text((_GAP, y), note, fill=_MUTED, font=small)
        y += line
    for c, label in enumerate(column_labels):
        x = left + c * (pw + _GAP) + (pw - _text_width(font, label)) // 2
        draw.text((x, y), label, fill=_TEXT, font=font)
    for r, row in enumerate(panels):
        y0 = top + r * (ph + caption_h + _GAP)
        if r < len(row_labels):
            draw.text((_GAP, y0 + (ph - size) // 2), row_labels[r], fill=_TEXT, font=font)
        for c, image in enumerate(row):
            x0 = left + c * (pw + _GAP)
            sheet.paste(Image.fromarray(np.asarray(image, dtype=np.uint8)), (x0, y0))
            if captions and r < len(captions) and c < len(captions[r]):
                text = captions[r][c]
                draw.text((x0 + (pw - _text_width(small, text)) // 2, y0 + ph + 2), text, fill=_MUTED, font=small)
    return np.asarray(sheet)


def _text_width(font, text: str) -> int:
    left, _, right, _ = font.getbbox(text)
    return int(right - left)
