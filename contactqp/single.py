"""Single-instance Contact QP with piqp (dense), reusing one solver setup per problem size.

Friction cones are written as non-negative combinations of their edges: contact k's force
is f_k = λ⁺(μ, 1) + λ⁻(−μ, 1) with λ ≥ 0, so piqp sees only bounds (no inequality rows).
* relaxed (eq. 8): the force rows of the balance give f̂_tool = (0, m g) − Σ f_k, leaving
  min ‖Σ f_k − u‖² + ρ Σ‖f_k‖² s.t. Σ a_k·f_k = β (moment about the tool point; u =
  (0, m g) − f_tool, a_k = (−d_kz, d_kx), d_k = p_k − p_tool, β = −(p_tool − c)_x m g):
  2K variables, 1 equality.
* strict (eq. 7): min Σ‖f_k‖² s.t. Σ J_k f_k = −(w_gravity + J_tool f_tool): 3 equalities.
When piqp does not return a solved, balanced answer (infeasible, iteration limit,
numerics) or K = 0, the exact mode-enumeration solver answers instead (same definitions,
including the least-violating answer), so callers never see a failed or NaN solve.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from . import common as C
from .common import CQPResult, Status


class PlanarCQP:
    """Reusable Contact QP solver: one piqp DenseSolver per (K, relaxed), set up on first
    use and updated in place afterwards. Not thread-safe (use one instance per thread)."""

    def __init__(self, rho: float = C.RHO, max_iter: int = C.PIQP_MAX_ITER) -> None:
        self.rho = float(rho)
        self.max_iter = int(max_iter)
        self._cache: dict[tuple[int, bool], list] = {}

    def _problem(self, k: int, relaxed: bool) -> list:
        key = (k, relaxed)
        if key not in self._cache:
            n = 2 * k
            # P = B ⊗ EᵀE with E = [[μ, −μ], [1, 1]]: B = 11ᵀ + ρI (relaxed) or I (strict);
            # EᵀE = (1 + μ²) I + (1 − μ²) [[0, 1], [1, 0]]
            blk = np.ones((k, k)) + self.rho * np.eye(k) if relaxed else np.eye(k)
            x1, x2 = np.kron(blk, np.eye(2)), np.kron(blk, [[0.0, 1.0], [1.0, 0.0]])
            P = np.zeros((n, n), order="F")
            A = np.zeros((1 if relaxed else 3, n), order="F")
            if not relaxed:
                A[1] = 1.0  # Σ fz
            # [solver, solved code, P, c, A, b, lower bounds, x1, x2, μ now in P]
            self._cache[key] = [
                None,
                0,
                P,
                np.zeros(n),
                A,
                np.zeros(len(A)),
                np.zeros(n),
                x1,
                x2,
                None,
            ]
        return self._cache[key]

    def _new_solver(self):
        import piqp

        s = piqp.DenseSolver()
        st = s.settings
        st.eps_abs, st.eps_rel = C.PIQP_EPS_ABS, C.PIQP_EPS_REL
        st.eps_duality_gap_abs, st.eps_duality_gap_rel = C.PIQP_EPS_GAP_ABS, C.PIQP_EPS_GAP_REL
        st.max_iter = self.max_iter
        return s, piqp.PIQP_SOLVED

    def solve(
        self,
        com: ArrayLike,
        mass: float,
        mu: float,
        tool_point: ArrayLike,
        tool_force: ArrayLike,
        contact_points: ArrayLike,
        *,
        gravity: float = C.GRAVITY,
        relaxed: bool = True,
    ) -> CQPResult:
        """Solve one Contact QP.

        com, tool_point (2,) m; tool_force (2,) N; contact_points (K, 2) m on the ground
        (contact frame t = x, n = z); mass kg; gravity m/s². ``relaxed=True`` is eq. 8
        (f̂_tool free), ``False`` eq. 7 (tool force fixed).
        """
        cx, cz = float(com[0]), float(com[1])
        tx, tz = float(tool_point[0]) - cx, float(tool_point[1]) - cz
        fx, fz = float(tool_force[0]), float(tool_force[1])
        pts = np.asarray(contact_points, dtype=float).reshape(-1, 2)
        k = pts.shape[0]
        mass, mu, gravity = float(mass), float(mu), float(gravity)
        mg = mass * gravity
        plist = pts.tolist()
        if relaxed:  # moments of the two cone edges about the tool point
            tx0, tz0 = tx + cx, tz + cz
            arms = [(tz0 - z, x - tx0) for x, z in plist]
        else:  # about the CoM
            arms = [(cz - z, x - cx) for x, z in plist]
        row = [v for ax, az in arms for v in (mu * ax + az, az - mu * ax)]
        total = cx + cz + tx + tz + fx + fz + mg + mu + sum(row)  # NaN/inf propagate
        if not (math.isfinite(total) and mass > 0 and mu >= 0 and 0 < k <= C.MAX_CONTACTS):
            return self._exact(com, mass, mu, tool_point, tool_force, pts, gravity, relaxed)
        prob = self._problem(k, relaxed)
        A, b, c = prob[4], prob[5], prob[3]
        if relaxed:
            A[0] = row
            cz_ = fz - mg  # c = Eᵀ(−Sᵀu), −u = (fx, fz − m g)
            c[:] = [mu * fx + cz_, cz_ - mu * fx] * k
            b[0] = -tx * mg
        else:
            A[0], A[2] = [mu, -mu] * k, row
            b[:] = (-fx, mg - fz, tz * fx - tx * fz)
        lam = self._run(prob, mu)
        if lam is None:
            return self._exact(com, mass, mu, tool_point, tool_force, pts, gravity, relaxed)
        fl = [
            v for j in range(0, 2 * k, 2) for v in (mu * (lam[j] - lam[j + 1]), lam[j] + lam[j + 1])
        ]
        sx, sz, f2, tau = sum(fl[0::2]), sum(fl[1::2]), 0.0, 0.0
        for j, (px, pz) in enumerate(plist):  # moments about the CoM, forces squared
            fxj, fzj = fl[2 * j], fl[2 * j + 1]
            tau += (px - cx) * fzj - (pz - cz) * fxj
            f2 += fxj * fxj + fzj * fzj
        hx, hz = (-sx, mg - sz) if relaxed else (fx, fz)
        res = (hx + sx, hz + sz - mg, tx * hz - tz * hx + tau)
        if math.hypot(*res) > C.FEASIBILITY_TOL:
            return self._exact(com, mass, mu, tool_point, tool_force, pts, gravity, relaxed)
        obj = (hx - fx) ** 2 + (hz - fz) ** 2 + self.rho * f2 if relaxed else f2
        out = np.array([*fl, hx, hz, *res])  # one allocation; the answer owns its memory
        return CQPResult(
            Status.OPTIMAL,
            out[: 2 * k].reshape(k, 2),
            out[2 * k : 2 * k + 2],
            obj,
            out[2 * k + 2 :],
            "piqp",
        )

    def _run(self, prob: list, mu: float) -> list[float] | None:
        """Set up (first use) or update the cached PIQP problem `prob` (P rebuilt when μ
        changed) and solve it: the cone multipliers, or None when PIQP did not converge."""
        solver, solved, P, c, A, b, xl, x1, x2, last_mu = prob
        new_mu = mu != last_mu
        if new_mu:
            np.add((1 + mu * mu) * x1, (1 - mu * mu) * x2, out=P)
            prob[9] = mu
        if solver is None:
            solver, solved = prob[:2] = self._new_solver()
            solver.setup(P, c, A, b, None, None, None, xl)
        elif new_mu:
            solver.update(P=P, c=c, A=A, b=b)
        else:
            solver.update(c=c, A=A, b=b)
        if solver.solve() != solved:
            return None
        return solver.result.x.tolist()

    def _exact(self, com, mass, mu, tool_point, tool_force, pts, gravity, relaxed) -> CQPResult:
        from .batched import solve_batch

        k = pts.shape[0]
        if k > C.MAX_CONTACTS:
            raise ValueError(f"at most {C.MAX_CONTACTS} contacts, got {k}")
        r = solve_batch(
            np.asarray(com, float)[None],
            mass,
            mu,
            np.asarray(tool_point, float)[None],
            np.asarray(tool_force, float)[None],
            pts[None],
            gravity=gravity,
            relaxed=relaxed,
            rho=self.rho,
        )
        return CQPResult(
            Status(int(r.status[0])),
            r.forces[0],
            r.tool_force_hat[0],
            float(r.objective[0]),
            r.residual[0],
            "enumeration",
        )


_DEFAULT: PlanarCQP | None = None


def solve(
    com: ArrayLike,
    mass: float,
    mu: float,
    tool_point: ArrayLike,
    tool_force: ArrayLike,
    contact_points: ArrayLike,
    *,
    gravity: float = C.GRAVITY,
    relaxed: bool = True,
    rho: float = C.RHO,
) -> CQPResult:
    """One Contact QP with a module-level ``PlanarCQP`` (see ``PlanarCQP.solve``)."""
    global _DEFAULT
    if _DEFAULT is None or _DEFAULT.rho != rho:
        _DEFAULT = PlanarCQP(rho=rho)
    return _DEFAULT.solve(
        com, mass, mu, tool_point, tool_force, contact_points, gravity=gravity, relaxed=relaxed
    )
