"""Exact batched Contact QP by contact-mode enumeration (numpy, or torch on CPU/CUDA).

Reduction (moments about the tool point p_t, d_k = p_k − p_t, a_k = (−d_kz, d_kx) so that
a_k·f = d_k × f). With u = (0, m g) − f_tool and β = −(p_t − c)_x m g:

* relaxed (eq. 8): f̂ = u + f_tool − Σ f_k eliminates the force rows, leaving
  min ‖Σ f_k − u‖² + ρ Σ‖f_k‖²  s.t.  Σ a_k·f_k = β,  f_k in its friction cone.
* strict (eq. 7): min Σ‖f_k‖²  s.t.  Σ J_k f_k = −(w_gravity + J_tool f_tool), cones.

Each contact is sticking (f free), sliding ± (f = λ(±μ, 1), λ ≥ 0) or separated (f = 0).
For a fixed mode the relaxed QP has a closed form (2×2 inverses only). A mode whose
answer passes the full KKT test (cone, λ ≥ 0, dual-cone signs of the multipliers) is the
optimum. Rows try "all sliding against the push", then "all sticking", then vectorised
primal-dual active-set steps with per-row modes; the few rows left (cycling, degenerate,
least-violating) take the best primal-feasible mode over all 4^K modes, which is also
exact for a convex QP.

Infeasibility (least-violating answer = minimise the residual norm ‖(fx, fz, τ)‖, then the
QP objective among those minimisers):

* relaxed: f̂ is free, so only the moment about the tool point can fail. The contacts reach
  the moments in the cone spanned by their friction-cone edges, {a_k·(±μ, 1)}; if β lies
  outside (e.g. K = 0 with the tool point not straight above/below the CoM, or one contact
  whose whole cone turns the block the same way as gravity about the tool point), β is
  replaced by the nearest reachable value β' and f̂ absorbs the rest; the residual then is
  n (β' − β)/‖n‖² with n = (r_tz, −r_tx, 1), r_t = p_t − c. K ≥ 1 does not guarantee
  feasibility.
* strict: the residual is the distance from −(w_g + J_tool f_tool) to the cone of contact
  wrenches, found by enumerating subsets of ≤ 3 cone-edge generators (Carathéodory); then
  the minimum-norm forces producing that projected wrench (mode enumeration with a
  pseudo-inverse). Strict with K = 1 is generically infeasible (3 equations, 2 unknowns).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._arrays import array_ops, cat_rows, take_rows
from .common import FEASIBILITY_TOL, GRAVITY, MAX_CONTACTS, RHO, Status

#: Rows per chunk: small enough to stay in cache on CPU; large on CUDA (launch overhead).
CHUNK_CPU = 1 << 16
CHUNK_CUDA = 1 << 22
#: Mode certification tolerances, times the row's force scale s = 1 + m g + ‖f_tool‖ (N).
#: A mode accepted with dual slack δ is within δ/ρ of the optimum (ρ = 1e-3 is the weakest
#: curvature), i.e. ≤ 1e-9·s N; round-off in the closed form is ~1e-14·s.
PRIMAL_TOL = 1e-12
DUAL_TOL = 1e-12
#: Active-set steps before a row falls back to exhaustive mode enumeration (the step can
#: cycle on a few percent of rows; more steps rarely help).
ACTIVE_SET_ITERS = 4
#: Primal slack allowed when picking the best feasible mode for uncertified rows.
FALLBACK_PRIMAL_TOL = 1e-10
#: Moment arms (m) of friction-cone edges below this count as zero (reachability test).
ARM_EPS = 1e-12
#: Relative size below which a mode's moment constraint is degenerate (no lever arm).
DEGENERATE_EPS = 1e-13
#: Relative eigenvalue cut-off of the pseudo-inverse in the strict problem.
PINV_RCOND = 1e-12

STICK, SLIDE_POS, SLIDE_NEG, SEPARATED = 0, 1, 2, 3


@dataclass(frozen=True)
class BatchResult:
    """Batched Contact QP answers; numpy arrays, or torch tensors on the inputs' device.

    forces: (B, Kmax, 2) ground forces (fx, fz) in N, zeros where masked.
    tool_force_hat: (B, 2) balancing tool force (equals tool_force in the strict QP).
    status: (B,) int8 codes of ``Status``.
    residual: (B, 3) wrench balance residual (fx, fz, τ about the CoM) of the answer.
    objective: (B,) objective value of the answer.
    """

    forces: Any
    tool_force_hat: Any
    status: Any
    residual: Any
    objective: Any


# ------------------------------------------------------------------------ relaxed modes
def _relaxed_mode(
    xp: Any, mode: tuple[int, ...], d: dict, rho: float, ptol: Any, dtol: Any
) -> tuple[Any, list, list]:
    """Closed-form answer of one fixed mode for all rows of ``d``.

    Returns ok (primal feasible, and KKT dual signs when ``dtol`` is given), fx, fz lists.
    """
    mu, c, mc = d["mu"], d["c"], d["mc"]
    ax, az, mp, mm = d["ax"], d["az"], d["mp"], d["mm"]
    ux, uz, beta = d["ux"], d["uz"], d["beta"]
    ns = mode.count(STICK)
    npos, nneg = mode.count(SLIDE_POS), mode.count(SLIDE_NEG)
    nsl = npos + nneg
    # M = ρI + P, P = ns·I + Σ_slide e eᵀ/(1+μ²), e = (±μ, 1); M⁻¹ applied in closed form
    if nsl:
        m11, m12, m22 = rho + ns + nsl * d["mmc"], (npos - nneg) * mc, rho + ns + nsl * c
        idet = 1.0 / (m11 * m22 - m12 * m12)
        i11, i12, i22 = m22 * idet, -m12 * idet, m11 * idet
        wux, wuz = i11 * ux + i12 * uz, i12 * ux + i22 * uz
    else:
        inv = 1.0 / (rho + ns)
        wux, wuz = ux * inv, uz * inv
    # s_a = Σ Π_k a_k, α = Σ a_kᵀ Π_k a_k
    sax = saz = alpha = 0.0
    for k, t in enumerate(mode):
        if t == STICK:
            sax, saz, alpha = sax + ax[k], saz + az[k], alpha + d["a2"][k]
        elif t != SEPARATED:
            m = mp[k] if t == SLIDE_POS else mm[k]
            cm = c * m
            sax = sax + mu * cm if t == SLIDE_POS else sax - mu * cm
            saz, alpha = saz + cm, alpha + m * cm
    if ns + nsl:
        if nsl:
            wax, waz = i11 * sax + i12 * saz, i12 * sax + i22 * saz
        else:
            wax, waz = sax * inv, saz * inv
        den = alpha - (sax * wax + saz * waz)
        num = beta - (sax * wux + saz * wuz)
        degen = den <= DEGENERATE_EPS * alpha
        nr = xp.where(degen, 0.0, num / xp.where(degen, 1.0, den))  # ν/ρ
        ok = ~degen | (abs(num) <= ptol)
    else:
        wax = waz = nr = 0.0
        ok = abs(beta) <= ptol
    fx, fz, lam = [], [], []  # per contact: forces (rows,) and sliding multipliers
    for k, t in enumerate(mode):
        if t == STICK:
            fxk, fzk = wux + nr * (ax[k] - wax), wuz + nr * (az[k] - waz)
            ok = ok & (mu * fzk - abs(fxk) >= -ptol) & (fzk >= -ptol)
            lam.append(None)
        elif t == SEPARATED:
            fxk = fzk = 0.0
            lam.append(None)
        else:
            m = mp[k] if t == SLIDE_POS else mm[k]
            if t == SLIDE_POS:
                lk = c * (mu * wux + wuz + nr * (m - (mu * wax + waz)))
                fxk = mu * lk
            else:
                lk = c * (wuz - mu * wux + nr * (m - (waz - mu * wax)))
                fxk = -mu * lk
            ok = ok & (lk >= -ptol)
            fzk = lk
            lam.append(lk)
        fx.append(fxk)
        fz.append(fzk)
    if dtol is not None:  # dual signs: q_k = Σf − u + ρ f_k − ν a_k must lie in the dual cone
        hx, hz = sum(fx) - ux, sum(fz) - uz
        nu = nr * rho
        ehp, ehm = mu * hx + hz, hz - mu * hx  # e±·h
        for k, t in enumerate(mode):
            if t == SEPARATED:
                ok = ok & (ehp - nu * mp[k] >= -dtol) & (ehm - nu * mm[k] >= -dtol)
            elif t == SLIDE_POS:
                ok = ok & (ehm + d["one_m"] * lam[k] - nu * mm[k] >= -dtol)
            elif t == SLIDE_NEG:
                ok = ok & (ehp + d["one_m"] * lam[k] - nu * mp[k] >= -dtol)
    return ok, fx, fz


def _relaxed_rowmode(xp: Any, d: dict, ap: list, am: list, rho: float) -> tuple:
    """Closed-form answer when each row has its own mode, given per contact by the active
    cone edges ap[k] (fx = μ fz) and am[k] (fx = −μ fz); both active: separated.

    Returns fx, fz, ok (KKT test passed) and the next active sets by the primal-dual
    active-set rule (an inactive edge becomes active if violated; an active one stays
    active if its multiplier is positive).
    """
    mu, c, mc = d["mu"], d["c"], d["mc"]
    f64 = xp.asarray  # bool → float64 (torch would make float32)
    sg = [f64(p) - f64(m) for p, m in zip(ap, am, strict=True)]  # +1 / −1 sliding, 0 otherwise
    st = [f64(~(p | m)) for p, m in zip(ap, am, strict=True)]  # 1 sticking
    s2 = [s * s for s in sg]  # 1 sliding
    nst, nsl, ndf = sum(st), sum(s2), sum(sg)
    m11 = rho + nst + nsl * d["mmc"]
    m12 = ndf * mc
    m22 = rho + nst + nsl * c
    idet = 1.0 / (m11 * m22 - m12 * m12)
    i11, i12, i22 = m22 * idet, -m12 * idet, m11 * idet
    ux, uz = d["ux"], d["uz"]
    wux, wuz = i11 * ux + i12 * uz, i12 * ux + i22 * uz
    sax = saz = alpha = 0.0
    mk = []
    for j in range(len(ap)):
        m = mu * sg[j] * d["ax"][j] + d["az"][j]  # e·a_k (e = (sμ, 1))
        cm = c * m * s2[j]
        sax = sax + st[j] * d["ax"][j] + sg[j] * mu * cm
        saz = saz + st[j] * d["az"][j] + cm
        alpha = alpha + st[j] * d["a2"][j] + m * cm
        mk.append(m)
    wax, waz = i11 * sax + i12 * saz, i12 * sax + i22 * saz
    den = alpha - (sax * wax + saz * waz)
    num = d["beta"] - (sax * wux + saz * wuz)
    degen = den <= DEGENERATE_EPS * alpha
    nr = xp.where(degen, 0.0, num / xp.where(degen, 1.0, den))
    ptol, dtol = d["ptol"], d["dtol"]
    ok = ~degen | (abs(num) <= ptol)
    fx, fz = [], []
    for j in range(len(ap)):
        vx = wux + nr * (d["ax"][j] - wax)
        vz = wuz + nr * (d["az"][j] - waz)
        smu = sg[j] * mu
        lam = c * s2[j] * (smu * vx + vz)  # Π v for a sliding contact: λ e
        fx.append(st[j] * vx + smu * lam)
        fz.append(st[j] * vz + lam)
    hx, hz = sum(fx) - ux, sum(fz) - uz
    nu = nr * rho
    new_p, new_m = [], []
    for j in range(len(ap)):
        mfz = mu * fz[j]
        cp_, cm_ = fx[j] - mfz, -fx[j] - mfz  # edge constraints, ≤ 0 when feasible
        qx = hx + rho * fx[j] - nu * d["ax"][j]
        qz = hz + rho * fz[j] - nu * d["az"][j]
        zp, zm = qz - mu * qx, qz + mu * qx  # ∝ multipliers of the + and − edges
        ok = ok & (cp_ <= ptol) & (cm_ <= ptol) & (fz[j] >= -ptol)
        ok = ok & (~ap[j] | (zp >= -dtol)) & (~am[j] | (zm >= -dtol))
        new_p.append(xp.where(ap[j], zp > 0, cp_ > 0))
        new_m.append(xp.where(am[j], zm > 0, cm_ > 0))
    return fx, fz, ok, new_p, new_m


def _relaxed_group(xp: Any, d: dict, k: int, rho: float) -> tuple:
    """Certified answers for rows with k ≥ 1 contacts; returns fx, fz (k, n) and the
    indices of rows left uncertified."""
    n = d["mu"].shape[0]
    fx_out, fz_out = xp.zeros((k, n)), xp.zeros((k, n))
    state = {"active": xp.arange(n), "cur": d}

    def accept(ok: Any, fx: list, fz: list) -> Any:
        sel = xp.nonzero(ok & ~state["cur"]["shifted"])  # least-violating rows: exhaustive
        if not int(sel.shape[0]):
            return None
        rows = state["active"][sel]
        for j in range(k):
            if not isinstance(fx[j], float):
                fx_out[j, rows], fz_out[j, rows] = fx[j][sel], fz[j][sel]
        keep = xp.nonzero(~ok | state["cur"]["shifted"])
        state["active"] = state["active"][keep]
        state["cur"] = take_rows(state["cur"], keep)
        return keep

    # 1. all contacts sliding against the push (sign of u_x per row): flip μ where u_x < 0
    cur = d
    mu_s = xp.where(cur["ux"] < 0, -cur["mu"], cur["mu"])
    flip = dict(cur, mu=mu_s, mc=mu_s * cur["c"])
    tx = [mu_s * x for x in cur["ax"]]
    flip["mp"] = [z + t for z, t in zip(cur["az"], tx, strict=True)]
    flip["mm"] = [z - t for z, t in zip(cur["az"], tx, strict=True)]
    ok, fx, fz = _relaxed_mode(xp, (SLIDE_POS,) * k, flip, rho, cur["ptol"], cur["dtol"])
    accept(ok, fx, fz)
    if not int(state["active"].shape[0]):
        return fx_out, fz_out, state["active"]
    # 2. all sticking; its cone violations seed the active-set steps
    cur = state["cur"]
    ok, fx, fz = _relaxed_mode(xp, (STICK,) * k, cur, rho, cur["ptol"], cur["dtol"])
    keep = accept(ok, fx, fz)
    if not int(state["active"].shape[0]):
        return fx_out, fz_out, state["active"]
    if keep is not None:
        fx, fz = [x[keep] for x in fx], [x[keep] for x in fz]
    cur = state["cur"]
    ap = [x - cur["mu"] * z > 0 for x, z in zip(fx, fz, strict=True)]
    am = [-x - cur["mu"] * z > 0 for x, z in zip(fx, fz, strict=True)]
    # 3. primal-dual active-set steps, per-row modes
    for _ in range(ACTIVE_SET_ITERS):
        fx, fz, ok, ap, am = _relaxed_rowmode(xp, state["cur"], ap, am, rho)
        keep = accept(ok, fx, fz)
        if not int(state["active"].shape[0]):
            break
        if keep is not None:
            ap, am = [a[keep] for a in ap], [a[keep] for a in am]
    return fx_out, fz_out, state["active"]


def _pool_modes(k: int) -> list:
    """Modes in the order tried for leftover rows: fewest loaded contacts first (the
    active-set steps cycle mostly on "one contact sticking, the others lifting off")."""
    modes = list(itertools.product(range(4), repeat=k))
    return sorted(modes, key=lambda m: (k - m.count(SEPARATED), len(set(m))))


def _relaxed_certify(xp: Any, d: dict, k: int, rho: float) -> tuple:
    """KKT-certify leftover rows mode by mode (rows leave once certified); rows whose β
    was shifted (least-violating) are left for the exhaustive search."""
    n = d["mu"].shape[0]
    fx_out, fz_out = xp.zeros((k, n)), xp.zeros((k, n))
    active = xp.nonzero(~d["shifted"])
    cur = take_rows(d, active)
    for mode in _pool_modes(k):
        if not int(active.shape[0]):
            break
        ok, fx, fz = _relaxed_mode(xp, mode, cur, rho, cur["ptol"], cur["dtol"])
        sel = xp.nonzero(ok)
        if int(sel.shape[0]):
            rows = active[sel]
            for j in range(k):
                if not isinstance(fx[j], float):
                    fx_out[j, rows], fz_out[j, rows] = fx[j][sel], fz[j][sel]
            keep = xp.nonzero(~ok)
            active, cur = active[keep], take_rows(cur, keep)
    done = d["shifted"] | True
    done[active] = False
    return fx_out, fz_out, xp.nonzero(~done | d["shifted"])


def _relaxed_best_feasible(xp: Any, d: dict, k: int, rho: float) -> tuple:
    """Best primal-feasible mode over all 4^k modes (exact; for the few leftover rows)."""
    m = d["mu"].shape[0]
    best = xp.full(m, float("inf"))
    bfx, bfz = xp.zeros((k, m)), xp.zeros((k, m))
    ptol = d["ptol"] * (FALLBACK_PRIMAL_TOL / PRIMAL_TOL)
    for mode in itertools.product(range(4), repeat=k):
        ok, fx, fz = _relaxed_mode(xp, mode, d, rho, ptol, None)
        sx, sz = sum(fx) - d["ux"], sum(fz) - d["uz"]
        obj = sx * sx + sz * sz + rho * sum(a * a + b * b for a, b in zip(fx, fz, strict=True))
        better = ok & (obj < best)
        best = xp.where(better, obj, best)
        for j in range(k):
            bfx[j] = xp.where(better, fx[j], bfx[j])
            bfz[j] = xp.where(better, fz[j], bfz[j])
    return bfx, bfz, ~xp.isfinite(best)


def _relaxed_prepare(xp: Any, g: dict, rho: float) -> dict:
    """Per-row data of the reduced relaxed problem; β → nearest reachable moment β'."""
    mu, mg = g["mu"], g["mg"]
    c = 1.0 / (1.0 + mu * mu)
    ax = [g["tz"] - z for z in g["pz"]]  # a_k = (−d_kz, d_kx)
    az = [x - g["tx"] for x in g["px"]]
    d = {
        "mu": mu,
        "c": c,
        "mc": mu * c,
        "mmc": mu * mu * c,
        "one_m": (1.0 - mu * mu) * rho,
        "ax": ax,
        "az": az,
        "a2": [x * x + z * z for x, z in zip(ax, az, strict=True)],
        "mp": [mu * x + z for x, z in zip(ax, az, strict=True)],
        "mm": [z - mu * x for x, z in zip(ax, az, strict=True)],
        "ptol": g["tol"] * PRIMAL_TOL,
        "dtol": g["tol"] * DUAL_TOL,
    }
    rtx, rtz = g["tx"] - g["cx"], g["tz"] - g["cz"]
    beta = -rtx * mg
    pos = neg = beta < -np.inf  # all False
    for m in d["mp"] + d["mm"]:
        pos, neg = pos | (m > ARM_EPS), neg | (m < -ARM_EPS)
    bp = xp.minimum(xp.maximum(beta, xp.where(neg, -np.inf, 0.0)), xp.where(pos, np.inf, 0.0))
    scale = (bp - beta) / (rtx * rtx + rtz * rtz + 1.0)  # least-violating shift r* = n·scale
    d["ux"], d["uz"], d["beta"] = -g["fx"] + rtz * scale, mg - g["fz"] - rtx * scale, bp
    d["shifted"] = bp != beta
    return d


