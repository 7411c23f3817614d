"""Fast RGB frames of an env (NumPy rasterisation, static layer cached): obstacles, annuli,
robots coloured by agent, graph edges, the desired formation's ghost at the goal, trails."""

from __future__ import annotations

import numpy as np

COLORS = np.array(
    [
        [31, 119, 180],
        [255, 127, 14],
        [44, 160, 44],
        [148, 103, 189],
        [140, 86, 75],
        [227, 119, 194],
        [127, 127, 127],
        [188, 189, 34],
        [23, 190, 207],
        [214, 39, 40],
    ],
    dtype=np.uint8,
)


class Renderer:
    """Draws frames of size (height, width, 3) uint8 for a fixed scenario."""

    def __init__(self, scenario: dict, p0: np.ndarray, width: int = 400, height: int = 400, trail: int = 200):
        self.w, self.h = width, height
        self.trail_len = trail
        self.edges = np.array(scenario["graph"]["edges"], int).reshape(-1, 2)
        off = np.array(scenario["formation"]["offsets"], float)
        goal = np.array(scenario["goal"], float)
        self.ghost = goal + off - off.mean(axis=0)
        r_safe = scenario["r_safe"]
        obs = scenario["obstacles"]
        pts = [p0, self.ghost, goal[None]]
        for o in obs:
            c = np.array(o["center"], float)
            rr = o["radius"] + r_safe
            pts.append(np.array([c - rr, c + rr]))
        corners = np.concatenate(pts)
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        span = max((hi - lo).max(), 1.0) * 1.25
        mid = (lo + hi) / 2
        self.lo = mid - span / 2
        self.scale = min(width, height) / span  # pixels per metre
        yy, xx = np.mgrid[0:height, 0:width]
        self.wx = self.lo[0] + (xx + 0.5) / self.scale
        self.wy = self.lo[1] + (height - yy - 0.5) / self.scale
        bg = np.full((height, width, 3), 255, np.uint8)
        for o in obs:
            d = np.hypot(self.wx - o["center"][0], self.wy - o["center"][1])
            bg[d <= o["radius"] + r_safe] = (198, 219, 239)
        for o in obs:
            d = np.hypot(self.wx - o["center"][0], self.wy - o["center"][1])
            bg[d <= o["radius"]] = (214, 39, 40)
        for i, j in self.edges:
            self._segment(bg, self.ghost[i], self.ghost[j], (200, 200, 200))
        for q in self.ghost:
            self._disc(bg, q, 0.12 * self._unit(), (190, 190, 190))
        self.bg = bg
        self.trail: list[np.ndarray] = []

    def _unit(self) -> float:
        return 8.0 / self.scale  # robot radius: 8 px at any zoom

    def _px(self, q):
        return (q[0] - self.lo[0]) * self.scale, self.h - (q[1] - self.lo[1]) * self.scale

    def _disc(self, img, q, r_m, color):
        cx, cy = self._px(q)
        r = max(r_m * self.scale, 1.0)
        x0, x1 = int(max(cx - r, 0)), int(min(cx + r + 1, self.w))
        y0, y1 = int(max(cy - r, 0)), int(min(cy + r + 1, self.h))
        if x0 >= x1 or y0 >= y1:
            return
        yy, xx = np.mgrid[y0:y1, x0:x1]
        m = (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 <= r * r
        img[y0:y1, x0:x1][m] = color

    def _points(self, img, pts, color):
        px = ((pts[:, 0] - self.lo[0]) * self.scale).astype(int)
        py = (self.h - (pts[:, 1] - self.lo[1]) * self.scale).astype(int)
        ok = (px >= 0) & (px < self.w) & (py >= 0) & (py < self.h)
        img[py[ok], px[ok]] = color

    def _segment(self, img, a, b, color):
        n = int(np.hypot(*(np.subtract(b, a))) * self.scale) + 2
        s = np.linspace(0.0, 1.0, n)[:, None]
        self._points(img, a + s * (np.subtract(b, a)), color)

    def reset(self):
        self.trail.clear()

    def frame(self, p: np.ndarray) -> np.ndarray:
        """A frame for positions p (N, 2); appends p to the trail."""
        self.trail.append(np.array(p, float))
        if len(self.trail) > self.trail_len:
            del self.trail[0]
        img = self.bg.copy()
        if len(self.trail) > 1:
            tr = np.stack(self.trail)  # (T, N, 2)
            for i in range(tr.shape[1]):
                self._points(img, tr[:, i], COLORS[i % len(COLORS)] // 2 + 127)
        for i, j in self.edges:
            self._segment(img, p[i], p[j], (90, 90, 90))
        for i, q in enumerate(p):
            self._disc(img, q, self._unit(), COLORS[i % len(COLORS)])
        return img
