"""QA pictures for people: contact sheets of views, landmark overlays (PIL only)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

GREEN = (40, 200, 60)
RED = (220, 40, 40)
GREY = (120, 120, 120)
YELLOW = (250, 220, 40)
CYAN = (40, 220, 230)


def draw_points(
    image: np.ndarray,
    points: np.ndarray,
    color=YELLOW,
    radius: float = 1.5,
    highlight: np.ndarray | None = None,
    highlight_color=CYAN,
) -> np.ndarray:
    """Draw (N, 2) pixel points (u, v) as small discs; ``highlight`` (N,) bool uses a second
    colour."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8))
    draw = ImageDraw.Draw(im)
    for k, (u, v) in enumerate(np.asarray(points, dtype=np.float64)):
        if not np.isfinite([u, v]).all():
            continue
        c = highlight_color if highlight is not None and highlight[k] else color
        draw.ellipse([u - radius, v - radius, u + radius, v + radius], fill=c)
    return np.asarray(im, dtype=np.uint8)


def contact_sheet(
    images: Sequence[np.ndarray],
    labels: Sequence[str],
    borders: Sequence[tuple] | None = None,
    tile: int = 256,
    cols: int = 4,
    border: int = 4,
) -> np.ndarray:
    """Tile images (resized to ``tile`` px) into one uint8 RGB sheet with a label under each
    and an optional coloured frame per tile."""
    from PIL import Image, ImageDraw

    n = len(images)
    cols = max(1, min(cols, n))
    rows = (n + cols - 1) // cols
    label_h = 14
    cell_w, cell_h = tile + 2 * border, tile + 2 * border + label_h
    sheet = Image.new("RGB", (cols * cell_w, rows * cell_h), (16, 16, 16))
    draw = ImageDraw.Draw(sheet)
    for i, img in enumerate(images):
        r, c = divmod(i, cols)
        x, y = c * cell_w, r * cell_h
        if borders is not None and borders[i] is not None:
            draw.rectangle([x, y, x + cell_w - 1, y + tile + 2 * border - 1], fill=borders[i])
        thumb = Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).resize(
            (tile, tile), Image.BILINEAR
        )
        sheet.paste(thumb, (x + border, y + border))
        draw.text((x + border, y + tile + 2 * border), labels[i], fill=(230, 230, 230))
    return np.asarray(sheet, dtype=np.uint8)


def write_png(path, image: np.ndarray, level: int = 1) -> None:
    """``image`` as a PNG at zlib ``level`` (default 1: QA images are looked at, not
    archived; level 1 is ~4x faster than 6)."""
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(
        path, format="PNG", compress_level=level
    )


def read_png(path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"), dtype=np.uint8)


def legend(sheet: np.ndarray, entries: Sequence[tuple[tuple, str]], cols: int = 4) -> np.ndarray:
    """``sheet`` with a legend strip under it: a coloured disc and a text per entry."""
    from PIL import Image, ImageDraw

    row_h, w = 16, sheet.shape[1]
    cols = max(1, min(cols, len(entries)))
    rows = (len(entries) + cols - 1) // cols
    strip = Image.new("RGB", (w, rows * row_h + 6), (16, 16, 16))
    draw = ImageDraw.Draw(strip)
    cell = w // cols
    for i, (colour, text) in enumerate(entries):
        r, c = divmod(i, cols)
        x, y = c * cell + 6, r * row_h + 4
        draw.ellipse([x, y + 2, x + 8, y + 10], fill=colour)
        draw.text((x + 14, y), text, fill=(230, 230, 230))
    return np.concatenate([np.asarray(sheet, dtype=np.uint8), np.asarray(strip, dtype=np.uint8)], axis=0)
