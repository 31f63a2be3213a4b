"""A checkpoint's one-step predictions along an episode, for drawing beside the labels.

For each transition t → t+1 whose observed step t has the tool in contact (the transitions
the model learns from), the model sees step t and the executed action[t]
(`learning.predict.observation_inputs` / `predict_one_step`) and predicts the block pose,
tool point and tool force at t+1; the relaxed CQP (`contactqp.solve_env_forces`)
turns them into ground forces at the polygon vertices within `contact_height` of the table
for the predicted pose. Arrays are indexed by the predicted step (t+1); rows without a
prediction (step 0, out-of-contact observations) are NaN / False.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sims.frames import transform_points
from sims.scene import MAX_VERTICES

PREDICTION_FIELDS = ("block_pose", "tool_point", "tool_force", "env_force", "env_contact")


def load_model(checkpoint: str | Path, device: str = "cpu") -> tuple[Any, Any, dict[str, Any]]:
    """(model in eval mode, Normalizer, checkpoint dict): `learning.checkpoint.load_model`,
    with a clear error when torch is missing."""
    try:
        import torch  # noqa: F401
    except ImportError as err:
        raise ImportError(f"--checkpoint needs torch: pip install 'drc[learning]' ({err})") from err
    from learning.checkpoint import load_model as load

    return load(checkpoint, device)


def predict_episode(
    model: Any,
    norm: Any,
    ckpt: dict[str, Any],
    metadata: dict[str, Any],
    steps: dict[str, np.ndarray],
    rho: float = 1e-3,
    contact_height: float = 0.0,
    device: str = "cpu",
) -> dict[str, np.ndarray]:
    """One-step predictions along one episode (see the module docstring). Returns, over the
    episode's T+1 steps: block_pose (T+1, 3), tool_point (T+1, 2) m, tool_force (T+1, 2) N,
    env_force (T+1, 5, 2) N (CQP), env_contact (T+1, 5) bool, infeasible (T+1,) bool and
    valid (T+1,) bool (the step has a prediction). contact_height 0: the checkpoint's."""
    from contactqp import solve_env_forces
    from learning.predict import observation_inputs, predict_one_step

    n = len(steps["time"])
    train_height = float(ckpt["train"]["contact_height"])
    height = contact_height or train_height
    out = {
        "block_pose": np.full((n, 3), np.nan),
        "tool_point": np.full((n, 2), np.nan),
        "tool_force": np.full((n, 2), np.nan),
        "env_force": np.full((n, MAX_VERTICES, 2), np.nan),
        "env_contact": np.zeros((n, MAX_VERTICES), bool),
        "infeasible": np.zeros(n, bool),
        "valid": np.zeros(n, bool),
    }
    observed = [t for t in range(n - 1) if bool(steps["tool_in_contact"][t])]
    if not observed:
        return out
    for t in observed:
        row = {k: v[t] for k, v in steps.items()}
        inputs = observation_inputs(metadata, row, norm, train_height)
        pred = predict_one_step(
            model,
            norm,
            inputs,
            row["ee_pose"],
            row["block_pose"],
            steps["action"][t][None],
            device,
        )
        for k in ("block_pose", "tool_point", "tool_force"):
            out[k][t + 1] = pred[k][0]
    rows = np.asarray(observed) + 1
    nv = int(metadata["num_vertices"])
    verts = np.zeros((MAX_VERTICES, 2))
    verts[:nv] = np.asarray(metadata["vertices"], float)
    pose = out["block_pose"][rows]
    world = transform_points(pose, np.broadcast_to(verts, (len(rows), MAX_VERTICES, 2)))
    contact = (world[..., 1] <= height) & (np.arange(MAX_VERTICES) < nv)
    full = np.ones(len(rows))
    forces, infeasible = solve_env_forces(
        pose[:, :2],
        float(metadata["mass"]) * full,
        float(metadata["mu_ground"]) * full,
        float(metadata.get("gravity", 9.81)) * full,
        out["tool_point"][rows],
        out["tool_force"][rows],
        world,
        contact,
        rho,
    )
    out["env_force"][rows] = forces * contact[..., None]
    out["env_contact"][rows] = contact
    out["infeasible"][rows] = infeasible
    out["valid"][rows] = True
    return out
