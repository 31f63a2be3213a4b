"""Simulator agreement: the same scripted episodes (same seed, shape, parameters, actions) on
several backends, and how far their labels disagree.

Episode i is `sims.scene.sample_episode(cfg, i)` for every backend (the spec does not depend
on the backend), run through `sims.episode.run_episode` with one backend instance per
backend, sequentially. Per pair of backends (A, B) and per episode both kept, over the
control steps both have (t = 0 .. min(T_A, T_B)):

- block position difference ‖p_A − p_B‖ (mm) and rotation difference |θ_A − θ_B| (deg),
  per step (pooled: mean, median, max) and at the final common step;
- tool force difference ‖f_A − f_B‖ (N);
- env force difference Σ_v ‖f_A,v − f_B,v‖ over polygon vertices (N);
- fraction of steps whose tool contact state differs, and whose contact state differs at
  any vertex;
- steps each backend kept (episodes end early when the tool loses contact).
Everything is broken down by primitive, by shape and by (primitive, shape).
"""

from __future__ import annotations

import itertools
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from sims.config import GenerationConfig
from sims.jsonio import write_json, write_text
from sims.store import Dataset, backend_settings

PER_STEP = ("position_mm", "rotation_deg", "tool_force_n", "env_force_n")
"""Per-step differences, pooled over the steps of a group's episodes."""


def episode_differences(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, Any]:
    """Per-step differences of two backends' step arrays (schema fields) of one episode."""
    n = min(len(a["time"]), len(b["time"]))
    pa, pb = a["block_pose"][:n], b["block_pose"][:n]
    dtheta = (pa[:, 2] - pb[:, 2] + np.pi) % (2 * np.pi) - np.pi
    env = np.linalg.norm(a["env_force"][:n] - b["env_force"][:n], axis=-1).sum(-1)
    return {
        "common_steps": n,
        "steps_a": len(a["time"]),
        "steps_b": len(b["time"]),
        "position_mm": 1e3 * np.linalg.norm(pa[:, :2] - pb[:, :2], axis=-1),
        "rotation_deg": np.rad2deg(np.abs(dtheta)),
        "tool_force_n": np.linalg.norm(a["tool_force"][:n] - b["tool_force"][:n], axis=-1),
        "env_force_n": env,
        "tool_contact_differs": a["tool_in_contact"][:n] != b["tool_in_contact"][:n],
        "vertex_contact_differs": np.any(
            a["vertex_contact"][:n] != b["vertex_contact"][:n], axis=-1
        ),
    }


def _stats(x: np.ndarray) -> dict[str, float]:
    if len(x) == 0:
        return {"mean": float("nan"), "median": float("nan"), "max": float("nan")}
    return {"mean": float(np.mean(x)), "median": float(np.median(x)), "max": float(np.max(x))}


