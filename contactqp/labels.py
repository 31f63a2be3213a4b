"""The "labels floor": the Contact QP run on ground-truth labels.

With the true block pose, tool point and tool force, the CQP's ground forces differ from
the simulator's labelled ones only through the CQP's modelling assumptions (quasi-static
balance, minimum-norm squeeze forces, the ρ trade-off) and label dynamics. This error is
the floor under any learned pipeline's env-force error; ``drc cqp DATASET`` reports it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .batched import solve_batch
from .common import GRAVITY, RHO, Status
from .jacobians import to_world


def labels_floor(
    block_pose: ArrayLike,
    vertices_body: ArrayLike,
    vertex_contact: ArrayLike,
    tool_point: ArrayLike,
    tool_force: ArrayLike,
    env_force: ArrayLike,
    mass: ArrayLike,
    mu: ArrayLike,
    *,
    com_body: ArrayLike = (0.0, 0.0),
    gravity: float = GRAVITY,
    relaxed: bool = True,
    rho: float = RHO,
) -> dict[str, Any]:
    """CQP on labels of T steps (one or many episodes stacked) vs the labelled env forces.

    block_pose (T, 3): world pose (x, z, θ) of the block frame (the schema's CoM pose when
    com_body = 0); vertices_body (T, V, 2) or (V, 2): polygon vertices in the block frame;
    com_body (2,) or (T, 2): CoM in the block frame; vertex_contact (T, V) bool;
    tool_point, tool_force (T, 2) world; env_force (T, V, 2) labelled ground forces (N);
    mass, mu: scalar or (T,). V ≤ 5.

    Returns forces (T, V, 2), tool_force_hat (T, 2), status (T,), residual (T, 3),
    vertex_error (T, V) = ‖f_cqp − f_label‖ per vertex (N), net_error (T,) = ‖Σ f_cqp −
    Σ f_label‖ (N), and a summary dict (mean/median/p90 of the per-step mean vertex error
    over contact vertices, net error mean, fraction infeasible).
    """
    pose = np.asarray(block_pose, float)
    t = pose.shape[0]
    verts = np.broadcast_to(np.asarray(vertices_body, float), (t, *np.shape(vertices_body)[-2:]))
    contact = np.asarray(vertex_contact, bool)
    com_b = np.broadcast_to(np.asarray(com_body, float), (t, 2))
    com = to_world(pose, com_b[:, None, :])[:, 0]
    pts = to_world(pose, verts)
    r = solve_batch(
        com,
        mass,
        mu,
        tool_point,
        tool_force,
        pts,
        contact,
        gravity=gravity,
        relaxed=relaxed,
        rho=rho,
    )
    gt = np.where(contact[..., None], np.asarray(env_force, float), 0.0)
    vertex_error = np.linalg.norm(r.forces - gt, axis=-1)
    net_error = np.linalg.norm(r.forces.sum(1) - gt.sum(1), axis=-1)
    n_c = contact.sum(1)
    step_error = np.where(n_c > 0, (vertex_error * contact).sum(1) / np.maximum(n_c, 1), 0.0)
    ok = r.status != Status.INVALID_INPUT
    se = step_error[ok] if ok.any() else np.zeros(1)
    summary = {
        "steps": int(t),
        "vertex_error_mean": float(se.mean()),
        "vertex_error_median": float(np.median(se)),
        "vertex_error_p90": float(np.percentile(se, 90)),
        "net_error_mean": float(net_error[ok].mean()) if ok.any() else 0.0,
        "infeasible_fraction": float((r.status == Status.INFEASIBLE).mean()),
        "invalid_steps": int((~ok).sum()),
    }
    return {
        "forces": r.forces,
        "tool_force_hat": r.tool_force_hat,
        "status": r.status,
        "residual": r.residual,
        "vertex_error": vertex_error,
        "net_error": net_error,
        "summary": summary,
    }
