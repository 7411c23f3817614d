"""What a steer checkpoint does: its mean turn and scale of zeta_i, by the size of zeta_i.

    python benchmarks/steer_actions.py benchmarks/results/train/steer_cbf_seed0/checkpoint

Runs the checkpoint's deterministic policy (NumPy) on the first 50 held-out layouts (seeds
1,000,000-1,000,049) of its family, in the bench's env, until each episode ends (converged to
the training's success_tol, or the horizon) and prints, for |zeta_i| below 0.1, 0.1-10 and
above 10 m/s, the number of decisions, the mean turn a0 and |a0| (quarter turns) and the mean
scale 1 + a1 (0 = the term dropped, 1 = the law's).
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

import formation_gym as fg
from formation_gym import bench
from formation_gym.bench.episodes import policy_env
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
    # Each layout in the bench's own env of a policy episode (the family's, or the layout's
    # with the checkpoint's neighbour_slots), run until the episode ends.
    family = fg.load_family(cfg["family"])
    opts = {k: v for k, v in pol.env_options.items() if k not in ("mode", "shield")}
    ctrl = bench.PolicyController("steer", pol, shield=pol.env_options["shield"], mode="steer", options=opts)
    a0s, a1s, zs = [], [], []
    for seed in range(HELDOUT_SEED, HELDOUT_SEED + args.layouts):
        env = policy_env(family, seed, ctrl)
        n = len(env.controlled)
        while not (env.success or env.truncated):  # success at the training's success_tol
            a = np.clip(pol(env.observations()), -1, 1)
            zeta = np.linalg.norm(env.state()[2 * n : 4 * n].reshape(n, 2), axis=-1)
            a0s.append(a[:, 0])
            a1s.append(a[:, 1])
            zs.append(zeta)
            env.step(a)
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