def summarize(diffs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Pooled statistics of a group of episodes' differences."""
    out: dict[str, Any] = {"episodes": len(diffs)}
    for key in PER_STEP:
        out[key] = _stats(np.concatenate([d[key] for d in diffs]) if diffs else np.zeros(0))
    out["final_position_mm"] = _stats(np.array([d["position_mm"][-1] for d in diffs]))
    out["final_rotation_deg"] = _stats(np.array([d["rotation_deg"][-1] for d in diffs]))
    steps = sum(d["common_steps"] for d in diffs)
    for key in ("tool_contact_differs", "vertex_contact_differs"):
        hits = sum(int(d[key].sum()) for d in diffs)
        out[key + "_fraction"] = hits / steps if steps else float("nan")
    out["common_steps"] = steps
    out["steps_a"] = sum(d["steps_a"] for d in diffs)
    out["steps_b"] = sum(d["steps_b"] for d in diffs)
    return out


def _groups(specs: dict[int, Any]) -> dict[str, list[int]]:
    """Episode indices per group: all, each primitive, each shape, each (primitive, shape)."""
    groups: dict[str, list[int]] = {"all": sorted(specs)}
    for keyf in (
        lambda s: s.primitive,
        lambda s: s.shape,
        lambda s: f"{s.primitive}/{s.shape}",
    ):
        for i, s in sorted(specs.items()):
            groups.setdefault(keyf(s), []).append(i)
    return groups


def compare_pairs(
    backends: Sequence[str], steps: dict[str, dict[int, dict[str, np.ndarray]]], kinds: dict
) -> dict[str, Any]:
    """Per pair of backends: differences over the episodes both kept, per group and per
    episode. `steps[backend][i]` are episode i's step arrays; `kinds[i]` has `.primitive`
    and `.shape`."""
    groups = _groups(kinds)
    pairs: dict[str, Any] = {}
    for a, b in itertools.combinations(backends, 2):
        both = [i for i in sorted(kinds) if i in steps[a] and i in steps[b]]
        diffs = {i: episode_differences(steps[a][i], steps[b][i]) for i in both}
        pairs[f"{a}|{b}"] = {
            "a": a,
            "b": b,
            "episodes_compared": len(both),
            "groups": {
                g: summarize([diffs[i] for i in idx if i in diffs]) for g, idx in groups.items()
            },
            "episodes": {
                str(i): {
                    "primitive": kinds[i].primitive,
                    "shape": kinds[i].shape,
                    **summarize([diffs[i]]),
                }
                for i in both
            },
        }
    return pairs


def run_agreement(
    cfg: GenerationConfig,
    backends: list[str],
    episodes: int,
    out_dir: Path,
    progress: bool = False,
) -> dict[str, Any]:
    """Run episodes 0..episodes−1 on each backend; write agreement.json, agreement.md and
    config.json into `out_dir`; return the report (the JSON's content)."""
    from sims.backends.base import backend_class, make_backend
    from sims.camera import Camera
    from sims.episode import run_episode
    from sims.scene import sample_episode

    if len(backends) < 2 or len(set(backends)) != len(backends):
        raise ValueError(f"agreement needs two or more distinct backends, got {backends}")
    if episodes < 1:
        raise ValueError(f"agreement needs at least one episode, got {episodes}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    specs = {i: sample_episode(cfg, i) for i in range(episodes)}
    camera = Camera(cfg.camera)
    steps: dict[str, dict[int, dict[str, np.ndarray]]] = {}
    per_backend: dict[str, Any] = {}
    for name in backends:
        bcfg = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={"backend": name})})
        backend = make_backend(bcfg)
        steps[name] = {}
        status: dict[str, Any] = {}
        started = time.perf_counter()
        try:
            for i, spec in specs.items():
                t0 = time.perf_counter()
                res = run_episode(backend, spec, camera, bcfg)
                wall = time.perf_counter() - t0
                status[str(i)] = {
                    "status": res.status,
                    "reason": res.reason,
                    "steps": res.num_steps,
                    "wall_s": wall,
                }
                if res.status == "ok":
                    steps[name][i] = res.steps
                if progress:
                    print(
                        f"[agree] {name} episode {i} {spec.primitive}/{spec.shape}: "
                        f"{res.status} {res.num_steps} steps {wall:.1f} s {res.reason}",
                        flush=True,
                    )
            settings = backend.settings()
        finally:
            backend.close()
        kept = [s for s in status.values() if s["status"] == "ok"]
        per_backend[name] = {
            "versions": backend_class(name).versions(),
            "settings": settings,
            "episodes_ok": len(kept),
            "episodes_rejected": len(status) - len(kept),
            "steps_kept": sum(s["steps"] for s in kept),
            "wall_s": time.perf_counter() - started,
            "balance_residual_mean_abs": _mean_residual(steps[name]),
            "episodes": status,
        }

    pairs = compare_pairs(backends, steps, specs)
    report = {
        "episodes": episodes,
        "backends": backends,
        "seed": cfg.seed,
        "kinds": {str(i): f"{s.primitive}/{s.shape}" for i, s in specs.items()},
        "per_backend": per_backend,
        "pairs": pairs,
        "platform": {"python": platform.python_version(), "numpy": np.__version__},
    }
    write_json(out_dir / "config.json", cfg.model_dump(mode="json"))
    write_json(out_dir / "agreement.json", report)
    write_text(out_dir / "agreement.md", markdown(report))
    return report


def _mean_residual(steps: dict[int, dict[str, np.ndarray]]) -> list[float] | None:
    if not steps:
        return None
    res = np.concatenate([s["balance_residual"] for s in steps.values()])
    return np.abs(res).mean(0).tolist()


