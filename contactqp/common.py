"""Shared constants, statuses and the result type of the Contact QP.

Tolerances are absolute, in SI units (N for forces, N·m for moments); realistic
instances carry forces of 0.1–10 N, so they are also close to relative ones.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

#: Weight of the contact-force regulariser in the relaxed QP (paper eq. 8).
RHO = 1e-3
#: Standard gravity, m/s².
GRAVITY = 9.81
#: Most ground contacts per instance (polygon vertices, V ≤ 5); batched arrays pad to it.
MAX_CONTACTS = 5

#: An answer whose wrench-balance residual norm ‖(fx, fz, τ)‖ exceeds this is reported
#: INFEASIBLE (least-violating). Well above float64 round-off (~1e-14) and above piqp's
#: tight primal tolerance, far below any physically meaningful imbalance.
FEASIBILITY_TOL = 1e-8

#: piqp tolerances. The problem is weakly determined (internal squeeze forces cost only
#: ρ = 1e-3), so a 1e-8 duality gap leaves force errors near 1e-4–1e-3 N while the
#: objective is right to 1e-6. eps_abs/eps_rel alone are not enough: the duality-gap
#: tolerances must be tightened too. Measured on 3000 realistic instances: 1e-12 → max
#: force error 4e-7 N, 1e-13 → 1.2e-8 N (8.2 iterations instead of 7.7, same time).
PIQP_EPS_ABS = 1e-13
PIQP_EPS_REL = 1e-13
PIQP_EPS_GAP_ABS = 1e-13
PIQP_EPS_GAP_REL = 1e-13
PIQP_MAX_ITER = 200

#: Guaranteed agreement (max abs force error, N) of the piqp solver with the exact answer.
SINGLE_FORCE_TOL = 1e-6
#: Guaranteed agreement (max abs force error, N) of the batched solver with an exact
#: (extended-precision or KKT-certified) reference; float64 round-off is ~1e-12 N.
BATCH_FORCE_TOL = 1e-8


class Status(enum.IntEnum):
    """Outcome of one solve; batched solvers return these as int8 codes."""

    OPTIMAL = 0  #: solved; residual ≤ FEASIBILITY_TOL
    INFEASIBLE = 1  #: no exact balance exists; the least-violating answer is returned
    NUMERICAL = 2  #: solver trouble (should not happen); best answer found, residual set
    INVALID_INPUT = 3  #: non-finite input, mass ≤ 0 or μ < 0; outputs are NaN

    def __str__(self) -> str:
        return self.name.lower()


@dataclass(slots=True)
class CQPResult:
    """Result of one Contact QP solve (SI units, world frame).

    contact_forces: (K, 2) ground force (fx tangential, fz normal) at each contact point.
    tool_force_hat: (2,) tool force used for balance (= the given one in the strict QP).
    objective: ‖f_tool − f̂_tool‖² + ρ Σ‖f_k‖² (relaxed) or Σ‖f_k‖² (strict).
    residual: (3,) wrench balance residual (fx, fz, τ about the CoM) of this answer.
    solver: "piqp" or "enumeration" (exact fallback, used for infeasible/degenerate cases).
    """

    status: Status
    contact_forces: np.ndarray
    tool_force_hat: np.ndarray
    objective: float
    residual: np.ndarray
    solver: str

    @property
    def ok(self) -> bool:
        return self.status == Status.OPTIMAL
