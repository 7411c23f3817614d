"""``dev/build_pgo`` (slow: two release builds and a 3-minute training run, about 6 minutes):
the profile-guided build installs into the Python it runs with, says so in ``__build__``, and
gives the batch outputs of the build under test bit for bit (PGO moves code, not arithmetic)."""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# Every output of three scenarios in three modes over 150 steps, episode ends included.
OUTPUTS_HASH = """
import hashlib
import numpy as np
import formation_gym as fg
import formation_gym._core as core

h = hashlib.sha256()
for src, opts in [("paper_fig1_v0", {}), ("paper_fig2_v0", {"mode": "residual"}), ("random_n4_v0", {"shield": "cbf"})]:
    env = fg.BatchEnv(src, 16, max_cycles=100, **opts)
    env.reset(seed=3)
    rng = np.random.default_rng(1)
    for _ in range(150):
        env.step(rng.uniform(-1, 1, (16, len(env.agents), 2)))
        for k in sorted(env.outputs):
            h.update(np.ascontiguousarray(env.outputs[k]).tobytes())
print(core.__build__, h.hexdigest())
"""


def outputs_hash(python: str | Path) -> list[str]:
    out = subprocess.run([str(python), "-c", OUTPUTS_HASH], capture_output=True, text=True, check=True)
    return out.stdout.split()


@pytest.mark.slow
def test_the_pgo_build_installs_and_gives_the_same_bits(tmp_path):
    build, digest = outputs_hash(sys.executable)
    # A venv that sees this Python's packages, so that only formation_gym is reinstalled in it.
    env_dir = tmp_path / "venv"
    venv.create(env_dir, system_site_packages=True, with_pip=True)
    path = {**os.environ, "PATH": f"{env_dir / 'bin'}{os.pathsep}{os.environ['PATH']}"}
    subprocess.run(["bash", "dev/build_pgo"], cwd=ROOT, env=path, check=True)
    pgo_build, pgo_digest = outputs_hash(env_dir / "bin" / "python")
    assert pgo_build == "pgo"
    assert build != "pgo", "the build under test is the one to compare with"
    assert pgo_digest == digest
