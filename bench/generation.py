"""Generation throughput per backend, measured side by side in one run.

For each backend (and each Warp world count) a fresh subprocess generates the same episodes
through the real driver (`sims.generate.generate`, one worker: simulation, labels, camera,
writing) and reports wall and CPU time, transitions, simulated time and peak memory.

    python bench/generation.py --backends mujoco,drake,warp --episodes 12
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def measure(
    backend: str,
    episodes: int,
    cells: int,
    worlds: int,
    device: str,
    seed: int,
    overrides: dict | None = None,
) -> dict:
    """Runs inside the subprocess: generate once, return the figures."""
    from sims.config import load_generation_config
    from sims.generate import generate
    from sims.store import Dataset

    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_generation_config(
            None,
            {
                "seed": seed,
                "sim.backend": backend,
                "sim.device": device,
                "sim.warp.worlds": worlds,
                "tool.cells": cells,
                "generate.episodes": episodes,
                "generate.workers": 1,
                "generate.out": f"{tmp}/data",
                "generate.episodes_per_shard": max(episodes, 1),
                **(overrides or {}),
            },
        )
        wall0, cpu0 = time.perf_counter(), time.process_time()
        info = generate(cfg, progress=False)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        ds = Dataset(f"{tmp}/data")
        transitions = in_contact = 0
        labels = hashlib.sha256()
        for ep in ds.episodes():
            touch = ep.steps["tool_in_contact"]
            transitions += len(touch) - 1
            in_contact += int(np.sum(touch[:-1] & touch[1:]))
            for key in sorted(ep.steps):
                labels.update(np.ascontiguousarray(ep.steps[key]).tobytes())
        sim_time = (
            transitions * cfg.policy.control_period + info["counts"]["ok"] * cfg.policy.settle_time
        )
    return {
        "backend": backend,
        "overrides": overrides or {},
        "device": device,
        "worlds": worlds,
        "tool_cells": cells,
        "episodes": episodes,
        "ok": info["counts"]["ok"],
        "rejected": info["counts"]["rejected"],
        "transitions": transitions,
        "in_contact_transitions": in_contact,
        "simulated_s": sim_time,
        "wall_s": wall,
        "cpu_s": cpu,
        "transitions_per_s": transitions / wall,
        "cpu_s_per_simulated_s": cpu / sim_time if sim_time else None,
        "wall_s_per_simulated_s": wall / sim_time if sim_time else None,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "backend_versions": info["backend_versions"],
        "backend_settings": info["backend_settings"],
        "labels_sha256": labels.hexdigest(),
    }


def config_overrides(path: str) -> dict:
    """The generation fields a TOML config sets, as dotted overrides (its [sim] and other
    generation sections; output paths and counts are the bench's own)."""
    from sims.config import GenerationConfig, read_toml

    flat: dict = {}

    def walk(prefix: str, node: dict) -> None:
        for key, value in node.items():
            name = f"{prefix}{key}"
            if isinstance(value, dict):
                walk(f"{name}.", value)
            else:
                flat[name] = value

    data = read_toml(path)
    walk("", {k: v for k, v in data.items() if k in GenerationConfig.model_fields})
    return {k: v for k, v in flat.items() if not k.startswith("generate.")}


def _baseline_tree(ref: str) -> Path:
    """A temporary git worktree of `ref` (the code a baseline case runs)."""
    root = Path(__file__).resolve().parents[1]
    path = Path(tempfile.mkdtemp(prefix="drc-baseline-")) / "tree"
    subprocess.run(
        ["git", "-C", str(root), "worktree", "add", "--detach", "-q", str(path), ref], check=True
    )
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--backends", default="mujoco,drake,warp")
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--tool-cells", type=int, default=3, help="same tool resolution for all")
    ap.add_argument("--warp-worlds", default="1,16")
    ap.add_argument("--device", default="cpu", help="Warp device")
    ap.add_argument("--repeats", type=int, default=1, help="runs per case; medians reported")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench/results/generation.json")
    ap.add_argument(
        "--variants",
        default="{}",
        help='JSON {"label": {dotted overrides}}: extra cases backend[label], e.g. '
        '\'{"mujoco[trilinear]": {"sim.mujoco.tool_dof": "trilinear"}}\'; a value given as '
        '{"config": "configs/x.toml", ...} takes that file\'s generation fields first',
    )
    ap.add_argument(
        "--baseline-ref",
        default=None,
        help="git ref whose code also runs the plain cases named in --baseline-cases, "
        "labelled label@ref, side by side with this tree (e.g. the commit before a change)",
    )
    ap.add_argument("--baseline-cases", default="mujoco", help="labels run at --baseline-ref")
    ap.add_argument("--_child", nargs=6, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args._child:
        b, e, c, w, d, o = args._child
        print(json.dumps(measure(b, int(e), int(c), int(w), d, args.seed, json.loads(o))))
        return
    here = Path(__file__).resolve().parents[1]
    plan = [(b, b, {}, here) for b in args.backends.split(",")]
    for label, over in json.loads(args.variants).items():
        over = dict(over)
        if "config" in over:
            over = {**config_overrides(over.pop("config")), **over}
        plan.append((label.partition("[")[0], label, over, here))
    base_tree = None
    if args.baseline_ref:
        base_tree = _baseline_tree(args.baseline_ref)
        wanted = args.baseline_cases.split(",")
        baseline = [(b, f"{lab}@{args.baseline_ref}", o, base_tree) for b, lab, o, _ in plan]
        plan += [case for case, (_, lab, _, _) in zip(baseline, plan, strict=True) if lab in wanted]
    jobs = []
    for b, label, over, tree in plan:
        for w in [int(x) for x in args.warp_worlds.split(",")] if b == "warp" else [1]:
            episodes = max(args.episodes, w) if b == "warp" else args.episodes
            jobs.append((b, label, over, tree, w, episodes))
    runs: dict[int, list[dict]] = {i: [] for i in range(len(jobs))}
    try:
        # Repeats go round the cases, so a slow spell of the machine hits every case alike.
        for _ in range(args.repeats):
            for i, (b, _label, over, tree, w, episodes) in enumerate(jobs):
                if runs[i] and "error" in runs[i][-1]:
                    continue
                cmd = [
                    sys.executable,
                    str(tree / "bench" / "generation.py"),
                    "--seed",
                    str(args.seed),
                    "--_child",
                    b,
                    str(episodes),
                    str(args.tool_cells),
                    str(w),
                    args.device,
                    json.dumps(over),
                ]
                env = {**os.environ, "PYTHONPATH": str(tree)}
                out = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
                if out.returncode:
                    runs[i].append({"backend": b, "worlds": w, "error": out.stderr[-2000:]})
                else:
                    runs[i].append(json.loads(out.stdout.strip().splitlines()[-1]))
    finally:
        if base_tree is not None:
            remove = ["git", "-C", str(here), "worktree", "remove", "--force", str(base_tree)]
            subprocess.run(remove, check=False)
    cases = []
    for i, (_b, label, over, tree, _w, episodes) in enumerate(jobs):
        ok = [r for r in runs[i] if "error" not in r]
        case = dict(ok[0]) if ok else runs[i][-1]
        for key in (
            "wall_s",
            "cpu_s",
            "transitions_per_s",
            "cpu_s_per_simulated_s",
            "wall_s_per_simulated_s",
            "peak_rss_mib",
        ):
            if ok and ok[0].get(key) is not None:
                case[key] = float(np.median([r[key] for r in ok]))
        if ok:
            case["cpu_s_runs"] = [r["cpu_s"] for r in ok]
            case["wall_s_runs"] = [r["wall_s"] for r in ok]
            case["cpu_s_per_episode"] = case["cpu_s"] / episodes
        case["repeats"] = len(ok)
        case["label"] = label
        case["overrides"] = over
        case["code"] = "this tree" if tree == here else f"git {args.baseline_ref}"
        cases.append(case)
        print(
            json.dumps(
                {
                    k: case.get(k)
                    for k in (
                        "label",
                        "worlds",
                        "transitions_per_s",
                        "cpu_s_per_episode",
                        "cpu_s_per_simulated_s",
                        "labels_sha256",
                        "error",
                    )
                }
            ),
            flush=True,
        )
    by = {(c["label"], c.get("worlds", 1)): c for c in cases if "error" not in c}
    ratios, cpu_ratios = {}, {}
    ref = by.get(("drake", 1))
    for (label, w), c in by.items():
        if ref is None or c is ref:
            continue
        name = f"{label}[{w}]/drake" if c["backend"] == "warp" else f"{label}/drake"
        ratios[name] = c["transitions_per_s"] / ref["transitions_per_s"]
        # per core: CPU seconds per transition (robust to other load on the machine)
        cpu_ratios[name] = (ref["cpu_s"] / ref["transitions"]) / (c["cpu_s"] / c["transitions"])
    against_baseline = {}
    for (label, w), c in by.items():
        base = by.get((f"{label}@{args.baseline_ref}", w))
        if base is not None:
            against_baseline[f"{label}/{label}@{args.baseline_ref}"] = {
                "transitions_per_cpu_s": (base["cpu_s"] / base["transitions"])
                / (c["cpu_s"] / c["transitions"]),
                "transitions_per_wall_s": c["transitions_per_s"] / base["transitions_per_s"],
                "same_labels": c.get("labels_sha256") == base.get("labels_sha256"),
            }
    result = {
        "benchmark": "generation",
        "machine": {
            "node": platform.node(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "cpus_used": 1,
            "load_average_at_end": os.getloadavg(),
        },
        "cases": cases,
        "transitions_per_s_ratios": ratios,
        "transitions_per_cpu_s_ratios": cpu_ratios,
        "against_baseline": against_baseline,
        "command": " ".join(sys.argv),
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(f"{args.out}.tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
