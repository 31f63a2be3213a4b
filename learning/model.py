"""The learned model (paper Sec. IV-A): encoder E, latent dynamics D, heads M and T, plus
the MLP env-force baseline head. All inputs and outputs are normalized gripper-frame
quantities (`learning.data`).

Shapes (B batch, K steps, N cloud points, V = MAX_VERTICES):
    E(cloud (B, N, 3), vertices (B, V, 4), mask (B, V), globals (B, 4)) → l (B, L)
    D(l (B, L), a (B, 3)) → l' (B, L), residual: l' = l + MLP([l, a])
    M(l) → Δ block pose (B, 3): Δx, Δz (gripper frame at the previous step), Δθ
    T(l) → (B, 4): tool point (2), tool force (2), gripper frame of the step
    F(l) → (B, V, 2): MLP baseline ground forces at the V candidate vertices
Planar motion, so the axis-angle Δ rotation is the single angle Δθ about y.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from learning.data import GLOBAL_FEATURES, OBSERVATION_DIMS, OBSERVATION_KEYS, VERTEX_FEATURES
from sims.scene import MAX_VERTICES

ACTION_SIZE = 3
DELTA_SIZE = 3
TOOL_SIZE = 4


def mlp(sizes: Sequence[int], act: type[nn.Module] = nn.SiLU) -> nn.Sequential:
    """Linear layers of the given sizes with `act` between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(act())
    return nn.Sequential(*layers)


SPARSE_BACKWARD_MIN_POINTS = 32
"""Point sets at least this large run their last layer and max-pool as `_LinearMax`. Its
backward moves B·O rows of I floats where the dense one multiplies (B, P, O) by (O, I): it
pays for many points (256-point clouds: ×1.6 faster PointNet step, 64: ×1.1, on one CPU
thread) and costs for few (the 5 block vertices: ×5 slower), so small sets keep amax."""


class _LinearMax(torch.autograd.Function):
    """max over points (dim 1) of a Linear layer's output, masked points left out:
    forward(h (B, P, I), weight (O, I), bias (O,), mask (B, P) bool or None) → (B, O).

    The same function and gradients as `linear` then `amax` (up to float rounding; at tied
    maxima amax splits the gradient among the tied points, this gives it to one — the
    parameter gradient is the same, tied points carrying the same features), with the
    backward the max allows: only each channel's winning point receives gradient, so the
    layer's backward reads and writes B·O rows of h (index_select, index_add_) instead of
    multiplying dense (B, P, O) gradients. On CUDA index_add_ adds with atomics, so a GPU
    run is not bitwise repeatable (a CPU run is)."""

    @staticmethod
    def forward(
        ctx: Any,
        h: torch.Tensor,
        weight: torch.Tensor,
        bias: torch.Tensor,
        mask: torch.Tensor | None,
    ) -> torch.Tensor:
        out = nn.functional.linear(h, weight, bias)
        if mask is not None:
            out = out.masked_fill(~mask[..., None], float("-inf"))
        values, winner = out.max(dim=1)  # (B, O): the point that sets each channel
        ctx.save_for_backward(h, weight, winner)
        return values

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        h, weight, winner = ctx.saved_tensors
        b, p, i = h.shape
        o = weight.shape[0]
        rows = (winner + p * torch.arange(b, device=h.device)[:, None]).reshape(-1)  # (B·O,)
        chosen = h.reshape(b * p, i).index_select(0, rows).view(b, o, i)  # h at each max
        grad_weight = torch.einsum("bo,boi->oi", grad.to(chosen.dtype), chosen)
        grad_h = None
        if ctx.needs_input_grad[0]:
            src = (grad[..., None] * weight).to(h.dtype).reshape(b * o, i)
            grad_h = torch.zeros_like(h).view(b * p, i).index_add_(0, rows, src).view(b, p, i)
        return grad_h, grad_weight, grad.sum(0), None


