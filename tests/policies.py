"""Policies named on the command line in tests (`py:policies:still`)."""

import numpy as np


def still(obs: np.ndarray) -> np.ndarray:
    """Zero action for every agent."""
    return np.zeros((obs.shape[0], 2))
