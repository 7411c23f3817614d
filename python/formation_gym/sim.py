"""Whole runs of the paper's closed loop: ``simulate`` and its ``Trajectory``."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from formation_gym import _core
from formation_gym.scenarios import ScenarioLike, resolve

__all__ = ["Trajectory", "simulate"]

# Env steps per call into the core: small enough that Ctrl-C is honoured within a fraction of a
# second, large enough that the calls cost nothing (3,000 steps of paper_fig1_v0: 30 calls).
_CHUNK_STEPS = 256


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
        metrics: dict of run metrics (the docs' Controllers and the bench page, "Metrics").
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
        LimitError: the run would record more than ``MAX_RECORDED_VALUES`` (5e7) values,
            (t_final / dt + 1) x (4N + 5); checked before anything is allocated.
        SimulationError: the integration diverged or used up its work budget
            (``sim.max_rhs_evals`` right-hand-side evaluations per env step).
        KeyboardInterrupt: Ctrl-C, honoured between chunks of at most 256 steps.

    Example:
        >>> import formation_gym
        >>> tr = formation_gym.simulate("paper_fig1_v0")
        >>> tr.p.shape[1:]
        (3, 2)
        >>> tr.metrics["collisions"]
        []
    """
    sc = resolve(scenario, **overrides)
    if not isinstance(controller, str):
        from formation_gym.errors import OptionsError

        raise OptionsError(f"controller: must be the name of a reference controller, got {controller!r:.60}")
    sim = _core.Simulator(sc, controller)
    total = sim.total_steps
    # Always in chunks: the core runs a chunk without the GIL, and Python raises a pending
    # KeyboardInterrupt between chunks, so Ctrl-C stops a run within one chunk (a chunk's work is
    # bounded by sim.max_rhs_evals per step).
    chunk = max(1, min(_CHUNK_STEPS, total // 100))
    if progress:
        from tqdm.auto import tqdm

        with tqdm(total=total, desc=sc.name, unit="step") as bar:
            while sim.steps_done < total:
                bar.update(sim.run(chunk))
    else:
        while sim.steps_done < total:
            sim.run(chunk)
    out = sim.finish()
    return Trajectory(scenario=sc, **out)
