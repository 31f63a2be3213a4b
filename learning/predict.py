"""Single-step prediction for control: encode the current observation once, then decode one
step for a batch of candidate actions (paper Sec. VI-C, "a single-action horizon").

The observation is built exactly as `learning.data.build_windows` builds a window's first
step (it is called on a one-step episode), and the outputs are the world-frame quantities
`learning.evaluate.predict_windows` gives at horizon step 1.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from learning.data import OBSERVATION_KEYS, Normalizer, build_windows
from sims.frames import rotate_vectors, transform_points
from sims.store import Episode


def observation_inputs(
    metadata: dict[str, Any], step: dict[str, np.ndarray], norm: Normalizer, contact_height: float
) -> dict[str, np.ndarray]:
    """Normalized model inputs of one observed step.

    metadata: the episode's metadata (vertices, num_vertices, mass, mu_ground, gravity, ...);
    step: one step's schema fields (world frame, unbatched: ee_pose (3,), tool_cloud (N, 3),
    ...); contact_height (m): the checkpoint's ground-contact tolerance. Returns cloud
    (N, 3), vertices (V, 4), vertex_mask (V,), globals (4,), as `build_windows` makes them."""
    steps = {k: np.asarray(v)[None] for k, v in step.items()}
    ws = build_windows([Episode(metadata, steps)], 1, norm, contact_height)
    return {k: ws.arrays[k][0] for k in OBSERVATION_KEYS}


def predict_one_step(
    model: Any,
    norm: Normalizer,
    inputs: dict[str, np.ndarray],
    ee_pose: np.ndarray,
    block_pose: np.ndarray,
    actions: np.ndarray,
    device: str = "cpu",
) -> dict[str, np.ndarray]:
    """One-step predictions for C candidate actions from one observation.

    inputs: `observation_inputs`; ee_pose, block_pose (3,): the observed gripper and block
    CoM poses (world); actions (C, 3): candidate gripper deltas (dx, dz, dθ), world frame.
    Returns float64 world-frame arrays: block_pose (C, 3), tool_point (C, 2) m, tool_force
    (C, 2) N (tool on block), ee_pose (C, 3) commanded gripper poses after the action."""
    import torch

    actions = np.asarray(actions, np.float64).reshape(-1, 3)
    ee = np.asarray(ee_pose, np.float64)
    block = np.asarray(block_pose, np.float64)
    # the action in the gripper frame at the observed step, as `ee_frame_labels` gives it
    a_ee = np.concatenate([rotate_vectors(-ee[2], actions[:, None, :2])[:, 0], actions[:, 2:]], -1)
    model.eval()
    with torch.no_grad():
        obs = {k: torch.as_tensor(inputs[k])[None].to(device) for k in OBSERVATION_KEYS}
        latent = model.encode(obs)
        act = torch.as_tensor(norm.norm("action", a_ee), dtype=torch.float32).to(device)
        nxt = model.dynamics(latent.expand(len(actions), -1), act)
        out = model.heads(nxt)
        delta = norm.denorm("delta", out["delta"].cpu().double().numpy())
        tool = out["tool"].cpu().double().numpy()
    point_ee = norm.denorm("tool_point", tool[:, :2])
    force_ee = norm.denorm("tool_force", tool[:, 2:])
    ee_next = ee[None] + actions
    pose = np.empty((len(actions), 3))
    pose[:, :2] = block[:2] + rotate_vectors(ee[2], delta[:, None, :2])[:, 0]
    pose[:, 2] = block[2] + delta[:, 2]
    return {
        "block_pose": pose,
        "tool_point": transform_points(ee_next, point_ee[:, None])[:, 0],
        "tool_force": rotate_vectors(ee_next[:, 2], force_ee[:, None])[:, 0],
        "ee_pose": ee_next,
    }