# ------------------------------------------------------------------------- strict modes
# Long: the hot path of the strict QP, one vectorised pass over a group's rows.
def _strict_group(xp: Any, g: dict, k: int) -> tuple:
    """Strict QP (least-violating if infeasible) for rows with k contacts."""
    n = g["mu"].shape[0]
    mu = g["mu"]
    rx = [x - g["cx"] for x in g["px"]]
    rz = [z - g["cz"] for z in g["pz"]]
    rtx, rtz = g["tx"] - g["cx"], g["tz"] - g["cz"]
    w_ext = [g["fx"], g["fz"] - g["mg"], rtx * g["fz"] - rtz * g["fx"]]  # tool + gravity
    target = -xp.stack(w_ext, -1)  # (n, 3): the contacts must supply this wrench
    fx_out, fz_out = xp.zeros((k, n)), xp.zeros((k, n))
    if k == 0:
        return fx_out, fz_out
    tol = g["tol"]
    one, zero = mu * 0.0 + 1.0, mu * 0.0
    # Phase 1: project the target onto the cone of contact wrenches (subsets of ≤ 3 edges).
    gens = []
    for j in range(k):
        for s in (1.0, -1.0):
            gens.append(((j, s), xp.stack([s * mu, one, rx[j] - rz[j] * s * mu], -1)))
    best = (target * target).sum(-1)
    proj = xp.zeros((n, 3))
    for size in (1, 2, 3):
        eye = xp.asarray(np.eye(size)) + xp.zeros((n, size, size))
        for sub in itertools.combinations(range(len(gens)), size):
            gm = xp.stack([gens[i][1] for i in sub], -1)  # (n, 3, s)
            gram = gm.swapaxes(-1, -2) @ gm
            diag = xp.stack([gram[:, i, i] for i in range(size)], -1)
            good = xp.linalg.det(gram) > 1e-14 * diag.prod(-1)
            gram = xp.where(good[:, None, None], gram, eye)
            coef = xp.linalg.solve(gram, gm.swapaxes(-1, -2) @ target[..., None])[..., 0]
            p = (gm @ coef[..., None])[..., 0]
            res = ((p - target) ** 2).sum(-1)
            better = good & (xp.amin(coef) >= -1e-12 * tol) & (res < best * (1 - 1e-12))
            best = xp.where(better, res, best)
            proj = xp.where(better[:, None], p, proj)
            for j in range(k):  # improved rows: forces from this subset's edges only
                fx_out[j] = xp.where(better, 0.0, fx_out[j])
                fz_out[j] = xp.where(better, 0.0, fz_out[j])
            for col, i in enumerate(sub):
                (j, s), cj = gens[i][0], coef[:, col]
                cj = xp.where(cj > 0, cj, 0.0)
                fx_out[j] = fx_out[j] + xp.where(better, s * mu * cj, 0.0)
                fz_out[j] = fz_out[j] + xp.where(better, cj, 0.0)
    if k == 1:
        return fx_out, fz_out
    # Phase 2: minimum-norm forces producing the projected wrench (best feasible mode).
    obj = (fx_out * fx_out + fz_out * fz_out).sum(0)
    ptol = tol * FALLBACK_PRIMAL_TOL
    c = 1.0 / (1.0 + mu * mu)
    jx = [xp.stack([one, zero, -rz[j]], -1) for j in range(k)]  # wrench of a unit fx
    jz = [xp.stack([zero, one, rx[j]], -1) for j in range(k)]  # wrench of a unit fz
    for mode in itertools.product(range(4), repeat=k):
        if mode.count(SEPARATED) == k:
            continue
        gram = xp.zeros((n, 3, 3))
        ge = {}
        for j, t in enumerate(mode):
            if t == STICK:
                gram = gram + jx[j][:, :, None] * jx[j][:, None, :]
                gram = gram + jz[j][:, :, None] * jz[j][:, None, :]
            elif t != SEPARATED:
                ge[j] = jx[j] * ((1.0 if t == SLIDE_POS else -1.0) * mu)[:, None] + jz[j]
                gram = gram + c[:, None, None] * ge[j][:, :, None] * ge[j][:, None, :]
        w, v = xp.linalg.eigh(gram)
        cut = w > PINV_RCOND * w[:, -1:]
        winv = xp.where(cut, 1.0 / xp.where(cut, w, 1.0), 0.0)
        y = (v @ (winv * (v.swapaxes(-1, -2) @ proj[..., None])[..., 0])[..., None])[..., 0]
        ok = mu >= 0
        fxs, fzs = [], []
        made = xp.zeros((n, 3))
        for j, t in enumerate(mode):
            if t == SEPARATED:
                fxj, fzj = zero, zero
            elif t == STICK:
                fxj, fzj = (jx[j] * y).sum(-1), (jz[j] * y).sum(-1)
                ok = ok & (mu * fzj - abs(fxj) >= -ptol) & (fzj >= -ptol)
            else:
                lam = c * (ge[j] * y).sum(-1)
                ok = ok & (lam >= -ptol)
                fxj, fzj = (1.0 if t == SLIDE_POS else -1.0) * mu * lam, lam
            made = made + jx[j] * fxj[:, None] + jz[j] * fzj[:, None]
            fxs.append(fxj)
            fzs.append(fzj)
        ok = ok & (((made - proj) ** 2).sum(-1) <= ptol * ptol)
        o = sum(a * a + b * b for a, b in zip(fxs, fzs, strict=True))
        better = ok & (o < obj)
        obj = xp.where(better, o, obj)
        for j in range(k):
            fx_out[j] = xp.where(better, fxs[j], fx_out[j])
            fz_out[j] = xp.where(better, fzs[j], fz_out[j])
    return fx_out, fz_out


