"""The relaxed CQP as the learned pipeline calls it: ground forces at predicted (or true)
block poses for arrays of instances of any leading shape, with infeasibility flags
(`drc evaluate`, the tracking controller, the prediction figures)."""

from __future__ import annotations

import numpy as np

from .batched import solve_batch
from .common import MAX_CONTACTS, Status


def solve_env_forces(
    com: np.ndarray,
    mass: np.ndarray,
    mu: np.ndarray,
    gravity: np.ndarray,
    tool_point: np.ndarray,
    tool_force: np.ndarray,
    vertices: np.ndarray,
    contact: np.ndarray,
    rho: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Relaxed CQP for arrays of any leading shape (...): com, tool_point, tool_force
    (..., 2), vertices (..., V, 2) world, contact (..., V); returns forces (..., V, 2) N and
    whether each instance was infeasible (...)."""
    lead = com.shape[:-1]
    res = solve_batch(
        com.reshape(-1, 2),
        mass.reshape(-1),
        mu.reshape(-1),
        tool_point.reshape(-1, 2),
        tool_force.reshape(-1, 2),
        vertices.reshape(-1, MAX_CONTACTS, 2),
        contact.reshape(-1, MAX_CONTACTS),
        gravity=gravity.reshape(-1),
        relaxed=True,
        rho=rho,
    )
    forces = np.nan_to_num(np.asarray(res.forces)).reshape(*lead, MAX_CONTACTS, 2)
    infeasible = (np.asarray(res.status) != int(Status.OPTIMAL)).reshape(lead)
    return forces, infeasible
