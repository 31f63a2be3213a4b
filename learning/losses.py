"""Training losses (paper Sec. IV-A-2) on normalized gripper-frame quantities.

For a window of K transitions with encoded observations l*_0..l*_K = E(o_0..o_K),
l_0 = l*_0 and l_k = D(l_{k−1}, a_{k−1}):
    L_pred   = Σ_{k=1..K} ‖Δq*_k − M(l_k)‖² + Σ_{k=0..K} α‖p*_k − p_k‖² + β‖f*_k − f_k‖²
    L_latent = Σ_{k=1..K} γ‖sg(l*_k) − l_k‖² + Σ_{k=0..K} ζ‖l_k‖₂
    L_env    = Σ_{k=0..K} Σ_{valid v} ‖F*_{k,v} − F_{k,v}‖²   (MLP baseline head only)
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
    """Per-component scales that turn normalized errors back into SI units."""
    return {
        k: torch.as_tensor(norm.scale[k], dtype=torch.float32, device=device)
        for k in ("delta", "tool_point", "tool_force", "env_force")
    }


def compute_losses(
    model: DRCModel,
    batch: dict[str, torch.Tensor],
    cfg: Any,
    scales: dict[str, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Total loss and its parts for a grouped batch of B windows (`DeviceWindows.batch`:
    observations (U, ...) of the distinct steps, index (B, K+1) into them, per-window
    action, delta, tool, env (B, K+1, ...)).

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
