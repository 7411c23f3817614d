"""Whole runs of the paper's closed loop: ``simulate`` and its ``Trajectory``."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from formation_gym import _core
from formation_gym.scenarios import ScenarioLike, resolve

__all__ = ["Trajectory", "simulate"]


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A finished run, sampled every ``dt`` (``T = t_final / dt + 1`` samples), all float64.

    Attributes:
        scenario: the resolved scenario that was run.
        t: (T,) sample times.
        p: (T, N, 2) positions.
        zeta: (T, N, 2) avoidance states of eq. (10).
        gamma: (T, 2) integral state of eq. (6).
        formation_error: (T,) max over edges of ||(p_j - p_i) - (p*_j - p*_i)||.
        centroid_distance: (T,) ||p_cen - goal||.
        metrics: dict of run metrics (see README, "Metrics").
    """

    scenario: _core.Scenario
    t: np.ndarray
    p: np.ndarray
    zeta: np.ndarray
    gamma: np.ndarray
    formation_error: np.ndarray
    centroid_distance: np.ndarray
    metrics: dict[str, Any]

    def save(self, path: str) -> None:
        """Write the arrays to a ``.npz`` file."""
        np.savez_compressed(
            path,
            t=self.t,
            p=self.p,
            zeta=self.zeta,
            gamma=self.gamma,
            formation_error=self.formation_error,
            centroid_distance=self.centroid_distance,
        )


def simulate(
    scenario: ScenarioLike = "paper_fig1_v0",
    *,
    controller: str = "paper",
    progress: bool = False,
    **overrides: Any,
) -> Trajectory:
    """Run a scenario over its horizon with the paper's law (or a reference controller).

    Args:
        scenario: name, path, dict or ``Scenario`` (see ``load_scenario``).
        controller: ``"paper"`` (eq. (2)) or another reference controller:
            ``"paper_no_diffusion"``, ``"paper_no_integral"``, ``"nominal_cbf"``, ``"zero"``
            (see ``formation_gym.bench``).
        progress: show a progress bar.
        **overrides: top-level scenario keys to replace; nested dicts merge key by key,
            e.g. ``sim={"integrator": "dopri5"}``.

    Returns:
        The ``Trajectory``.

    Raises:
        ScenarioError: invalid scenario or override.
        SimulationError: the integration diverged.

    Example:
        >>> import formation_gym
        >>> tr = formation_gym.simulate("paper_fig1_v0")
        >>> tr.p.shape[1:]
        (3, 2)
        >>> tr.metrics["collisions"]
        []
    """
    sc = resolve(scenario, **overrides)
    sim = _core.Simulator(sc, controller)
    total = sim.total_steps
    if progress:
        from tqdm.auto import tqdm

        chunk = max(1, total // 100)
        with tqdm(total=total, desc=sc.name, unit="step") as bar:
            while sim.steps_done < total:
                bar.update(sim.run(chunk))
    out = sim.finish()
    return Trajectory(scenario=sc, **out)