class PointNet(nn.Module):
    """Shared per-point MLP (ReLU) then a max-pool over points; masked points are ignored.

    forward(points (B, P, C), mask (B, P) bool or None) → (B, widths[-1]). With P ≥
    SPARSE_BACKWARD_MIN_POINTS the last layer and the max-pool run as one (`_LinearMax`:
    same values and gradients, a cheaper backward)."""

    def __init__(self, in_dim: int, widths: Sequence[int]):
        super().__init__()
        self.point_mlp = mlp([in_dim, *widths], nn.ReLU)
        self.out_dim = int(widths[-1])

    def forward(self, points: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        if points.shape[-2] >= SPARSE_BACKWARD_MIN_POINTS and points.dim() == 3:
            last = self.point_mlp[-1]
            h = self.point_mlp[:-1](points)
            return _LinearMax.apply(h, last.weight, last.bias, mask)
        h = self.point_mlp(points)
        if mask is not None:
            h = h.masked_fill(~mask[..., None], float("-inf"))
        return h.amax(dim=-2)


class Encoder(nn.Module):
    """E: PointNet(tool cloud) ⊕ PointNet(block vertices + contact) ⊕ (mass, μ, gravity)
    → MLP → latent l."""

    def __init__(
        self, latent: int, point_widths: Sequence[int], vertex_widths: Sequence[int], hidden: int
    ):
        super().__init__()
        self.cloud = PointNet(3, point_widths)
        self.vertices = PointNet(VERTEX_FEATURES, vertex_widths)
        fused = self.cloud.out_dim + self.vertices.out_dim + GLOBAL_FEATURES
        self.fuse = mlp([fused, hidden, hidden, latent])

    def forward(
        self,
        cloud: torch.Tensor,
        vertices: torch.Tensor,
        mask: torch.Tensor,
        globals_: torch.Tensor,
    ) -> torch.Tensor:
        f = torch.cat([self.cloud(cloud), self.vertices(vertices, mask), globals_], -1)
        return self.fuse(f)


class Dynamics(nn.Module):
    """D: l_{t+1} = l_t + MLP([l_t, a_t])."""

    def __init__(self, latent: int, hidden: int):
        super().__init__()
        self.net = mlp([latent + ACTION_SIZE, hidden, hidden, latent])

    def forward(self, latent: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return latent + self.net(torch.cat([latent, action], -1))


class DRCModel(nn.Module):
    """The full learned module. `rollout` gives every head's output over a horizon."""

    def __init__(
        self,
        latent_size: int = 64,
        point_widths: Sequence[int] = (64, 128, 256),
        vertex_widths: Sequence[int] = (64, 128),
        hidden: int = 256,
        head_hidden: int = 128,
    ):
        super().__init__()
        self.encoder = Encoder(latent_size, point_widths, vertex_widths, hidden)
        self.dynamics = Dynamics(latent_size, hidden)
        self.motion = mlp([latent_size, head_hidden, head_hidden, DELTA_SIZE])
        self.tool = mlp([latent_size, head_hidden, head_hidden, TOOL_SIZE])
        self.env_mlp = mlp([latent_size, head_hidden, head_hidden, MAX_VERTICES * 2])

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Encode the observations `obs[k]` (k in OBSERVATION_KEYS; other keys are ignored)
        of any leading shape: cloud (..., N, 3), vertices (..., V, 4), vertex_mask (..., V),
        globals (..., 4) → latents (..., L)."""
        flat = [
            obs[k].reshape(-1, *obs[k].shape[obs[k].dim() - d :])
            for k, d in OBSERVATION_DIMS.items()
        ]
        return self.encoder(*flat).reshape(*obs["cloud"].shape[:-2], -1)

    def rollout(self, latent0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Latents (B, K+1, L) from l_0 (B, L) and actions (B, K, 3)."""
        latents = [latent0]
        for k in range(actions.shape[1]):
            latents.append(self.dynamics(latents[-1], actions[:, k]))
        return torch.stack(latents, 1)

    def heads(self, latents: torch.Tensor, detach_env: bool = True) -> dict[str, torch.Tensor]:
        """Head outputs for latents (..., L): delta (..., 3), tool (..., 4), env (..., V, 2)."""
        env_in = latents.detach() if detach_env else latents
        return {
            "delta": self.motion(latents),
            "tool": self.tool(latents),
            "env": self.env_mlp(env_in).reshape(*latents.shape[:-1], MAX_VERTICES, 2),
        }

    def forward(
        self, obs: dict[str, torch.Tensor], detach_env: bool = True
    ) -> dict[str, torch.Tensor]:
        """Predict from the first observation of each window and its actions.

        obs: cloud (B, K+1, N, 3), vertices (B, K+1, V, 4), vertex_mask (B, K+1, V), globals
        (B, K+1, 4), action (B, K+1, 3) (only steps 0..K−1 used). Only step 0's observation
        is encoded. Returns latents (B, K+1, L) and the heads' outputs per step."""
        l0 = self.encode({k: obs[k][:, 0] for k in OBSERVATION_KEYS})
        latents = self.rollout(l0, obs["action"][:, :-1])
        return {"latents": latents, **self.heads(latents, detach_env)}


def build_model(cfg: Any) -> DRCModel:
    """A DRCModel sized by a TrainConfig (or its dict)."""
    get = cfg.get if isinstance(cfg, dict) else lambda k: getattr(cfg, k)
    return DRCModel(
        get("latent_size"),
        tuple(get("point_widths")),
        tuple(get("vertex_widths")),
        get("hidden"),
        get("head_hidden"),
    )
