"""Contact QP: single (piqp) and batched (mode enumeration) against CVXPY and an
independent dense-KKT reference on realistic random instances (Table I ranges)."""

from __future__ import annotations

import subprocess
import sys
import warnings
from typing import Any

import numpy as np
import pytest

import contactqp as cq
from contactqp import _reference as ref

#: CVXPY (Clarabel, tolerances 1e-12) solved one instance at a time is accurate to ~2e-7 N.
CVXPY_FORCE_TOL = cq.SINGLE_FORCE_TOL
#: Stacked into one block-separable problem its per-instance forces degrade (the weakly
#: determined squeeze directions cost only ρ), but the objective stays accurate.
CVXPY_STACKED_OBJ_TOL = 1e-7
N_MANY = 3000

ARGS = ("com", "mass", "mu", "tool_point", "tool_force", "contact_points", "mask")


def batch_args(b: dict) -> tuple:
    return tuple(b[k] for k in ARGS)


@pytest.fixture(scope="module")
def many() -> dict:
    return ref.random_instances(np.random.default_rng(20240601), N_MANY)


@pytest.fixture(scope="module")
def solved(many: dict) -> dict:
    return {rel: cq.solve_batch(*batch_args(many), relaxed=rel) for rel in (True, False)}


def test_import_is_light() -> None:
    code = "import contactqp, sys; print(sorted({'torch', 'cvxpy', 'piqp'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_jacobians_and_residual() -> None:
    rng = np.random.default_rng(0)
    p, c, f = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2)
    w = cq.contact_jacobian(p, c) @ f
    r = p - c
    np.testing.assert_allclose(w, [f[0], f[1], r[0] * f[1] - r[1] * f[0]])
    a = 0.3  # rotated contact frame: (t, n) components map to the same world force
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    np.testing.assert_allclose(
        cq.contact_jacobian(p, c, a) @ f, cq.contact_jacobian(p, c) @ (rot @ f)
    )
    np.testing.assert_allclose(cq.gravity_wrench(0.4), [0, -0.4 * 9.81, 0])
    np.testing.assert_allclose(cq.to_world([1.0, 2.0, np.pi / 2], [[1.0, 0.0]]), [[1.0, 3.0]])


@pytest.mark.parametrize("relaxed", [True, False])
def test_batched_exact_vs_kkt_reference(many: dict, solved: dict, relaxed: bool) -> None:
    r = solved[relaxed]
    for i in range(150):
        inst = ref.instance(many, i)
        out = ref.kkt_reference(inst, relaxed=relaxed)
        if out is None:  # no KKT point: must be flagged
            assert r.status[i] == cq.Status.INFEASIBLE
            continue
        f, fh, obj = out
        assert r.status[i] == cq.Status.OPTIMAL
        m = many["mask"][i]
        assert np.abs(r.forces[i][m] - f).max() <= cq.BATCH_FORCE_TOL
        assert np.abs(r.tool_force_hat[i] - fh).max() <= cq.BATCH_FORCE_TOL
        assert abs(r.objective[i] - obj) <= 1e-10 * (1 + obj)


def test_relaxed_vs_cvxpy_per_instance(many: dict, solved: dict) -> None:
    r, cvx = solved[True], ref.CvxpyReference()
    rows = [i for i in range(250) if r.status[i] == cq.Status.OPTIMAL][:200]
    assert len(rows) >= 150
    for i in rows:
        s = cvx.solve(ref.instance(many, i))
        assert s["status"] == "optimal"
        assert np.abs(s["forces"] - r.forces[i][many["mask"][i]]).max() <= CVXPY_FORCE_TOL
        assert np.abs(s["tool_force_hat"] - r.tool_force_hat[i]).max() <= CVXPY_FORCE_TOL
        assert abs(s["objective"] - r.objective[i]) <= 1e-8 * (1 + r.objective[i])


