"""Differentiable batched relaxed Contact QP (paper eq. 8) in torch.

The relaxed QP's answer is a piecewise smooth function of its inputs: on each contact
mode (per contact: sticking, sliding ±, separated) it is the solution of one
equality-constrained QP. The exact mode enumeration of ``contactqp.batched`` finds the
optimum (no gradient); this module reads the mode off that answer and solves the chosen
mode's KKT system again in torch, so autograd differentiates the answer through the linear
solve with respect to every input: CoM, mass, μ, tool point, tool force, contact points.

Reduced problem (``contactqp.batched``'s module doc): moments about the tool point p_t,
d_k = p_k − p_t, a_k = (−d_kz, d_kx), u = (0, m g) − f_tool, β = −(p_t − c)_x m g:

    min ‖Σ_k f_k − u‖² + ρ Σ_k ‖f_k‖²   s.t.   Σ_k a_k·f_k = β,   f̂_tool = (0, m g) − Σ_k f_k

With the mode fixed, f_k = B_k x_k with B_k = I (stick), [[±μ, 0], [1, 0]] (sliding along
the cone edge (±μ, 1)), 0 (separated); unused coordinates of x_k are pinned to 0. KKT (per
row, 2 Kmax + 1 unknowns):

    [ Bᵀ(SᵀS + ρI)B + D   Bᵀa ] [x]   [Bᵀ Sᵀ u]
    [ (Bᵀa)ᵀ              0   ] [ν] = [β      ]

S = [I I … I] sums the contact forces, D = diag(1 on pinned coordinates). The Hessian block
is positive definite (ρ > 0), so the system is regular whenever Bᵀa ≠ 0.

Ties and degenerate sets. A constraint that is active with a zero multiplier (a contact
whose force is exactly zero, or exactly on its cone edge) sits where two modes meet; the
answer is continuous there and each adjacent mode gives a one-sided derivative. The mode is
read with MODE_TOL: a contact with f_z ≤ MODE_TOL·s is separated, one within MODE_TOL·s of
a cone edge slides along it (s = 1 + m g + ‖f_tool‖, N), i.e. ties resolve to the mode with
more constraints active, whose derivative is that of the piece with the contact held on its
boundary. A mode whose moment row has no lever arm (‖Bᵀa‖² ≤ DEGENERATE_EPS·Σ‖a_k‖², e.g.
all contacts separated) drops the moment constraint, as the exact solver does (ν = 0).

Rows that are not differentiated (``differentiable`` False; their forces are the exact
solver's, detached): infeasible instances (the least-violating answer moves the moment
target β to the nearest reachable one, a projection this module does not differentiate),
invalid inputs (NaN forces), and any row whose re-solved forces miss the exact answer by
more than CONSISTENCY_TOL·s (a mis-read mode; not seen on realistic instances). A loss
should mask them out and count them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch

from .batched import (
    DEGENERATE_EPS,
    SEPARATED,
    SLIDE_NEG,
    SLIDE_POS,
    STICK,
    BatchResult,
    solve_batch,
)
from .common import GRAVITY, MAX_CONTACTS, RHO, Status

MODE_TOL = 1e-9
"""Mode reading tolerance, times the row's force scale s = 1 + m g + ‖f_tool‖ (N): the exact
answer is certified to ~1e-12·s, so constraints within 1e-9·s count as active."""
CONSISTENCY_TOL = 1e-7
"""Largest difference (× s, N) between the re-solved forces and the exact ones for a row to
count as differentiable; float64 round-off of the KKT solve is ~1e-13·s."""


@dataclass(frozen=True)
class DiffResult:
    """Differentiable relaxed-CQP answers (float64 torch tensors on the inputs' device).

    forces: (B, Kmax, 2) ground forces (fx, fz), N, zero where masked; differentiable in
    the rows where ``differentiable`` is True, the exact solver's (detached) elsewhere.
    tool_force_hat: (B, 2) balancing tool force f̂_tool, N (same rule).
    status: (B,) int8 ``Status`` codes of the exact solver.
    mode: (B, Kmax) int8 contact modes (STICK 0, SLIDE_POS 1, SLIDE_NEG 2, SEPARATED 3).
    differentiable: (B,) bool, the rows whose answers carry gradients.
    mismatch: (B,) max |re-solved − exact| force (N) before the rule above.
    """

    forces: torch.Tensor
    tool_force_hat: torch.Tensor
    status: torch.Tensor
    mode: torch.Tensor
    differentiable: torch.Tensor
    mismatch: torch.Tensor


def read_modes(
    forces: torch.Tensor, mu: torch.Tensor, mask: torch.Tensor, scale: torch.Tensor
) -> torch.Tensor:
    """Contact modes (B, K) int8 of answers ``forces`` (B, K, 2) with friction μ (B,),
    active contacts ``mask`` (B, K) and row force scales (B,) N (see MODE_TOL)."""
    tol = (MODE_TOL * scale)[:, None]
    fx, fz, m = forces[..., 0], forces[..., 1], mu[:, None]
    mode = torch.full(fx.shape, STICK, dtype=torch.int8, device=forces.device)
    mode = torch.where(-fx - m * fz >= -tol, SLIDE_NEG, mode)
    mode = torch.where(fx - m * fz >= -tol, SLIDE_POS, mode)
    separated = (fz <= tol) | ~mask | ~torch.isfinite(fz)
    return torch.where(separated, SEPARATED, mode)


def mode_bases(mode: torch.Tensor, mu: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-contact bases B_k (B, K, 2, 2) (f_k = B_k x_k) and pinned-coordinate diagonals
    D_k (B, K, 2) of contact modes ``mode`` (B, K) with friction μ (B,) (differentiable)."""
    one = torch.ones_like(mu)[:, None].expand(mode.shape)
    zero = torch.zeros_like(one)
    sign = (mode == SLIDE_POS).to(mu.dtype) - (mode == SLIDE_NEG).to(mu.dtype)
    stick = (mode == STICK).to(mu.dtype)
    slide = sign * sign
    col0 = torch.stack([stick + slide * sign * mu[:, None], stick + slide], -1)  # (B, K, 2)
    col1 = torch.stack([zero, stick], -1)
    bases = torch.stack([col0, col1], -1)  # (B, K, 2 rows, 2 columns)
    pinned = torch.stack([one - stick - slide, one - stick], -1)
    return bases, pinned


def _kkt_solve(
    bases: torch.Tensor,
    pinned: torch.Tensor,
    arms: torch.Tensor,
    u: torch.Tensor,
    beta: torch.Tensor,
    rho: float,
) -> torch.Tensor:
    """Forces (B, K, 2) of the fixed-mode relaxed QP (module doc): bases (B, K, 2, 2),
    pinned (B, K, 2), moment arms a_k (B, K, 2), u (B, 2), β (B,)."""
    b, k = arms.shape[:2]
    n = 2 * k
    eye_k = torch.eye(k, dtype=arms.dtype, device=arms.device)
    gram = torch.einsum("nkia,nlib->nkalb", bases, bases)  # (B, K, 2, K, 2)
    hess = gram * (1.0 + rho * eye_k)[None, :, None, :, None]
    hess = hess.reshape(b, n, n) + torch.diag_embed(pinned.reshape(b, n))
    lin = torch.einsum("nkia,ni->nka", bases, u).reshape(b, n)
    g = torch.einsum("nkia,nki->nka", bases, arms).reshape(b, n)
    degenerate = (g * g).sum(-1) <= DEGENERATE_EPS * (arms * arms).sum((-1, -2))
    g = torch.where(degenerate[:, None], torch.zeros_like(g), g)
    corner = degenerate.to(arms.dtype)[:, None, None]
    top = torch.cat([hess, g[..., None]], -1)
    bottom = torch.cat([g[:, None, :], corner], -1)
    kkt = torch.cat([top, bottom], -2)  # (B, n + 1, n + 1)
    rhs = torch.cat([lin, torch.where(degenerate, torch.zeros_like(beta), beta)[:, None]], -1)
    x = torch.linalg.solve(kkt, rhs)[:, :n].reshape(b, k, 2)
    return torch.einsum("nkia,nka->nki", bases, x)


def _exact(*inputs: torch.Tensor, rho: float) -> BatchResult:
    """``solve_batch`` (relaxed) on detached inputs (com, mass, μ, tool point, tool force,
    contact points, mask, gravity) as torch tensors on their device: numpy on the CPU (its
    per-call overhead is ~4× lower at training batch sizes), the torch backend elsewhere."""
    on_cpu = inputs[0].device.type == "cpu"
    arrays = [x.detach().numpy() if on_cpu else x.detach() for x in inputs]
    r = solve_batch(*arrays[:7], gravity=arrays[7], relaxed=True, rho=rho)
    if not on_cpu:
        return r
    return BatchResult(*(torch.from_numpy(np.asarray(x)) for x in dataclasses.astuple(r)))


def solve_relaxed(
    com: torch.Tensor,
    mass: torch.Tensor,
    mu: torch.Tensor,
    tool_point: torch.Tensor,
    tool_force: torch.Tensor,
    contact_points: torch.Tensor,
    mask: torch.Tensor,
    *,
    gravity: torch.Tensor | float = GRAVITY,
    rho: float = RHO,
) -> DiffResult:
    """Relaxed Contact QP (eq. 8) of B instances with gradients (see the module doc).

    com, tool_point, tool_force: (B, 2) [m, m, N] world frame (x along the table, z up);
    mass (B,) kg; mu (B,); contact_points (B, Kmax, 2) m, Kmax ≤ 5, with mask (B, Kmax)
    bool of active contacts; gravity scalar or (B,) m/s². Any float dtype; computed in
    float64. The mode comes from ``solve_batch`` on the detached inputs (on their device).
    """
    f64 = torch.float64
    pts = contact_points.to(f64)
    if pts.ndim != 3 or pts.shape[-1] != 2 or pts.shape[1] > MAX_CONTACTS:
        raise ValueError(f"contact_points must be (B, K<={MAX_CONTACTS}, 2), got {pts.shape}")
    b, kmax = pts.shape[:2]
    mask = mask.to(torch.bool).reshape(b, kmax)
    com, tp, ft = (x.to(f64).reshape(b, 2) for x in (com, tool_point, tool_force))
    mass, mu = (x.to(f64).expand(b) if x.ndim == 0 else x.to(f64) for x in (mass, mu))
    grav = torch.as_tensor(gravity, dtype=f64, device=pts.device).expand(b)
    with torch.no_grad():
        exact = _exact(com, mass, mu, tp, ft, pts, mask, grav, rho=rho)
        mg = mass.detach() * grav
        scale = 1.0 + mg.abs() + torch.linalg.vector_norm(ft.detach(), dim=-1)
        mode = read_modes(exact.forces, mu.detach(), mask, scale)
        ok = exact.status == int(Status.OPTIMAL)
        mode = torch.where(ok[:, None], mode, SEPARATED)

    # rows not differentiated get benign inputs, so no NaN reaches the backward pass
    def safe(x: torch.Tensor, value: float) -> torch.Tensor:
        cond = ok.reshape(b, *([1] * (x.ndim - 1)))
        return torch.where(cond, x, torch.full_like(x, value).detach())

    com_s, tp_s, ft_s, mu_s = safe(com, 0.0), safe(tp, 0.0), safe(ft, 0.0), safe(mu, 0.0)
    mg_s = safe(mass, 0.0) * safe(grav, 0.0)
    pts_s = torch.where((mask & ok[:, None])[..., None], pts, torch.zeros_like(pts).detach())
    d = pts_s - tp_s[:, None, :]
    arms = torch.stack([-d[..., 1], d[..., 0]], -1)
    u = torch.stack([-ft_s[:, 0], mg_s - ft_s[:, 1]], -1)
    beta = -(tp_s[:, 0] - com_s[:, 0]) * mg_s
    bases, pinned = mode_bases(mode, mu_s)
    forces = _kkt_solve(bases, pinned, arms, u, beta, rho)
    exact_f = torch.nan_to_num(exact.forces)
    with torch.no_grad():
        mismatch = (forces - exact_f).abs().amax((-1, -2))
        diff = ok & (mismatch <= CONSISTENCY_TOL * scale)
    forces = torch.where(diff[:, None, None], forces, exact_f)
    weight = torch.stack([torch.zeros_like(mg_s), mg_s], -1)
    fhat = torch.where(diff[:, None], weight - forces.sum(1), exact.tool_force_hat)
    return DiffResult(forces, fhat, exact.status, mode, diff, mismatch)
