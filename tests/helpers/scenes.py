"""Colour-tape scenes: a towel on paperboard with square tapes at its corners, and their exact centroids."""

from __future__ import annotations

import numpy as np

from data.files.labels import COLORS

PAPERBOARD = (176, 158, 122)  # low-saturation brown, like the report's background
TOWEL = (205, 203, 198)
TAPE_RGB = {"red": (215, 30, 35), "green": (40, 165, 70), "yellow": (235, 215, 40), "blue": (35, 70, 200)}


def draw_scene(shape: tuple[int, int] = (304, 496), tapes: dict[str, tuple[int, int, int]] | None = None,
               towel: tuple[int, int, int, int] | None = (60, 80, 180, 300),
               occluders: list[tuple[int, int, int, int]] = (),
               shade: dict[str, float] | None = None,
               table: tuple[int, int, int] = PAPERBOARD) -> tuple[np.ndarray, np.ndarray]:
    """RGB scene with square tapes ``{colour: (row, col, side)}``; returns it and the exact visible centroids.

    ``occluders`` are towel-coloured rectangles (r0, c0, r1, c1) drawn over the tape.
    """
    img = np.empty((*shape, 3), np.uint8)
    img[:] = table
    if towel is not None:
        r0, c0, r1, c1 = towel
        img[r0:r1, c0:c1] = TOWEL
    labels = np.full((4, 2), np.nan)
    ids = np.zeros(shape, np.int8)
    for i, name in enumerate(COLORS):
        if tapes and name in tapes:
            r, c, s = tapes[name]
            colour = np.array(TAPE_RGB[name], float) * (shade or {}).get(name, 1.0)
            img[r:r + s, c:c + s] = np.clip(colour, 0, 255).astype(np.uint8)
            ids[r:r + s, c:c + s] = i + 1
    for r0, c0, r1, c1 in occluders:
        img[r0:r1, c0:c1] = TOWEL
        ids[r0:r1, c0:c1] = 0
    for i in range(4):
        rr, cc = np.nonzero(ids == i + 1)
        if rr.size:
            labels[i] = (rr.mean(), cc.mean())
    return img, labels
