"""What a steer or saturate checkpoint does with the law's avoidance term zeta_i.

    python benchmarks/steer_actions.py benchmarks/results/train/steer_cbf_seed0/checkpoint
    python benchmarks/steer_actions.py benchmarks/results/train/dense_saturate_ppo_seed0/checkpoint

Runs the checkpoint's deterministic policy (NumPy) on the first 50 held-out layouts (seeds
1,000,000-1,000,049) of its family, in the bench's env, until each episode ends (converged to
the training's success_tol, or the horizon) and prints, per band of |zeta_i| (below 0.1, 0.1-10,
above 10 m/s), the number of robot decisions, the mean turn a0 and |a0| (quarter turns) and:
in mode steer the mean scale 1 + a1 (0 = the term dropped, 1 = the law's); in mode saturate the
mean cap factor 4^a1 (1 = the zero action's cap, zeta_limit), counting only the decisions taken
within R_safe of an obstacle (elsewhere the mode ignores the action), and their share.
"""

from __future__ import annotations

import argparse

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
    mode = pol.env_options.get("mode")
    if mode not in ("steer", "saturate"):
        raise SystemExit(f"{args.checkpoint}: mode {mode!r}, not 'steer' or 'saturate'")
    # Each layout in the bench's own env of a policy episode (the family's, or the layout's
    # with the checkpoint's neighbour_slots), run until the episode ends.
    family = fg.load_family(pol.family)
    opts = {k: v for k, v in pol.env_options.items() if k not in ("mode", "shield")}
    ctrl = bench.PolicyController(mode, pol, shield=pol.env_options["shield"], mode=mode, options=opts)
    a0s, a1s, zs, near = [], [], [], []
    for seed in range(HELDOUT_SEED, HELDOUT_SEED + args.layouts):
        env = policy_env(family, seed, ctrl)
        sc = family.sample(seed)[0].to_dict()
        centers = np.array([o["center"] for o in sc["obstacles"]])
        radii = np.array([o["radius"] for o in sc["obstacles"]])
        n = len(env.controlled)
        while not (env.success or env.truncated):  # success at the training's success_tol
            a = np.clip(pol(env.observations()), -1, 1)
            state = env.state()
            p = state[: 2 * n].reshape(n, 1, 2)
            d = np.linalg.norm(p - centers[None], axis=-1) - radii[None]
            near.append(d.min(axis=1) < sc["r_safe"])
            zs.append(np.linalg.norm(state[2 * n : 4 * n].reshape(n, 2), axis=-1))
            a0s.append(a[:, 0])
            a1s.append(a[:, 1])
            env.step(a)
    a0, a1, z, w = (np.concatenate(x) for x in (a0s, a1s, zs, near))
    if mode == "saturate":
        print(f"decisions within R_safe of an obstacle: {w.mean():.3f} of {w.size}")
    bands = (("|zeta| < 0.1", z < 0.1), ("0.1 <= |zeta| < 10", (z >= 0.1) & (z < 10)), ("|zeta| >= 10", z >= 10))
    for name, m in bands:
        if mode == "saturate":
            m = m & w
        if m.any():
            what = f"scale 1 + a1 {1 + a1[m].mean():.2f}" if mode == "steer" else f"cap x {np.mean(4.0 ** a1[m]):.2f}"
            print(
                f"{name:20s} decisions {m.sum():6d}  turn a0 {a0[m].mean():+.2f} (|a0| {np.abs(a0[m]).mean():.2f})"
                f"  {what}"
            )


if __name__ == "__main__":
    main()