@pytest.mark.parametrize("relaxed", [True, False])
def test_many_vs_cvxpy_stacked(many: dict, solved: dict, relaxed: bool) -> None:
    """Thousands of instances: CVXPY solves every row we call feasible (one stacked QP) to
    the same objective, and finds every row we flag infeasible violating by our residual."""
    r = solved[relaxed]
    feas = np.flatnonzero(r.status == cq.Status.OPTIMAL)
    infeas = np.flatnonzero(r.status == cq.Status.INFEASIBLE)
    assert len(feas) + len(infeas) == N_MANY
    if relaxed:  # mostly feasible; infeasible ones are K = 1 pivots
        assert 0 < len(infeas) < 0.02 * N_MANY and set(many["k"][infeas]) == {1}
    else:  # strict: K = 1 is generically infeasible (3 equations, 2 unknowns)
        assert set(many["k"][feas]) <= {2, 3}
    s = ref.cvxpy_batch(many, feas, relaxed)
    assert s["status"] == "optimal" and s["violation"].max() < 1e-9
    rel = np.abs(s["objective"] - r.objective[feas]) / (1 + r.objective[feas])
    assert rel.max() <= CVXPY_STACKED_OBJ_TOL
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lv = ref.cvxpy_batch(many, infeas, relaxed, least_violation=True)
    ours = np.linalg.norm(r.residual[infeas], axis=1)
    assert (ours > cq.FEASIBILITY_TOL).all()
    np.testing.assert_allclose(ours, lv["violation"], rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("relaxed", [True, False])
def test_least_violating_answer_is_admissible(many: dict, solved: dict, relaxed: bool) -> None:
    r = solved[relaxed]
    f, mu = r.forces, many["mu"][:, None]
    assert np.isfinite(f).all() and np.isfinite(r.residual).all()
    assert (f[..., 1] >= -1e-9).all() and (np.abs(f[..., 0]) <= mu * f[..., 1] + 1e-9).all()
    assert (f[~many["mask"]] == 0).all()
    res = cq.wrench_residual(
        many["com"], many["mass"], many["tool_point"], r.tool_force_hat, many["contact_points"], f
    )
    np.testing.assert_allclose(res, r.residual, atol=1e-12)
    if not relaxed:
        np.testing.assert_array_equal(r.tool_force_hat, many["tool_force"])


def test_single_piqp_matches_batched(many: dict, solved: dict) -> None:
    solver = cq.PlanarCQP()
    kept = []  # answers must not alias piqp's workspace (checked after later solves)
    for relaxed, n in ((True, N_MANY), (False, 200)):
        r = solved[relaxed]
        for i in range(n):
            o = solver.solve(**ref.instance(many, i), relaxed=relaxed)
            if i < 20:
                kept.append((o, o.contact_forces.copy(), o.tool_force_hat.copy()))
            assert o.status == r.status[i], i
            m = many["mask"][i]
            assert np.abs(o.contact_forces - r.forces[i][m]).max() <= cq.SINGLE_FORCE_TOL
            assert np.abs(o.tool_force_hat - r.tool_force_hat[i]).max() <= cq.SINGLE_FORCE_TOL
            assert abs(o.objective - r.objective[i]) <= 1e-8 * (1 + r.objective[i])
            if o.status == cq.Status.OPTIMAL:
                assert np.linalg.norm(o.residual) <= cq.FEASIBILITY_TOL
            else:
                assert o.solver == "enumeration"
                np.testing.assert_allclose(o.residual, r.residual[i], atol=1e-9)
    assert set(solver._cache) >= {(1, True), (2, True), (3, True), (2, False)}
    for o, f, fh in kept:
        np.testing.assert_array_equal(o.contact_forces, f)
        np.testing.assert_array_equal(o.tool_force_hat, fh)


def test_torch_matches_numpy(many: dict, solved: dict) -> None:
    torch = pytest.importorskip("torch")
    for relaxed, n in ((True, N_MANY), (False, 60)):
        rt = cq.solve_batch(*[torch.as_tensor(a[:n]) for a in batch_args(many)], relaxed=relaxed)
        rn = solved[relaxed]
        assert isinstance(rt.forces, torch.Tensor) and rt.forces.dtype == torch.float64
        assert rt.status.dtype == torch.int8
        np.testing.assert_array_equal(rt.status.numpy(), rn.status[:n])
        np.testing.assert_allclose(rt.forces.numpy(), rn.forces[:n], atol=1e-12)
        np.testing.assert_allclose(rt.residual.numpy(), rn.residual[:n], atol=1e-12)


def test_chunking_does_not_change_answers(many: dict, solved: dict) -> None:
    r = cq.solve_batch(*batch_args(many), chunk=257)
    np.testing.assert_allclose(r.forces, solved[True].forces, atol=1e-12)
    np.testing.assert_array_equal(r.status, solved[True].status)


def test_edge_cases_never_crash() -> None:
    com = np.array([[0.0, 0.05]] * 6)
    tp = np.array(
        [[0.0, 0.1], [0.05, 0.05], [-0.05, 0.05], [-0.05, 0.05], [-0.05, 0.05], [-0.05, 0.05]]
    )
    ft = np.array([[0.0, -1.0], [-2.0, 0.0], [2.0, 0.0], [np.nan, 0.0], [2.0, 0.0], [2.0, 0.0]])
    pts = np.zeros((6, 5, 2))
    pts[:, 0] = [0.04, 0.0]
    pts[:, 1] = [0.04, 0.0]  # duplicate contact point
    pts[:, 2] = np.nan  # masked out below: ignored
    mask = np.zeros((6, 5), bool)
    mask[2:, :2] = True
    mu = np.array([0.5, 0.5, 0.5, 0.5, 0.0, -0.1])
    r = cq.solve_batch(com, 0.4, mu, tp, ft, pts, mask)
    st = [cq.Status(s) for s in r.status]
    # K = 0: balance iff the tool acts straight above the CoM
    assert st[0] == cq.Status.OPTIMAL and np.allclose(r.tool_force_hat[0], [0, 0.4 * 9.81])
    assert st[1] == cq.Status.INFEASIBLE and np.isfinite(r.residual[1]).all()
    assert st[2] == cq.Status.OPTIMAL
    assert np.allclose(r.forces[2, 0], r.forces[2, 1])  # duplicates share the load
    assert st[3] == cq.Status.INVALID_INPUT and np.isnan(r.forces[3]).all()
    assert st[4] == cq.Status.OPTIMAL and np.allclose(r.forces[4, :, 0], 0)  # μ = 0
    assert st[5] == cq.Status.INVALID_INPUT
    single = cq.solve(com[3], 0.4, 0.5, tp[3], ft[3], pts[3, :2])
    assert single.status == cq.Status.INVALID_INPUT and str(single.status) == "invalid_input"
    k0 = cq.solve(com[1], 0.4, 0.5, tp[1], ft[1], np.zeros((0, 2)))
    assert k0.status == cq.Status.INFEASIBLE and k0.contact_forces.shape == (0, 2)
    with pytest.raises(ValueError):
        cq.solve_batch(com, 0.4, 0.5, tp, ft, np.zeros((6, 6, 2)))


def test_labels_floor_on_consistent_labels(many: dict, solved: dict) -> None:
    n = 200
    pose = np.zeros((n, 3))  # block frame = world frame: vertices are world points
    r = solved[True]
    out = cq.labels_floor(
        pose,
        many["contact_points"][:n],
        many["mask"][:n],
        many["tool_point"][:n],
        r.tool_force_hat[:n],
        r.forces[:n],
        many["mass"][:n],
        many["mu"][:n],
        com_body=many["com"][:n],
        relaxed=False,
    )
    assert out["vertex_error"].max() < 1e-6 and out["summary"]["steps"] == n
    np.testing.assert_array_equal(out["status"], r.status[:n])


# ------------------------------------------------------------ differentiable relaxed CQP
#: Instances whose every contact is this far (N) from a mode boundary (zero normal force,
#: a cone edge) stay in their mode under gradcheck's 1e-6 perturbations.
GRADCHECK_MARGIN = 1e-3


@pytest.fixture(scope="module")
def held_out() -> dict:
    """Instances of the style above from another seed, K = 1..4 contacts."""
    return ref.random_instances(np.random.default_rng(20240917), 800, ks=(1, 2, 3, 4))


def _torch_args(b: dict, rows: Any = slice(None)) -> list:
    torch = pytest.importorskip("torch")
    return [torch.as_tensor(b[k][rows]) for k in ARGS]


def test_differentiable_matches_piqp(held_out: dict) -> None:
    """Forces and f̂_tool of the re-solved mode agree with piqp on every optimal instance;
    infeasible ones are flagged not differentiable and keep the exact answer."""
    from contactqp.differentiable import solve_relaxed

    r = solve_relaxed(*_torch_args(held_out))
    forces, fhat = r.forces.detach().numpy(), r.tool_force_hat.detach().numpy()
    status, diff = r.status.numpy(), r.differentiable.numpy()
    solver = cq.PlanarCQP()
    n_opt = 0
    for i in range(len(held_out["mass"])):
        o = solver.solve(**ref.instance(held_out, i))
        m = held_out["mask"][i]
        assert status[i] == o.status
        if o.status != cq.Status.OPTIMAL:
            assert not diff[i]
            continue
        n_opt += 1
        assert diff[i], i
        assert np.abs(forces[i][m] - o.contact_forces).max() <= cq.SINGLE_FORCE_TOL
        assert np.abs(forces[i][~m]).max(initial=0.0) == 0.0
        assert np.abs(fhat[i] - o.tool_force_hat).max() <= cq.SINGLE_FORCE_TOL
    assert n_opt >= 0.97 * len(held_out["mass"])
    assert set(held_out["k"]) == {1, 2, 3, 4}


def _margin(b: dict, r: Any) -> np.ndarray:
    """Per row, the smallest distance (N) of a loaded contact from its mode's boundaries."""
    f, mode, mu = r.forces.numpy(), r.mode.numpy(), b["mu"][:, None]
    slack = np.where(mode == 0, mu * f[..., 1] - np.abs(f[..., 0]), np.inf)
    normal = np.where(mode != 3, f[..., 1], np.inf)
    return np.minimum(slack, normal).min(-1)


def test_differentiable_gradcheck(held_out: dict) -> None:
    """torch.autograd.gradcheck (float64, central differences) of forces and f̂_tool with
    respect to every input, on instances of every mode kind (stick, slide ±, separated)."""
    torch = pytest.importorskip("torch")
    from contactqp.differentiable import solve_relaxed

    full = solve_relaxed(*_torch_args(held_out))
    ok = full.differentiable.numpy() & (_margin(held_out, full) > GRADCHECK_MARGIN)
    modes, mask = full.mode.numpy(), held_out["mask"]
    rows: list[int] = []
    for kind in (0, 1, 2, 3):  # few rows: every mode kind, K = 1..4
        for k in (1, 2, 3, 4):
            covered = set(modes[rows][mask[rows]].tolist()), set(held_out["k"][rows].tolist())
            if kind in covered[0] and k in covered[1]:
                continue
            hit = np.flatnonzero(ok & (held_out["k"] == k) & ((modes == kind) & mask).any(-1))
            rows += [int(i) for i in hit if i not in rows][:1]
    assert set(modes[rows][mask[rows]].tolist()) == {0, 1, 2, 3}
    assert set(held_out["k"][rows].tolist()) == {1, 2, 3, 4} and len(rows) <= 8
    args = _torch_args(held_out, rows)
    mask = args.pop()
    inputs = [a.clone().requires_grad_(True) for a in args]

    def f(*xs: Any) -> tuple:
        r = solve_relaxed(*xs, mask)
        return r.forces, r.tool_force_hat

    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_differentiable_edge_cases_give_finite_gradients() -> None:
    """Invalid (NaN), infeasible, contact-free and duplicate-contact rows: finite forces,
    finite gradients, zero gradient for rows left undifferentiated."""
    torch = pytest.importorskip("torch")
    from contactqp.differentiable import solve_relaxed

    com = torch.tensor([[0.0, 0.05]] * 4, dtype=torch.float64)
    tp = torch.tensor([[-0.05, 0.05]] * 4, dtype=torch.float64, requires_grad=True)
    ft = torch.tensor(
        [[2.0, 0.0], [np.nan, 0.0], [-2.0, 0.0], [2.0, 0.0]], dtype=torch.float64
    ).requires_grad_(True)
    pts = torch.zeros(4, 5, 2, dtype=torch.float64)
    pts[:, 0] = torch.tensor([0.04, 0.0])
    pts[:, 1] = torch.tensor([0.04, 0.0])  # duplicate of contact 0 (shares the load)
    pts[:, 2] = torch.tensor([-0.04, 0.0])
    mask = torch.zeros(4, 5, dtype=torch.bool)
    mask[0, :3] = True
    mask[1, :3] = True
    mask[3, :2] = True  # row 2: no contact, tool off the CoM vertical: infeasible
    r = solve_relaxed(com, torch.tensor(0.4), torch.tensor(0.5), tp, ft, pts, mask)
    assert r.differentiable.tolist() == [True, False, False, True]
    assert int(r.status[1]) == cq.Status.INVALID_INPUT and int(r.status[2]) == cq.Status.INFEASIBLE
    assert torch.allclose(r.forces[0, 0], r.forces[0, 1])
    loss = torch.nan_to_num(r.forces).pow(2).sum() + torch.nan_to_num(r.tool_force_hat).sum()
    loss.backward()
    assert torch.isfinite(ft.grad).all() and torch.isfinite(tp.grad).all()
    assert (ft.grad[1:3] == 0).all() and (ft.grad[0] != 0).any()
