"""Training losses (paper Sec. IV-A-2) on normalized gripper-frame quantities.

For a window of K transitions with encoded observations l*_0..l*_K = E(o_0..o_K),
l_0 = l*_0 and l_k = D(l_{k−1}, a_{k−1}):
    L_pred   = Σ_{k=1..K} ‖Δq*_k − M(l_k)‖² + Σ_{k=0..K} α‖p*_k − p_k‖² + β‖f*_k − f_k‖²
    L_latent = Σ_{k=1..K} γ‖sg(l*_k) − l_k‖² + Σ_{k=0..K} ζ‖l_k‖₂
    L_env    = Σ_{k=0..K} Σ_{valid v} ‖F*_{k,v} − F_{k,v}‖²   (MLP baseline head only)
    L_cqp    = Σ_{k=0..K} Σ_{valid v} ‖F*_{k,v} − CQP_v(k)‖²  (`env_cqp_loss`; weight
               `env_cqp_weight`, 0 by default: the paper's training)
Δq*_k is the block's motion over transition k−1 → k; every term is a mean over the batch
of the sum over the horizon, each component standardized by the training statistics (so
α, β weigh unit-variance quantities, as the paper's raw m/N sums would not). sg = stop
gradient on the encoded future targets unless `latent_target_grad`.

A batch is grouped (`learning.batches.DeviceWindows.batch`): the encoder runs once over the
batch's distinct observations and each window gathers its l*_0..l*_K from them. The loss is
the same function of the parameters as encoding every window's observations on its own:
with sg, an observation's latent gets gradient only where it is some window's l_0 (summed
over those windows); with `latent_target_grad` also where it is a target — the per-window
terms, summed before the encoder's backward instead of after it.
"""

from __future__ import annotations

import math
from typing import Any

import torch

from learning.data import Normalizer
from learning.model import DRCModel

MM_PER_M = 1e3
DEG_PER_RAD = 180.0 / math.pi


def physical_scales(norm: Normalizer, device: torch.device | str) -> dict[str, torch.Tensor]:
    """Per-component scales that turn normalized errors back into SI units, and under
    `mean_<key>` the centres that turn normalized predictions back (`env_cqp_loss`)."""
    keys = ("delta", "tool_point", "tool_force", "env_force")
    out = {k: torch.as_tensor(norm.scale[k], dtype=torch.float32, device=device) for k in keys}
    for k in keys:
        out[f"mean_{k}"] = torch.as_tensor(norm.mean[k], dtype=torch.float32, device=device)
    return out