# ------------------------------------------------------------------------------ driver
def _columns(xp: Any, inp: dict, sl: slice) -> dict:
    """Contiguous per-row columns of one chunk, its mask code Σ mask_s 2^s, contact count
    and validity (finite inputs, masked-out points ignored, mass > 0, μ ≥ 0)."""
    col = xp.col
    c = {
        "cx": col(inp["com"][sl, 0]),
        "cz": col(inp["com"][sl, 1]),
        "tx": col(inp["tp"][sl, 0]),
        "tz": col(inp["tp"][sl, 1]),
        "fx": col(inp["ft"][sl, 0]),
        "fz": col(inp["ft"][sl, 1]),
        "mass": inp["mass"][sl],
        "mu": inp["mu"][sl],
        "grav": inp["grav"][sl],
    }
    msk, pts = inp["msk"][sl], inp["pts"][sl]
    kmax = pts.shape[1]
    mf = xp.asarray(msk)
    c["code"] = xp.long(mf @ xp.asarray([float(2**s) for s in range(kmax)]))
    kc = mf @ xp.asarray([1.0] * kmax)
    ones = xp.asarray([1.0] * 2 * kmax)
    n = msk.shape[0]
    tot = pts.reshape(n, 2 * kmax) @ ones
    if not bool(xp.isfinite(tot).all()):  # rare: ignore non-finite masked-out points
        tot = xp.where(msk[..., None], pts, 0.0).reshape(n, 2 * kmax) @ ones
    tot = tot + c["cx"] + c["cz"] + c["tx"] + c["tz"] + c["fx"] + c["fz"] + c["grav"]
    c["valid"] = (c["mass"] > 0) & (c["mu"] >= 0) & xp.isfinite(tot + c["mass"] + c["mu"])
    c["kc"] = kc
    c["px"], c["pz"] = col(pts[:, :, 0]).reshape(-1), col(pts[:, :, 1]).reshape(-1)
    return c


