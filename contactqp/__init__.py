"""contactqp — the Contact Quadratic Program of the paper (Sec. IV-B, eq. 7 and 8).

Given a block's CoM, mass, ground friction μ, the tool contact point and force, and the
ground contact points, recover the ground forces under quasi-static wrench balance and
Coulomb cones. ``PlanarCQP``/``solve`` solve one instance with piqp; ``solve_batch``
solves arrays of instances exactly (numpy, or torch on CPU/CUDA); ``solve_env_forces`` is
the relaxed one over arrays of any leading shape, as the learned pipeline calls it;
``contactqp.differentiable.solve_relaxed`` solves the relaxed QP with gradients (torch).
Importing this package imports neither torch nor cvxpy nor piqp.
"""

from .batched import BatchResult, solve_batch
from .common import (
    BATCH_FORCE_TOL,
    FEASIBILITY_TOL,
    GRAVITY,
    MAX_CONTACTS,
    RHO,
    SINGLE_FORCE_TOL,
    CQPResult,
    Status,
)
from .env_forces import solve_env_forces
from .jacobians import contact_jacobian, gravity_wrench, to_world, wrench_residual
from .labels import labels_floor
from .single import PlanarCQP, solve

__all__ = [
    "BATCH_FORCE_TOL",
    "FEASIBILITY_TOL",
    "GRAVITY",
    "MAX_CONTACTS",
    "RHO",
    "SINGLE_FORCE_TOL",
    "BatchResult",
    "CQPResult",
    "PlanarCQP",
    "Status",
    "contact_jacobian",
    "gravity_wrench",
    "labels_floor",
    "solve",
    "solve_batch",
    "solve_env_forces",
    "to_world",
    "wrench_residual",
]
