"""simulate's metrics with the exact free-space steps at the resolution of RK4's substeps."""

import numpy as np
import pytest

import formation_gym as fg


@pytest.mark.parametrize("name", ["paper_fig1_v0", "paper_fig2_v0"])
def test_point_sampled_metrics_with_exact_steps_match_rk4_without_them(name):
    # Path length and clearances are taken at the accepted points: an exact step reports the
    # points of the RK4 substeps it replaces (before, one per env step: path lengths 4.4e-5 and
    # 5.1e-5, clearances 2e-4 and 1.4e-3 off on these runs). The path lengths still differ by
    # 3e-6: near the rims RK4 takes half substeps with exact steps on (more points, and more
    # accurate ones).
    on = fg.simulate(name)
    off = fg.simulate(name, sim={"exact_free_space": False})
    assert on.metrics["integrator"]["exact_steps"] > 1000
    for key, tol in (("path_length", 1e-5), ("min_clearance", 1e-8)):
        a, b = np.array(on.metrics[key]), np.array(off.metrics[key])
        assert np.abs(a - b).max() < tol, (key, a, b)
    rel = abs(on.metrics["control_effort"] - off.metrics["control_effort"]) / off.metrics["control_effort"]
    assert rel < 1e-8