def _slot_table(kmax: int) -> np.ndarray:
    """table[code, j] = slot of the j-th active contact for mask code (Σ mask_s 2^s)."""
    t = np.zeros((2**kmax, kmax), dtype=np.int64)
    for code in range(2**kmax):
        act = [s for s in range(kmax) if code >> s & 1]
        t[code, : len(act)] = act
    return t


def _group(xp: Any, c: dict, idx: Any, k: int, table: list, kmax: int) -> dict:
    """Rows ``idx`` of a chunk (all with k contacts), contacts packed to the front."""
    g = {key: c[key][idx] for key in ("cx", "cz", "tx", "tz", "fx", "fz", "mu")}
    g["mg"] = c["mass"][idx] * c["grav"][idx]
    g["tol"] = 1.0 + abs(g["mg"]) + xp.sqrt(g["fx"] * g["fx"] + g["fz"] * g["fz"])
    code = c["code"][idx]
    base = idx * kmax
    g["slot"] = [table[j][code] for j in range(k)]
    flat = [base + sj for sj in g["slot"]]
    g["px"] = [c["px"][f] for f in flat]
    g["pz"] = [c["pz"][f] for f in flat]
    return g


def _inputs(xp: Any, contact_points: Any, mask: Any, per_row: dict[str, Any]) -> dict:
    """`solve_batch`'s inputs checked and broadcast to per-row arrays: pts (B, Kmax, 2),
    msk (B, Kmax) bool, and `per_row`'s com, tp, ft (B, 2), mass, mu, grav (B,)."""
    pts = xp.asarray(contact_points)
    if pts.ndim != 3 or pts.shape[-1] != 2 or pts.shape[1] > MAX_CONTACTS:
        raise ValueError(f"contact_points must be (B, K<={MAX_CONTACTS}, 2), got {pts.shape}")
    b, kmax = pts.shape[0], pts.shape[1]
    inp = {"pts": pts}
    for name, a in per_row.items():
        shape = (b, 2) if name in ("com", "tp", "ft") else (b,)
        a = xp.asarray(a)
        inp[name] = a if tuple(a.shape) == shape else a + xp.zeros(shape)
    inp["msk"] = xp.zeros((b, kmax), dtype=bool) | True if mask is None else xp.asbool(mask)
    if tuple(inp["msk"].shape) != (b, kmax):
        raise ValueError(f"mask must be (B, Kmax) = {(b, kmax)}, got {tuple(inp['msk'].shape)}")
    return inp


