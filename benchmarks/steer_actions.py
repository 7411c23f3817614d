"""What a steer checkpoint does: its mean turn and scale of zeta_i, by the size of zeta_i.

    python benchmarks/steer_actions.py benchmarks/results/train/steer_cbf_seed0/checkpoint

Runs the checkpoint's deterministic policy (NumPy) on the first 50 held-out layouts (seeds
1,000,000-1,000,049) until each episode ends and prints, for |zeta_i| below 0.1, 0.1-10 and
above 10 m/s, the number of decisions, the mean turn a0 and |a0| (quarter turns) and the mean
scale 1 + a1 (0 = the term dropped, 1 = the law's).
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

import formation_gym as fg
from formation_gym.train import checkpoint
from formation_gym.train.trainer import HELDOUT_SEED


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--layouts", type=int, default=50)
    args = ap.parse_args()
    pol = checkpoint.load(args.checkpoint)
    with open(os.path.join(args.checkpoint, "config.json"), encoding="utf-8") as f:
        cfg = json.load(f)
    if cfg["env_options"].get("mode") != "steer":
        raise SystemExit(f"{args.checkpoint}: mode {cfg['env_options'].get('mode')!r}, not 'steer'")
    b = args.layouts
    env = fg.BatchEnv(cfg["family"], num_envs=b, **cfg["env_options"])
    obs, info = env.reset(seed=HELDOUT_SEED)
    n, k = env.spec["num_robots"], len(env.spec["controlled"])
    live = np.ones(b, bool)
    a0s, a1s, zs = [], [], []
    while live.any():
        a = np.clip(pol(obs.reshape(b * k, -1)).reshape(b, k, 2), -1, 1)
        zeta = np.linalg.norm(info["state"][:, 2 * n : 4 * n].reshape(b, n, 2), axis=-1)
        a0s.append(a[live, :, 0].ravel())
        a1s.append(a[live, :, 1].ravel())
        zs.append(zeta[live][:, env.spec["controlled"]].ravel())
        obs, _, term, trunc, info = env.step(a)
        live &= ~(term | trunc)  # autoreset: count each env's first episode only
    a0, a1, z = np.concatenate(a0s), np.concatenate(a1s), np.concatenate(zs)
    bands = (("|zeta| < 0.1", z < 0.1), ("0.1 <= |zeta| < 10", (z >= 0.1) & (z < 10)), ("|zeta| >= 10", z >= 10))
    for name, m in bands:
        if m.any():
            print(
                f"{name:20s} decisions {m.sum():6d}  turn a0 {a0[m].mean():+.2f} (|a0| {np.abs(a0[m]).mean():.2f})"
                f"  scale 1 + a1 {1 + a1[m].mean():.2f}"
            )


if __name__ == "__main__":
    main()
