"""Test/bench support, not part of the API: realistic random instances and two references
(CVXPY, the paper's tool, and an independent dense-KKT mode enumeration). cvxpy is
imported only inside the functions that need it.
"""

from __future__ import annotations

import itertools
from typing import Any, ClassVar

import numpy as np

from .common import GRAVITY, MAX_CONTACTS, RHO
from .jacobians import contact_jacobian, gravity_wrench, rotation


def _polygon(rng: np.random.Generator) -> np.ndarray:
    """Body-frame vertices (counter-clockwise, centroid at 0) of a Table I block."""
    kind = rng.integers(3)
    w, h = rng.uniform(0.05, 0.1), rng.uniform(0.08, 0.15)
    if kind == 0:
        v = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    elif kind == 1:
        v = np.array([[-w / 2, 0.0], [w / 2, 0.0], [rng.uniform(-0.3, 0.3) * w, h]])
    else:
        side = rng.uniform(0.05, 0.1)
        r = side / (2 * np.sin(np.pi / 5))
        a = -np.pi / 2 - np.pi / 5 + 2 * np.pi / 5 * np.arange(5)
        v = r * np.stack([np.cos(a), np.sin(a)], -1)
    return v - v.mean(0)


def random_instances(rng: np.random.Generator, n: int, ks: tuple[int, ...] = (1, 2, 3)) -> dict:
    """n realistic instances (Table I ranges), padded to MAX_CONTACTS with a mask.

    K = 1: block pivoting on one vertex; K = 2: resting on an edge; K ≥ 3: on an edge with
    K − 2 more contacts inside it. Tool force 0.5–5 N into a side face, ±30 % tangential.
    Keys: com (n,2), mass (n,), mu (n,), tool_point (n,2), tool_force (n,2),
    contact_points (n,5,2), mask (n,5), k (n,).
    """
    out = {
        "com": np.zeros((n, 2)),
        "mass": rng.uniform(0.3, 0.43, n),
        "mu": 0.2 + 0.6 * rng.beta(2, 5, n),
        "tool_point": np.zeros((n, 2)),
        "tool_force": np.zeros((n, 2)),
        "contact_points": np.zeros((n, MAX_CONTACTS, 2)),
        "mask": np.zeros((n, MAX_CONTACTS), bool),
        "k": rng.choice(ks, n),
    }
    for i in range(n):
        v = _polygon(rng)
        nv = len(v)
        e = rng.integers(nv)  # base edge v[e] -> v[e+1]
        d = v[(e + 1) % nv] - v[e]
        v = v @ rotation(-np.arctan2(d[1], d[0])).T  # base edge along +x, body above
        k = out["k"][i]
        if k == 1:  # tilt about one endpoint, less than the exterior angle there
            right = rng.integers(2)
            piv = (e + right) % nv
            nb = v[(piv + (1 if right else -1)) % nv] - v[piv]
            ext = np.pi - abs(np.arctan2(nb[1], nb[0] if right else -nb[0]))
            phi = rng.uniform(0.03, min(0.35, 0.8 * ext)) * (-1 if right else 1)
            v = (v - v[piv]) @ rotation(phi).T + v[piv]
            cps = v[[piv]]
        else:
            a, b = v[e], v[(e + 1) % nv]
            inside = [a + rng.uniform(0.2, 0.8) * (b - a) for _ in range(k - 2)]
            cps = np.array([a, b, *inside])
        shift = np.array([rng.uniform(-0.2, 0.2), -v[:, 1].min()])
        v, cps = v + shift, cps + shift
        cps[:, 1] = 0.0
        size = v.max(0) - v.min(0)
        com = v.mean(0) + rng.uniform(-0.1, 0.1, 2) * size
        # side face: an edge whose outward normal is mostly horizontal
        edges = np.roll(v, -1, 0) - v
        normals = np.stack([edges[:, 1], -edges[:, 0]], -1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        side = np.abs(normals[:, 0]) > 0.5
        if k == 1:  # pivoting: push the face away from the pivot vertex
            side &= (normals[:, 0] > 0) == (cps[0, 0] < com[0])
        side = np.flatnonzero(side)
        j = rng.choice(side) if len(side) else int(np.argmax(np.abs(normals[:, 0])))
        tp = v[j] + rng.uniform(0.2, 0.8) * edges[j]
        fn = rng.uniform(0.5, 5.0)
        t = edges[j] / np.linalg.norm(edges[j])
        f = -normals[j] * fn + t * fn * rng.uniform(-0.3, 0.3)
        out["com"][i], out["tool_point"][i], out["tool_force"][i] = com, tp, f
        perm = rng.permutation(MAX_CONTACTS)[:k]  # scatter into random padded slots
        out["contact_points"][i, perm] = cps
        out["mask"][i, perm] = True
    return out


def instance(batch: dict, i: int) -> dict:
    """Row i of a batch as single-solver keyword arguments (contact_points (K, 2))."""
    m = batch["mask"][i]
    return {
        "com": batch["com"][i],
        "mass": float(batch["mass"][i]),
        "mu": float(batch["mu"][i]),
        "tool_point": batch["tool_point"][i],
        "tool_force": batch["tool_force"][i],
        "contact_points": batch["contact_points"][i][m],
    }


def _blocks(inst: dict, gravity: float) -> tuple:
    pts = np.asarray(inst["contact_points"], float).reshape(-1, 2)
    jt = contact_jacobian(inst["tool_point"], inst["com"])
    jc = np.concatenate([contact_jacobian(p, inst["com"]) for p in pts], 1) if len(pts) else None
    wg = gravity_wrench(inst["mass"], gravity)
    return pts, jt, jc, wg


class CvxpyReference:
    """CVXPY formulations of eq. 7/8 (Clarabel, tight tolerances).

    ``solve(inst, rebuild=True)`` builds a new problem per call, as the paper's code does;
    ``rebuild=False`` reuses one Parameter problem per (K, relaxed).
    """

    SETTINGS: ClassVar[dict] = {
        "tol_gap_abs": 1e-12,
        "tol_gap_rel": 1e-12,
        "tol_feas": 1e-12,
        "tol_ktratio": 1e-10,
        "max_iter": 200,
    }

    def __init__(self, rho: float = RHO, gravity: float = GRAVITY) -> None:
        self.rho, self.gravity = rho, gravity
        self._cache: dict = {}

    def _build(self, k: int, relaxed: bool, data: dict | None) -> tuple:
        import cvxpy as cp

        def par(shape: Any, name: str) -> Any:
            return cp.Constant(data[name]) if data is not None else cp.Parameter(shape, name=name)

        f = cp.Variable((k, 2))
        jc, mu, w = par((3, 2 * k), "jc"), par((), "mu"), par(3, "w")
        cons = [cp.abs(f[:, 0]) <= mu * f[:, 1], f[:, 1] >= 0]
        bal = jc @ cp.reshape(f, (2 * k,), order="C") + w
        if relaxed:
            fh, jt, ft = cp.Variable(2), par((3, 2), "jt"), par(2, "ft")
            obj = cp.sum_squares(fh - ft) + self.rho * cp.sum_squares(f)
            cons.append(jt @ fh + bal == 0)
        else:
            fh = None
            obj = cp.sum_squares(f)
            cons.append(bal == 0)
        return cp.Problem(cp.Minimize(obj), cons), f, fh

    def solve(self, inst: dict, relaxed: bool = True, rebuild: bool = False) -> dict:
        """Returns status (cvxpy string), forces (K,2), tool_force_hat (2,), objective."""
        pts, jt, jc, wg = _blocks(inst, self.gravity)
        ft = np.asarray(inst["tool_force"], float)
        w = wg if relaxed else wg + jt @ ft
        data = {"jc": jc, "mu": float(inst["mu"]), "w": w, "jt": jt, "ft": ft}
        if rebuild:
            prob, f, fh = self._build(len(pts), relaxed, data)
        else:
            key = (len(pts), relaxed)
            if key not in self._cache:
                self._cache[key] = self._build(len(pts), relaxed, None)
            prob, f, fh = self._cache[key]
            for p in prob.parameters():
                p.value = data[p.name()]
        prob.solve(solver="CLARABEL", **self.SETTINGS)
        return {
            "status": prob.status,
            "forces": f.value,
            "tool_force_hat": fh.value if fh is not None else ft,
            "objective": prob.value,
        }

    def least_violation(self, inst: dict, relaxed: bool = True) -> float:
        """min ‖wrench residual‖ over the cones (f̂ free if relaxed): the infeasibility."""
        import cvxpy as cp

        pts, jt, jc, wg = _blocks(inst, self.gravity)
        f = cp.Variable((len(pts), 2))
        ft = np.asarray(inst["tool_force"], float)
        res = jc @ cp.reshape(f, (2 * len(pts),), order="C") + wg
        res = res + (jt @ cp.Variable(2) if relaxed else jt @ ft)
        cons = [cp.abs(f[:, 0]) <= inst["mu"] * f[:, 1], f[:, 1] >= 0]
        prob = cp.Problem(cp.Minimize(cp.norm(res)), cons)
        prob.solve(solver="CLARABEL", **self.SETTINGS)
        return float(prob.value)


def _stacked(batch: dict, relaxed: bool, rows: np.ndarray, gravity: float) -> tuple:
    """Sparse data of many instances as one block-separable problem (active contacts only)."""
    import scipy.sparse as sp

    m = batch["mask"][rows]
    pts = batch["contact_points"][rows][m]  # (nf, 2), instance-major
    inst = np.repeat(np.arange(len(rows)), m.sum(1))
    nf, n = len(pts), len(rows)
    com = batch["com"][rows]
    jc = contact_jacobian(pts, com[inst])  # (nf, 3, 2)
    r_idx = (3 * inst[:, None, None] + np.arange(3)[None, :, None]).repeat(2, 2)
    c_idx = (2 * np.arange(nf)[:, None, None] + np.arange(2)[None, None, :]).repeat(3, 1)
    e_c = sp.csr_matrix((jc.ravel(), (r_idx.ravel(), c_idx.ravel())), shape=(3 * n, 2 * nf))
    mu = batch["mu"][rows][inst]
    ar = np.arange(nf)
    g = sp.vstack(
        [
            sp.csr_matrix(
                (np.r_[np.ones(nf), -mu], (np.r_[ar, ar], np.r_[2 * ar, 2 * ar + 1])),
                shape=(nf, 2 * nf),
            ),
            sp.csr_matrix(
                (np.r_[-np.ones(nf), -mu], (np.r_[ar, ar], np.r_[2 * ar, 2 * ar + 1])),
                shape=(nf, 2 * nf),
            ),
        ]
    )
    jt = contact_jacobian(batch["tool_point"][rows], com)  # (n, 3, 2)
    r_t = (3 * np.arange(n)[:, None, None] + np.arange(3)[None, :, None]).repeat(2, 2)
    c_t = (2 * np.arange(n)[:, None, None] + np.arange(2)[None, None, :]).repeat(3, 1)
    e_t = sp.csr_matrix((jt.ravel(), (r_t.ravel(), c_t.ravel())), shape=(3 * n, 2 * n))
    ft = batch["tool_force"][rows]
    w = gravity_wrench(batch["mass"][rows], gravity)
    if not relaxed:
        w = w + np.einsum("nij,nj->ni", jt, ft)
    return e_c, e_t, g, w.ravel(), ft.ravel(), m


def cvxpy_batch(
    batch: dict,
    rows: Any,
    relaxed: bool = True,
    least_violation: bool = False,
    rho: float = RHO,
    gravity: float = GRAVITY,
) -> dict:
    """CVXPY (Clarabel) on many instances at once as one block-separable problem.

    Solves the QP (all rows must be feasible), or with ``least_violation`` the sum over
    rows of min ‖wrench residual‖ (each row's own least violation). Returns forces (n,5,2),
    tool_force_hat (n,2), objective (n,) or violation (n,), and the cvxpy status.
    """
    import cvxpy as cp

    rows = np.asarray(rows)
    e_c, e_t, g, w, ft, m = _stacked(batch, relaxed, rows, gravity)
    n, nf = len(rows), e_c.shape[1] // 2
    f = cp.Variable(2 * nf)
    fh = cp.Variable(2 * n) if relaxed else None
    res = e_c @ f + w + (e_t @ fh if relaxed else 0)
    cons = [g @ f <= 0, f[1::2] >= 0]
    if least_violation:
        prob = cp.Problem(
            cp.Minimize(cp.sum(cp.norm(cp.reshape(res, (n, 3), order="C"), axis=1))), cons
        )
    else:
        obj = (
            cp.sum_squares(f) if not relaxed else cp.sum_squares(fh - ft) + rho * cp.sum_squares(f)
        )
        prob = cp.Problem(cp.Minimize(obj), [*cons, res == 0])
    prob.solve(solver="CLARABEL", **CvxpyReference.SETTINGS)
    forces = np.zeros((n, MAX_CONTACTS, 2))
    if f.value is not None:
        forces[m] = f.value.reshape(nf, 2)
    out = {"status": prob.status, "forces": forces}
    fhat = fh.value.reshape(n, 2) if relaxed and fh.value is not None else ft.reshape(n, 2)
    out["tool_force_hat"] = fhat
    if f.value is not None:
        r = (e_c @ f.value + w + (e_t @ fh.value if relaxed else 0)).reshape(n, 3)
        out["violation"] = np.linalg.norm(r, axis=1)
        f2 = (forces**2).sum((1, 2))
        out["objective"] = ((fhat - ft.reshape(n, 2)) ** 2).sum(1) + rho * f2 if relaxed else f2
    return out


def kkt_reference(inst: dict, relaxed: bool = True, rho: float = RHO, gravity: float = GRAVITY):
    """Independent exact solver: dense KKT system per contact mode, full KKT check.

    Returns (forces (K,2), tool_force_hat (2,), objective) or None if no mode passes
    (infeasible). Slow (Python loop over 4^K modes); for tests and benches only.
    """
    pts, jt, jc, wg = _blocks(inst, gravity)
    k, mu = len(pts), float(inst["mu"])
    ft = np.asarray(inst["tool_force"], float)
    n0 = 2 if relaxed else 0
    n = n0 + 2 * k
    hess = np.eye(n) * (rho if relaxed else 1.0)
    grad = np.zeros(n)
    if relaxed:
        hess[:2, :2] = np.eye(2)
        grad[:2] = -ft
        eq = np.concatenate([jt, jc], 1) if k else jt
        rhs = -wg
    else:
        eq, rhs = jc, -(wg + jt @ ft)
    ineq = np.zeros((3 * k, n))  # fx − μfz ≤ 0, −fx − μfz ≤ 0, −fz ≤ 0
    for j in range(k):
        ineq[3 * j, n0 + 2 * j : n0 + 2 * j + 2] = (1, -mu)
        ineq[3 * j + 1, n0 + 2 * j : n0 + 2 * j + 2] = (-1, -mu)
        ineq[3 * j + 2, n0 + 2 * j + 1] = -1
    active_rows = {0: [], 1: [0], 2: [1], 3: [0, 1]}
    scale = 1.0 + float(inst["mass"]) * gravity + np.linalg.norm(ft)
    for mode in itertools.product(range(4), repeat=k):
        act = [3 * j + r for j, t in enumerate(mode) for r in active_rows[t]]
        ga = ineq[act]
        m_eq, m_in = len(eq), len(act)
        kkt = np.zeros((n + m_eq + m_in,) * 2)
        kkt[:n, :n] = hess
        kkt[:n, n : n + m_eq] = eq.T
        kkt[n : n + m_eq, :n] = eq
        kkt[:n, n + m_eq :] = ga.T
        kkt[n + m_eq :, :n] = ga
        b = np.concatenate([-grad, rhs, np.zeros(m_in)])
        sol = np.linalg.lstsq(kkt, b, rcond=None)[0]
        sol = sol + np.linalg.lstsq(kkt, b - kkt @ sol, rcond=None)[0]  # refinement
        v, z = sol[:n], sol[n + m_eq :]
        if np.abs(kkt @ sol - b).max() > 1e-11 * scale:
            continue
        if (ineq @ v).max(initial=-1.0) > 1e-11 * scale or (z < -1e-11 * scale).any():
            continue
        f = v[n0:].reshape(k, 2)
        fh = v[:2] if relaxed else ft
        obj = float(v @ hess @ v + 2 * grad @ v + (ft @ ft if relaxed else 0.0))
        return f, fh, obj
    return None