def _write(
    xp: Any,
    g: dict,
    fx: Any,
    fz: Any,
    fhx: Any,
    fhz: Any,
    numerical: Any,
    to: dict,
    relaxed: bool,
    rho: float,
) -> None:
    """Residual, objective and status of a group's answers; stored at rows g["rows"] of the
    output arrays `to` (f (n, Kmax, 2), fh (n, 2), res (n, 3), obj, st (n,))."""
    rows, kmax = g["rows"], to["f"].shape[1]
    f_flat, fh_flat, res_flat = to["f"].reshape(-1), to["fh"].reshape(-1), to["res"].reshape(-1)
    zero = g["cx"] * 0.0
    sfx, sfz = sum(list(fx), zero), sum(list(fz), zero)
    rtx, rtz = g["tx"] - g["cx"], g["tz"] - g["cz"]
    tau = rtx * fhz - rtz * fhx
    base = rows * (2 * kmax)
    for j in range(len(g["px"])):
        tau = tau + (g["px"][j] - g["cx"]) * fz[j] - (g["pz"][j] - g["cz"]) * fx[j]
        at = base + 2 * g["slot"][j]
        f_flat[at], f_flat[at + 1] = fx[j], fz[j]
    rx, rz = fhx + sfx, fhz + sfz - g["mg"]
    obj = sum((x * x + z * z for x, z in zip(fx, fz, strict=True)), zero)
    if relaxed:
        obj = (fhx - g["fx"]) ** 2 + (fhz - g["fz"]) ** 2 + rho * obj
    at = rows * 2
    fh_flat[at], fh_flat[at + 1] = fhx, fhz
    at = rows * 3
    res_flat[at], res_flat[at + 1], res_flat[at + 2] = rx, rz, tau
    to["obj"][rows] = obj
    bad = rx * rx + rz * rz + tau * tau > FEASIBILITY_TOL**2
    st = xp.where(bad, float(Status.INFEASIBLE), float(Status.OPTIMAL))
    if numerical is not None:
        st = xp.where(numerical, float(Status.NUMERICAL), st)
    to["st"][rows] = xp.int8(st)


