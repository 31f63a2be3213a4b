"""A small synthetic-but-valid dataset of a known motion, written through the real store
(`sims.store.write_shard` + `assemble_manifest`), for tests and benchmarks.

Episodes are sampled with the real scene sampler (`sims.scene.sample_episode`: shapes,
masses, μ, scripted actions); the gripper follows the actions exactly and the block
translates along the table by the gripper's x motion (a quasi-static slide). Labels are
quasi-statically balanced: the tool pushes with μ·m·g along +x at the centre of its +x
face (lowered where the block would tip), and the two ground vertices carry the normal
and friction forces that balance force and moment. The cloud is a fixed pattern of points
on the tool's surface in the gripper frame. No simulator is involved.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from sims.config import GenerationConfig
from sims.episode import EpisodeResult
from sims.frames import cross2, transform_points
from sims.labels import balance_residual
from sims.scene import MAX_VERTICES, sample_episode
from sims.schema import SCHEMA_VERSION, empty_steps, validate_steps
from sims.store import assemble_manifest, config_digest, shard_name, write_shard

GROUND_EPS = 1e-9
"""m: a vertex at or below this height rests on the ground."""
MIN_NORMAL_SHARE = 0.1
"""Least share of the weight on the back ground vertex (sets the highest push point)."""
CLOUD_NOISE = 1e-4
"""m: std of the Gaussian noise on the synthetic cloud."""


def synthetic_steps(
    spec: Any, num_steps: int, cloud_points: int, rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """Schema step arrays (num_steps, ...) of a known slide for one EpisodeSpec."""
    n = min(num_steps, spec.actions.shape[0] + 1)
    st = empty_steps(n, cloud_points)
    actions = spec.actions[: n - 1]
    ee = np.vstack([spec.ee_pose0, spec.ee_pose0 + np.cumsum(actions, 0)])
    block = np.tile(spec.block_pose0, (n, 1))
    block[1:, 0] += np.cumsum(actions[:, 0])
    a, g, m, mu = spec.tool.size, spec.gravity, spec.mass, spec.mu_ground
    nv = spec.num_vertices
    # Fixed cloud pattern on the tool's faces (gripper frame: x, z; y across the depth).
    u = np.random.default_rng(spec.seed).uniform(-0.5, 0.5, (cloud_points, 3)) * a
    face = np.arange(cloud_points) % 3
    u[face == 0, 0] = a / 2
    u[face == 1, 2] = -a / 2
    u[face == 2, 1] = -a / 2
    local = np.stack([u[:, 0], u[:, 1], u[:, 2] - a / 2], -1)
    for t in range(n):
        v_world = transform_points(block[t], spec.vertices)
        contact = v_world[:, 1] <= v_world[:, 1].min() + GROUND_EPS
        point = transform_points(ee[t], np.array([[0.0, -a]]))[0]  # contact face centre
        f_tool = np.array([mu * m * g, 0.0])
        com = block[t, :2]
        idx = np.flatnonzero(contact)
        env = np.zeros((nv, 2))
        # Two ground vertices (back, front along +x): vertical and moment balance with
        # friction −μN on each; moment of (−μN, N) at r about the CoM is N (r_x + μ r_z).
        idx = idx[np.argsort(v_world[idx, 0])][[0, -1]]
        r = v_world[idx] - com
        lever = r[:, 0] + mu * r[:, 1]
        # Push no higher than keeps MIN_NORMAL_SHARE of the weight on the back vertex
        # (the block would tip otherwise): τ_tool = −(p_z − c_z) μ m g.
        share = np.array([MIN_NORMAL_SHARE, 1 - MIN_NORMAL_SHARE])
        z_max = com[1] + (share @ lever) / mu
        point[1] = min(point[1], z_max)
        tau_tool = cross2(point - com, f_tool)
        A = np.array([[1.0, 1.0], lever])
        normal = np.linalg.solve(A, np.array([m * g, -tau_tool]))
        env[idx[0]] = [-mu * normal[0], normal[0]]
        env[idx[1]] = [-mu * normal[1], normal[1]]
        wrench = np.array([*f_tool, tau_tool])
        cloud = transform_points(ee[t], local[:, [0, 2]])
        st["time"][t] = spec.timing.settle_time + t * spec.timing.control_period
        st["ee_pose"][t] = ee[t]
        st["block_pose"][t] = block[t]
        st["vertex_contact"][t, :nv] = contact
        st["env_force"][t, :nv] = env
        st["tool_force"][t] = f_tool
        st["tool_point"][t] = point
        st["tool_wrench"][t] = wrench
        st["tool_in_contact"][t] = True
        st["tool_cloud"][t] = np.stack([cloud[:, 0], local[:, 1], cloud[:, 1]], -1) + rng.normal(
            0.0, CLOUD_NOISE, (cloud_points, 3)
        )
        st["balance_residual"][t] = balance_residual(m, g, block[t], wrench, v_world, env)
    st["action"][: n - 1] = actions
    st["tool_cloud"] = st["tool_cloud"].astype(np.float32)
    assert MAX_VERTICES >= nv
    validate_steps(st, nv, cloud_points)
    return st


def write_synthetic_dataset(
    root: str | Path,
    episodes: int = 8,
    num_steps: int = 10,
    cloud_points: int = 32,
    seed: int = 0,
    episodes_per_shard: int = 4,
) -> Path:
    """Write a synthetic dataset at `root` (meta/info.json + data/shard-*.h5); returns root."""
    root = Path(root)
    cfg = GenerationConfig.model_validate(
        {
            "seed": seed,
            "camera": {"points": cloud_points},
            "generate": {
                "episodes": episodes,
                "episodes_per_shard": episodes_per_shard,
                "out": str(root),
                "workers": 1,
            },
        }
    )
    digest = config_digest(cfg.model_dump(mode="json"))
    rng = np.random.default_rng(seed)
    num_shards = -(-episodes // episodes_per_shard)
    for k in range(num_shards):
        results = []
        for i in range(k * episodes_per_shard, min((k + 1) * episodes_per_shard, episodes)):
            spec = sample_episode(cfg, i)
            steps = synthetic_steps(spec, num_steps, cloud_points, rng)
            meta = {
                "schema_version": SCHEMA_VERSION,
                "backend": "synthetic",
                "backend_versions": {},
                **spec.to_metadata(),
                "num_vertices": spec.num_vertices,
                "status": "ok",
                "reason": "",
                "num_steps": len(steps["time"]),
            }
            results.append(EpisodeResult(spec, "ok", "", steps, meta))
        write_shard(root / "data" / shard_name(k), k, digest, results)
    base = {
        "backend": "synthetic",
        "backend_versions": {},
        "config": cfg.model_dump(mode="json"),
        "config_digest": digest,
        "seed": seed,
    }
    assemble_manifest(root, base, num_shards)
    return root
