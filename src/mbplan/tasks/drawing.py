"""Frames of mbplan's own envs, drawn with Pillow (their ``render()``).

A :class:`Canvas` maps a rectangle of the world (metres) onto an image with y up, so
each env draws its bodies in its own units.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Frame size of mbplan's envs (pixels).
WIDTH, HEIGHT = 480, 320


class Canvas:
    """A Pillow image showing the world box ``[x0, x1] x [y0, y1]`` (y up).

    Args:
        x_range: ``(x0, x1)`` of the world shown.
        y_range: ``(y0, y1)``.
        size: ``(width, height)`` in pixels.
    """

    def __init__(
        self,
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        size: tuple[int, int] = (WIDTH, HEIGHT),
    ) -> None:
        from PIL import Image, ImageDraw

        self.x0, self.x1 = x_range
        self.y0, self.y1 = y_range
        self.w, self.h = size
        self.image = Image.new("RGB", size, (250, 250, 248))
        self.draw = ImageDraw.Draw(self.image)

    def px(self, x: float, y: float) -> tuple[float, float]:
        """Pixel of the world point ``(x, y)``."""
        u = (x - self.x0) / (self.x1 - self.x0) * self.w
        v = (self.y1 - y) / (self.y1 - self.y0) * self.h
        return u, v

    def scale(self, length: float) -> float:
        """Pixels of a world length along x."""
        return length / (self.x1 - self.x0) * self.w

    def line(self, points: Sequence[tuple[float, float]], color: tuple[int, int, int], width: float) -> None:
        """A polyline through world points, ``width`` in world units."""
        self.draw.line([self.px(*p) for p in points], fill=color, width=max(1, round(self.scale(width))))

    def box(self, x: float, y: float, half_w: float, half_h: float, color: tuple[int, int, int]) -> None:
        """A filled rectangle centred at ``(x, y)``."""
        (u0, v0), (u1, v1) = self.px(x - half_w, y + half_h), self.px(x + half_w, y - half_h)
        self.draw.rectangle((u0, v0, u1, v1), fill=color)

    def disc(self, x: float, y: float, radius: float, color: tuple[int, int, int]) -> None:
        """A filled circle of world ``radius``."""
        u, v = self.px(x, y)
        r = max(1.0, self.scale(radius))
        self.draw.ellipse((u - r, v - r, u + r, v + r), fill=color)

    def ring(self, x: float, y: float, radius: float, color: tuple[int, int, int]) -> None:
        """A circle's outline of world ``radius``."""
        u, v = self.px(x, y)
        r = max(1.0, self.scale(radius))
        self.draw.ellipse((u - r, v - r, u + r, v + r), outline=color, width=2)

    def array(self) -> np.ndarray:
        """The frame ``(H, W, 3)`` uint8."""
        return np.asarray(self.image, dtype=np.uint8).copy()


INK, CART, POLE, GOAL, WALL = (40, 40, 40), (52, 101, 164), (204, 102, 0), (46, 139, 87), (120, 120, 120)