def _relaxed_write(
    xp: Any, g: dict, d: dict, fx: Any, fz: Any, numerical: Any, to: dict, rho: float
) -> None:
    """`_write` of relaxed answers: f̂_tool = u + f_tool − Σ f_k."""
    fhx = d["ux"] + g["fx"] - sum(list(fx), g["cx"] * 0.0)
    fhz = d["uz"] + g["fz"] - sum(list(fz), g["cx"] * 0.0)
    _write(xp, g, fx, fz, fhx, fhz, numerical, to, True, rho)


def solve_batch(
    com: Any,
    mass: Any,
    mu: Any,
    tool_point: Any,
    tool_force: Any,
    contact_points: Any,
    mask: Any = None,
    *,
    gravity: Any = GRAVITY,
    relaxed: bool = True,
    rho: float = RHO,
    chunk: int | None = None,
) -> BatchResult:
    """Solve B Contact QPs exactly (float64). numpy in → numpy out; torch in → torch out.

    com, tool_point, tool_force: (B, 2) [m, m, N]; mass (B,) or scalar [kg]; mu (B,) or
    scalar; gravity scalar or (B,) [m/s²]; contact_points (B, Kmax, 2) [m], Kmax ≤ 5, with
    mask (B, Kmax) bool of active contacts (default: all). ``relaxed`` picks eq. 8 (f̂_tool
    free, objective ‖f_tool − f̂_tool‖² + ρ Σ‖f_k‖²) or eq. 7 (objective Σ‖f_k‖²).
    Rows with non-finite inputs, mass ≤ 0 or μ < 0 get status INVALID_INPUT and NaN outputs.
    """
    xp = array_ops(contact_points, tool_force, com, tool_point, mass, mu, mask)
    named = (("com", com), ("tp", tool_point), ("ft", tool_force), ("mass", mass), ("mu", mu))
    inp = _inputs(xp, contact_points, mask, dict(named, grav=gravity))
    b, kmax = inp["pts"].shape[0], inp["pts"].shape[1]
    out_f, out_fh, out_res = xp.zeros((b, kmax, 2)), xp.zeros((b, 2)), xp.zeros((b, 3))
    out_obj, out_st = xp.zeros(b), xp.int8(xp.zeros(b))
    size = chunk or (CHUNK_CUDA if xp.device is not None and xp.device.type != "cpu" else CHUNK_CPU)
    left: dict[int, list] = {}
    glob = {"f": out_f, "fh": out_fh, "res": out_res, "obj": out_obj, "st": out_st}

    table = [xp.asarray(t).long() if xp.device is not None else t for t in _slot_table(kmax).T]
    for s0 in range(0, b, size):
        sl = slice(s0, min(s0 + size, b))
        c = _columns(xp, inp, sl)
        key = xp.where(c["valid"], c["kc"], -1.0)
        order = xp.argsort_small_ints(key)
        counts = xp.bincount(key + 1.0, kmax + 2)
        buf = {key: out[sl] for key, out in glob.items()}  # views: written in place
        buf["st"][order[: counts[0]]] = int(Status.INVALID_INPUT)
        start = counts[0]
        for k in range(kmax + 1):
            cnt = counts[k + 1]
            if not cnt:
                continue
            idx = order[start : start + cnt]
            start += cnt
            g = _group(xp, c, idx, k, table, kmax)
            g["rows"] = idx
            zeros = xp.zeros((k, cnt))
            if not relaxed:
                fx, fz = _strict_group(xp, g, k)
                _write(xp, g, fx, fz, g["fx"], g["fz"], None, buf, relaxed, rho)
                continue
            d = _relaxed_prepare(xp, g, rho)
            if k == 0:
                _relaxed_write(xp, g, d, zeros, zeros, None, buf, rho)
                continue
            fx, fz, rest = _relaxed_group(xp, d, k, rho)
            if int(rest.shape[0]):
                gr = take_rows(g, rest)
                gr["rows"] = gr["rows"] + s0
                left.setdefault(k, []).append((gr, take_rows(d, rest)))
            _relaxed_write(xp, g, d, fx, fz, None, buf, rho)  # leftover rows rewritten below
    for k, parts in left.items():
        g, d = cat_rows(xp, [p[0] for p in parts]), cat_rows(xp, [p[1] for p in parts])
        fx, fz, rest = _relaxed_certify(xp, d, k, rho)
        g2, d2 = take_rows(g, rest), take_rows(d, rest)
        bfx, bfz, bad = _relaxed_best_feasible(xp, d2, k, rho)
        _relaxed_write(xp, g, d, fx, fz, None, glob, rho)
        _relaxed_write(xp, g2, d2, bfx, bfz, bad, glob, rho)
    invalid = out_st == int(Status.INVALID_INPUT)
    if bool(invalid.any()):
        nan = float("nan")
        out_f[invalid], out_fh[invalid], out_res[invalid], out_obj[invalid] = nan, nan, nan, nan
    return BatchResult(out_f, out_fh, out_st, out_res, out_obj)