def compute_losses(
    model: DRCModel,
    batch: dict[str, torch.Tensor],
    cfg: Any,
    scales: dict[str, torch.Tensor] | None = None,
    env_cqp_weight: float | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Total loss and its parts for a grouped batch of B windows (`DeviceWindows.batch`:
    observations (U, ...) of the distinct steps, index (B, K+1) into them, per-window
    action, delta, tool, env (B, K+1, ...)).

    The env-force loss through the CQP (`env_cqp_loss`) is added with weight
    `env_cqp_weight` (None: `cfg.env_cqp_weight`; a warm-up passes the step's weight, see
    `env_cqp_weight_at`) and needs `scales` and the batch's CQP_KEYS; at weight 0 it is
    not computed and its parts are zero.

    With `scales` (from `physical_scales`) the parts also hold per-head errors in physical
    units averaged over the window's steps: delta_pos_mm, delta_rot_deg (per transition),
    tool_point_mm, tool_force_n, env_mlp_n (per valid vertex)."""
    index = batch["index"]  # (B, K+1) rows of the distinct observations
    k1 = index.shape[1]
    encoded = model.encode(batch)[index]  # (U, L) once, gathered to (B, K+1, L)
    latents = model.rollout(encoded[:, 0], batch["action"][:, : k1 - 1])
    out = model.heads(latents, detach_env=cfg.env_mlp_detach)

    d_err = out["delta"][:, 1:] - batch["delta"][:, :-1]  # (B, K, 3)
    t_err = out["tool"] - batch["tool"]  # (B, K+1, 4)
    loss_delta = d_err.pow(2).sum(-1).sum(1).mean()
    loss_point = t_err[..., :2].pow(2).sum(-1).sum(1).mean()
    loss_force = t_err[..., 2:].pow(2).sum(-1).sum(1).mean()
    loss_pred = loss_delta + cfg.alpha * loss_point + cfg.beta * loss_force

    target = encoded[:, 1:] if cfg.latent_target_grad else encoded[:, 1:].detach()
    loss_consistency = (target - latents[:, 1:]).pow(2).sum(-1).sum(1).mean()
    loss_norm = latents.norm(dim=-1).sum(1).mean()
    loss_latent = cfg.gamma * loss_consistency + cfg.zeta * loss_norm

    valid = batch["vertex_mask"][index]  # (B, K+1, V)
    mask = valid[..., None].to(out["env"].dtype)
    e_err = (out["env"] - batch["env"]) * mask
    loss_env = e_err.pow(2).sum((-1, -2)).sum(1).mean()

    total = loss_pred + loss_latent + cfg.env_mlp_weight * loss_env
    cqp_weight = cfg.env_cqp_weight if env_cqp_weight is None else env_cqp_weight
    cqp_parts = env_cqp_loss(out, batch, cfg, scales) if cqp_weight else {}
    if cqp_parts:
        total = total + cqp_weight * cqp_parts["loss_env_cqp"]
    parts = {
        "loss": total.detach(),
        "loss_pred": loss_pred,
        "loss_latent": loss_latent,
        "loss_env_mlp": loss_env,
        "loss_delta": loss_delta,
        "loss_tool_point": loss_point,
        "loss_tool_force": loss_force,
        "loss_consistency": loss_consistency,
        "loss_latent_norm": loss_norm,
        **{k: cqp_parts.get(k, torch.zeros_like(loss_norm)) for k in CQP_PARTS},
    }
    parts = {k: v.detach() for k, v in parts.items()}
    if scales is not None:
        with torch.no_grad():
            d = d_err * scales["delta"]
            t = t_err.detach()
            parts["delta_pos_mm"] = d[..., :2].norm(dim=-1).mean() * MM_PER_M
            parts["delta_rot_deg"] = d[..., 2].abs().mean() * DEG_PER_RAD
            parts["tool_point_mm"] = (t[..., :2] * scales["tool_point"]).norm(
                dim=-1
            ).mean() * MM_PER_M
            parts["tool_force_n"] = (t[..., 2:] * scales["tool_force"]).norm(dim=-1).mean()
            v = (e_err.detach() * scales["env_force"]).norm(dim=-1)  # (B, K+1, V)
            parts["env_mlp_n"] = v.sum() / valid.sum().clamp(min=1)
    return total, parts


CQP_PARTS = ("loss_env_cqp", "env_cqp_n", "cqp_skipped")
"""Parts `env_cqp_loss` adds (zeros when it is off): the loss, the per-vertex error in N
(as `drc evaluate`'s env force by CQP) and the share of CQP instances left out of it."""


def env_cqp_weight_at(step: int, cfg: Any) -> float:
    """The env-CQP loss weight at optimizer step `step`: `env_cqp_weight`, ramped linearly
    from 0 over the first `env_cqp_warmup_steps` steps."""
    if not cfg.env_cqp_weight or not cfg.env_cqp_warmup_steps:
        return cfg.env_cqp_weight
    return cfg.env_cqp_weight * min(1.0, step / cfg.env_cqp_warmup_steps)


def _rotate(theta: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Vectors v (..., 2) rotated by θ (...) (x along the table, z up, θ counter-clockwise)."""
    c, s = torch.cos(theta), torch.sin(theta)
    return torch.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def _denorm(x: torch.Tensor, scales: dict[str, torch.Tensor], key: str) -> torch.Tensor:
    return x.double() * scales[key].double() + scales[f"mean_{key}"].double()


def cqp_inputs(
    out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor], cfg: Any, scales: dict
) -> dict[str, torch.Tensor]:
    """The relaxed CQP's inputs at every step k = 0..K of the windows, as `drc evaluate`
    feeds it (`learning.evaluate.predict_windows`, `compute_errors`); float64, world frame,
    SI. Gripper poses commanded from the tracked one at step 0 (ee (B, K+1, 3)); block
    poses = the tracked pose at step 0 with the predicted Δ composed on, detached (the
    pose's own loss trains it): com (B, K+1, 2), vertices (B, K+1, V, 2), contact
    (B, K+1, V) = valid vertices within `contact_height` of the ground; the predicted tool
    point and force (head T, with gradients) in the world: tool_point, tool_force
    (B, K+1, 2)."""
    f64 = torch.float64
    tool, delta = out["tool"], out["delta"].detach()  # (B, K+1, 4), (B, K+1, 3)
    k1 = tool.shape[1]
    act = torch.cumsum(batch["action_world"][:, : k1 - 1].to(f64), 1)
    ee0 = batch["ee_pose"][:, :1].to(f64)
    ee = torch.cat([ee0, ee0 + act], 1)
    d = _denorm(delta[:, 1:], scales, "delta")
    step_xz = _rotate(ee[:, :-1, 2], d[..., :2])
    pose0 = batch["block_pose"][:, :1].to(f64)
    zero = torch.zeros_like(pose0[..., :2])
    com = pose0[..., :2] + torch.cumsum(torch.cat([zero, step_xz], 1), 1)
    theta = pose0[..., 2] + torch.cumsum(torch.cat([zero[..., 0], d[..., 2]], 1), 1)
    verts = _rotate(theta[..., None], batch["vertices_body"].to(f64)) + com[..., None, :]
    valid = batch["vertex_mask"][batch["index"]].to(torch.bool)  # (B, K+1, V)
    contact = (verts[..., 1] <= cfg.contact_height) & valid
    point = _rotate(ee[..., 2], _denorm(tool[..., :2], scales, "tool_point")) + ee[..., :2]
    force = _rotate(ee[..., 2], _denorm(tool[..., 2:], scales, "tool_force"))
    return {
        "ee": ee,
        "com": com,
        "vertices": verts,
        "contact": contact,
        "tool_point": point,
        "tool_force": force,
    }


def env_cqp_loss(
    out: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    cfg: Any,
    scales: dict[str, torch.Tensor] | None,
) -> dict[str, torch.Tensor]:
    """Env-force loss through the relaxed CQP (ρ = contactqp.RHO) on `cqp_inputs`: the
    CQP's ground forces (`contactqp.differentiable.solve_relaxed`) against the labelled
    ones per valid vertex (zero force off the predicted contacts), the error rotated into
    the step's gripper frame and standardized by the env-force scale, as the MLP head's
    L_env: L_cqp = mean over windows of Σ_{k=0..K} Σ_v ‖·‖². Instances the CQP does not
    differentiate (infeasible or invalid, `DiffResult.differentiable`) are left out;
    `cqp_skipped` is their share. `env_cqp_n`: ‖CQP_v − F*_v‖ (N) pooled over the vertices
    in contact in the label or the prediction, every instance's answer included (as
    `drc evaluate`, which averages per step first). Needs the batch's CQP_KEYS (world
    frame, SI) and `scales` (`physical_scales`)."""
    from contactqp import RHO
    from contactqp.differentiable import solve_relaxed

    if scales is None or "mean_delta" not in scales:
        raise ValueError("env_cqp_loss needs physical_scales (scales and their means)")
    b, k1 = out["tool"].shape[:2]
    n = b * k1
    with torch.autocast(out["tool"].device.type, enabled=False):
        x = cqp_inputs(out, batch, cfg, scales)
        res = solve_relaxed(
            x["com"].reshape(n, 2),
            batch["mass"].reshape(n),
            batch["mu"].reshape(n),
            x["tool_point"].reshape(n, 2),
            x["tool_force"].reshape(n, 2),
            x["vertices"].reshape(n, -1, 2),
            x["contact"].reshape(n, -1),
            gravity=batch["gravity"].reshape(n).double(),
            rho=RHO,
        )
        used = res.differentiable.reshape(b, k1)
        valid = batch["vertex_mask"][batch["index"]].to(torch.bool)
        err = (res.forces.reshape(b, k1, -1, 2) - batch["env_force"].double()) * valid[..., None]
        err_ee = _rotate(-x["ee"][..., 2, None], err) / scales["env_force"].double()
        loss = (err_ee.pow(2).sum((-1, -2)) * used).sum(1).mean()
        with torch.no_grad():
            union = (x["contact"] | batch["vertex_contact"].to(torch.bool)) & valid
            norms = torch.linalg.vector_norm(err.detach(), dim=-1) * union
            env_n = norms.sum() / union.sum().clamp(min=1)
            skipped = 1.0 - used.double().mean()
    return {
        "loss_env_cqp": loss.float(),
        "env_cqp_n": env_n.float(),
        "cqp_skipped": skipped.float(),
    }
