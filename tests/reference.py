"""An independent high-accuracy solution of the paper's closed loop, for checking the core.

Written from the equations (EQUATIONS.md), not from the Rust code: NumPy right-hand side,
scipy's ``solve_ivp`` (DOP853) with terminal events on every safe-annulus boundary
||p_i - c_k|| - R_k = R_safe, restarted with the switch toggled at each event.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp


class Model:
    def __init__(self, d: dict):
        self.n = len(d["agents"])
        self.p0 = np.array([a["position"] for a in d["agents"]], float)
        self.z0 = np.array([a.get("zeta", [0, 0]) for a in d["agents"]], float)
        self.gamma0 = np.array(d.get("gamma", [0, 0]), float)
        self.off = np.array(d["formation"]["offsets"], float)
        edges = np.array(d["graph"]["edges"], int).reshape(-1, 2)
        w = np.array(d["graph"].get("weights") or [1.0] * len(edges), float)
        L = np.zeros((self.n, self.n))
        for (i, j), wij in zip(edges, w):
            L[i, j] -= wij
            L[j, i] -= wij
            L[i, i] += wij
            L[j, j] += wij
        self.L = L
        obs = d.get("obstacles", [])
        self.c = np.array([o["center"] for o in obs], float).reshape(-1, 2)
        self.R = np.array([o["radius"] for o in obs], float)
        g = d["gains"]
        self.c_f, self.c_p, self.c_i = g["c_f"], g["c_p"], g["c_i"]
        self.c_alpha, self.c_zeta = g["c_alpha"], g["c_zeta"]
        self.r_safe = d["r_safe"]
        self.goal = np.array(d.get("goal", [0, 0]), float)
        sim = d.get("sim", {})
        self.dt = sim.get("dt", 0.01)
        self.t_final = sim.get("t_final", 30.0)

    def y0(self):
        return np.concatenate([self.p0.ravel(), self.z0.ravel(), self.gamma0])

    def switch(self, p):
        """s_ik = ||p_i - c_k|| - R_k - R_safe, shape (N, m)."""
        r = p[:, None, :] - self.c[None, :, :]
        return np.linalg.norm(r, axis=2) - self.R[None, :] - self.r_safe

    def rhs(self, t, y, active):
        # Called a few hundred thousand times per solution: plain array arithmetic, no
        # np.linalg.norm / mean / concatenate (their per-call overhead was most of the time).
        n = self.n
        p = y[: 2 * n].reshape(n, 2)
        z = y[2 * n : 4 * n].reshape(n, 2)
        gamma = y[4 * n : 4 * n + 2]
        pcen = p.sum(axis=0) / n
        out = np.empty(4 * n + 2)
        u = out[: 2 * n].reshape(n, 2)
        np.matmul(self.L, self.off - p, out=u)
        u *= self.c_f  # eq. (4)
        u += -self.c_p * (pcen - self.goal) + self.c_i * gamma  # eq. (6)
        u += z  # eq. (2), (11)
        dz = out[2 * n : 4 * n].reshape(n, 2)
        np.matmul(self.L, z, out=dz)
        dz *= -self.c_zeta  # eq. (10)
        if active.any():
            r = p[:, None, :] - self.c[None, :, :]
            dist = np.sqrt((r * r).sum(axis=2))
            d = dist - self.R[None, :]
            # eq. (8): (p - p*)/||p - p*||^2 = n / d in the annulus
            w = np.where(active, self.c_alpha / (dist * np.abs(d)), 0.0)
            dz += (r * w[:, :, None]).sum(axis=1)
        out[4 * n :] = self.goal - pcen
        return out


def solve_reference(d: dict, rtol: float = 1e-12, atol: float = 1e-12, max_events: int = 20000, max_step: float = 2e-3):
    """Returns (t, p (T, N, 2), number of events) on the scenario's dt grid.

    scipy looks for events only at step ends, so a dip into an annulus shorter than a step
    would be missed: ``max_step`` bounds the steps (the dips seen here last 2 ms and more).
    """
    m = Model(d)
    n, k = m.n, len(m.R)
    steps = int(round(m.t_final / m.dt))
    t_grid = np.arange(steps + 1) * m.dt
    y = m.y0()
    active = m.switch(m.p0) <= 0.0
    t = 0.0
    out = np.empty((steps + 1, 2 * n))
    filled = 0
    events = 0

    # Threshold per pair: 0, except for the pair just toggled, whose restart point lies on its
    # boundary up to rounding; shifting its threshold 1e-14 past that point puts the restart
    # strictly inside the new mode, so that scipy sees the sign change of a short dip.
    bias = np.zeros((n, k))

    def make_event(i, kk, act):
        b = bias[i, kk]

        def ev(t, yy):
            p = yy[: 2 * n].reshape(n, 2)
            return np.linalg.norm(p[i] - m.c[kk]) - m.R[kk] - m.r_safe - b

        ev.terminal = True
        ev.direction = 1.0 if act else -1.0
        return ev

    while t < m.t_final - 1e-15:
        evs = [make_event(i, kk, active[i, kk]) for i in range(n) for kk in range(k)]
        sol = solve_ivp(
            lambda tt, yy, active=active: m.rhs(tt, yy, active),  # bound now (ruff B023)
            (t, m.t_final),
            y,
            method="DOP853",
            rtol=rtol,
            atol=atol,
            dense_output=True,
            events=evs or None,
            max_step=max_step,
        )
        if not sol.success and sol.status != 1:
            raise RuntimeError(sol.message)
        t_end = sol.t[-1]
        while filled <= steps and t_grid[filled] <= t_end + 1e-13:
            out[filled] = sol.sol(min(t_grid[filled], t_end))[: 2 * n]
            filled += 1
        if sol.status == 1:
            hit = [j for j, te in enumerate(sol.t_events) if len(te)]
            j = min(hit, key=lambda j: sol.t_events[j][0])
            t = sol.t_events[j][0]
            y = sol.y_events[j][0]
            active = active.copy()
            i, kk = j // k, j % k
            active[i, kk] = not active[i, kk]
            s_e = m.switch(y[: 2 * n].reshape(n, 2))[i, kk]
            bias[:] = 0.0
            bias[i, kk] = max(s_e, 0.0) + 1e-14 if active[i, kk] else min(s_e, 0.0) - 1e-14
            events += 1
            if events > max_events:
                raise RuntimeError(f"more than {max_events} annulus crossings (sliding mode)")
        else:
            t = t_end
    return t_grid, out.reshape(steps + 1, n, 2), events


def random_scenario(seed: int, t_final: float = 20.0) -> dict:
    """3 to 8 agents in formation heading for the origin, 1 to 4 obstacles near their path."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 9))
    k = int(rng.integers(1, 5))
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    rad = rng.uniform(1.0, 2.5, n)
    off = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    # ring plus random chords: connected
    edges = [[i, (i + 1) % n] for i in range(n)] if n > 2 else [[0, 1], [1, 2]]
    for _ in range(n // 2):
        i, j = rng.choice(n, 2, replace=False)
        if [i, j] not in edges and [j, i] not in edges:
            edges.append([int(i), int(j)])
    theta = rng.uniform(0, 2 * np.pi)
    start = 10.0 * np.array([np.cos(theta), np.sin(theta)])
    p0 = start + off - off.mean(0) + rng.normal(0, 0.3, (n, 2))
    obstacles = []
    tries = 0
    while len(obstacles) < k and tries < 1000:
        tries += 1
        s = rng.uniform(0.25, 0.75)
        c = s * start + rng.normal(0, 1.5, 2)
        r = rng.uniform(0.3, 0.8)
        if np.min(np.linalg.norm(p0 - c, axis=1)) < r + 1.0:
            continue
        if any(np.linalg.norm(c - np.array(o["center"])) < r + o["radius"] + 1.5 for o in obstacles):
            continue
        obstacles.append({"center": c.tolist(), "radius": float(r)})
    return {
        "name": f"random_{seed}",
        "agents": [{"position": q.tolist()} for q in p0],
        "formation": {"offsets": off.tolist()},
        "graph": {"edges": edges},
        "obstacles": obstacles,
        "gains": {"c_f": 10, "c_p": 1, "c_i": 0.9, "c_alpha": 400, "c_zeta": 10},
        "r_safe": 0.5,
        "sim": {"dt": 0.01, "t_final": t_final},
    }
