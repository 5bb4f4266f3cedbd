"""Road pieces of the synthetic world: straight :class:`Seg` and circular :class:`Arc` pieces
(global xy, metres; a half width of driveable surface and a sidewalk width each) and the arc
length along a chain of them."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Seg", "Arc"]


@dataclass
class Seg:
    """Straight road piece from ``p0`` to ``p1`` (global xy, m)."""

    p0: tuple
    p1: tuple
    hw: float  # half width of the driveable surface (m)
    sw: float  # sidewalk width on each side (m)

    @property
    def length(self) -> float:
        return float(math.hypot(self.p1[0] - self.p0[0], self.p1[1] - self.p0[1]))

    def frame(self, s):
        """Point ``[..., 2]`` and heading (rad) at arc length ``s`` (m)."""
        s = np.asarray(s, dtype=np.float64)
        d = (np.asarray(self.p1) - np.asarray(self.p0)) / self.length
        p = np.asarray(self.p0) + s[..., None] * d
        return p, np.full(s.shape, math.atan2(d[1], d[0]))

    def distance(self, pts: np.ndarray) -> np.ndarray:
        """Distance ``[N]`` of points ``[N, 2]`` to the centreline (m)."""
        a = np.asarray(self.p0)
        ab = np.asarray(self.p1) - a
        t = np.clip(((pts - a) @ ab) / (ab @ ab), 0.0, 1.0)
        return np.linalg.norm(pts - (a + t[:, None] * ab), axis=1)


@dataclass
class Arc:
    """Circular road piece: centre, radius, start angle and signed sweep (rad, + = left turn)."""

    centre: tuple
    radius: float
    a0: float
    sweep: float
    hw: float
    sw: float

    @property
    def length(self) -> float:
        return abs(self.sweep) * self.radius

    def frame(self, s):
        s = np.asarray(s, dtype=np.float64)
        sgn = 1.0 if self.sweep >= 0 else -1.0
        a = self.a0 + sgn * s / self.radius
        p = np.asarray(self.centre) + self.radius * np.stack([np.cos(a), np.sin(a)], -1)
        return p, a + sgn * math.pi / 2

    def distance(self, pts: np.ndarray) -> np.ndarray:
        rel = pts - np.asarray(self.centre)
        r = np.linalg.norm(rel, axis=1)
        ang = np.arctan2(rel[:, 1], rel[:, 0])
        lo, hi = sorted((self.a0, self.a0 + self.sweep))
        inside = np.mod(ang - lo, 2 * math.pi) <= (hi - lo)
        ends = [self.frame(0.0)[0], self.frame(self.length)[0]]
        dend = np.minimum(*[np.linalg.norm(pts - e, axis=1) for e in ends])
        return np.where(inside, np.abs(r - self.radius), dend)


def _pieces_frame(pieces, s):
    """Point and heading at arc length ``s`` along a chain of pieces (clamped to its ends)."""
    s = float(s)
    for i, pc in enumerate(pieces):
        if s <= pc.length or i == len(pieces) - 1:
            p, h = pc.frame(min(max(s, 0.0), pc.length))
            return p, float(h)
        s -= pc.length
    raise AssertionError


def _locate(pieces, s):
    """(piece, local arc length) of arc length ``s`` along a chain of pieces."""
    for i, pc in enumerate(pieces):
        if s <= pc.length or i == len(pieces) - 1:
            return pc, min(max(s, 0.0), pc.length)
        s -= pc.length
    raise AssertionError