def _f(x: float, digits: int = 2) -> str:
    return "–" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def markdown(report: dict[str, Any]) -> str:
    """The report as Markdown: backends' status and one table per pair of backends."""
    lines = [
        f"# Simulator agreement: {', '.join(report['backends'])} — {report['episodes']} "
        f"identical episodes (seed {report['seed']})",
        "",
        "| backend | versions | episodes ok | rejected | steps kept | wall s | "
        "mean abs balance residual (N, N, N·m) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, b in report["per_backend"].items():
        vers = ", ".join(f"{k} {v}" for k, v in b["versions"].items())
        res = b["balance_residual_mean_abs"]
        res_s = ", ".join(f"{r:.3g}" for r in res) if res else "–"
        lines.append(
            f"| {name} | {vers} | {b['episodes_ok']} | {b['episodes_rejected']} | "
            f"{b['steps_kept']} | {b['wall_s']:.0f} | {res_s} |"
        )
    rejected = [
        f"- {name} episode {i}: {e['reason']}"
        for name, b in report["per_backend"].items()
        for i, e in b["episodes"].items()
        if e["status"] != "ok"
    ]
    if rejected:
        lines += ["", "Rejected:", *rejected]
    for p in report["pairs"].values():
        a, b = p["a"], p["b"]
        lines += [
            "",
            f"## {a} vs {b} ({p['episodes_compared']} episodes both kept)",
            "",
            "Per-step differences pooled over the common steps (mean / median / max); final: "
            "at each episode's last common step (mean / max over episodes); env force: "
            "Σ over vertices of ‖Δf‖; contact: % of steps whose state differs.",
            "",
            "| group | eps | position mm | rotation deg | final pos mm | final rot deg | "
            f"tool force N | env force N | tool contact % | vertex contact % | steps {a}/{b} |",
            "|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for g, s in p["groups"].items():
            if s["episodes"] == 0:
                continue

            def three(k: str, s: dict[str, Any] = s) -> str:
                return " / ".join(_f(s[k][m]) for m in ("mean", "median", "max"))

            def two(k: str, s: dict[str, Any] = s) -> str:
                return " / ".join(_f(s[k][m]) for m in ("mean", "max"))

            lines.append(
                f"| {g} | {s['episodes']} | {three('position_mm')} | {three('rotation_deg')} | "
                f"{two('final_position_mm')} | {two('final_rotation_deg')} | "
                f"{three('tool_force_n')} | {three('env_force_n')} | "
                f"{_f(100 * s['tool_contact_differs_fraction'], 1)} | "
                f"{_f(100 * s['vertex_contact_differs_fraction'], 1)} | "
                f"{s['steps_a']}/{s['steps_b']} |"
            )
    return "\n".join(lines) + "\n"


# -- from stored labels (drc crossval) -------------------------------------------------------
AGREEMENT_FIELDS = (
    "time",
    "block_pose",
    "env_force",
    "tool_force",
    "tool_in_contact",
    "vertex_contact",
    "balance_residual",
)


def stored_agreement(
    cfg: GenerationConfig, test_dirs: dict[str, Path], indices: Sequence[int], out_dir: Path
) -> dict[str, Any]:
    """`crossval.agreement`'s report for episodes `indices`, from the stored test labels;
    writes agreement.json and agreement.md into `out_dir`."""
    wanted = set(indices)
    backends = list(test_dirs)
    steps: dict[str, dict[int, dict[str, np.ndarray]]] = {}
    per_backend: dict[str, Any] = {}
    kinds: dict[int, Any] = {}
    for name, root in test_dirs.items():
        ds = Dataset(root)
        steps[name] = {
            int(e.metadata["index"]): e.steps
            for e in ds.episodes(AGREEMENT_FIELDS)
            if e.metadata["index"] in wanted
        }
        status = {}
        for m in ds.metadata():
            if m["index"] in wanted:
                kinds[m["index"]] = SimpleNamespace(primitive=m["primitive"], shape=m["shape"])
                status[str(m["index"])] = {
                    "status": m["status"],
                    "reason": m.get("reason", ""),
                    "steps": m.get("num_steps", 0),
                    "wall_s": None,
                }
        kept = [s for s in status.values() if s["status"] == "ok"]
        per_backend[name] = {
            "versions": ds.info.get("backend_versions", {}),
            "settings": backend_settings(ds.info, ds.info.get("backend", name)),
            "episodes_ok": len(kept),
            "episodes_rejected": len(status) - len(kept),
            "steps_kept": sum(s["steps"] for s in kept),
            "wall_s": float("nan"),
            "balance_residual_mean_abs": _mean_residual(steps[name]),
            "episodes": status,
        }
    pairs = compare_pairs(backends, steps, kinds)
    report = {
        "episodes": len(kinds),
        "backends": backends,
        "seed": cfg.seed,
        "indices": sorted(kinds),
        "source": "stored labels of the cross-validation test datasets (not re-simulated); "
        "wall s not measured",
        "kinds": {str(i): f"{s.primitive}/{s.shape}" for i, s in sorted(kinds.items())},
        "per_backend": per_backend,
        "pairs": pairs,
        "platform": {"python": platform.python_version(), "numpy": np.__version__},
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / "agreement.json", report)
    md = markdown(report).replace(
        "\n\n",
        f"\n\nTest episodes {sorted(kinds)}, from the stored test labels (the ones the "
        "models are scored on), not re-simulated; wall s: not measured.\n\n",
        1,
    )
    write_text(out_dir / "agreement.md", md)
    return report
