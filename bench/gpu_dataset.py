"""A paper-size dataset on one device, end to end: episodes sampled, simulated in batches of
worlds, labelled, sensed by the device camera, written and checksummed by `drc generate`'s
`stream` executor — then read back (`drc inspect`'s checks) and counted.

The paper's training set holds 262,780 in-contact transitions (Sec. V); `--episodes`
defaults to enough episodes for that at the measured ~39 in-contact transitions a 40-step
episode. The wall time covers everything from the command's start (building the model,
loading or compiling kernels) to the manifest written; `split_s` says where it went.

    python bench/gpu_dataset.py --device cuda --worlds 3456 --episodes 6912
    python bench/gpu_dataset.py --device cpu --worlds 4 --episodes 8 --steps 5   # smoke run
Writes (or merges its label's section into) bench/results/gpu_dataset.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PAPER_TRANSITIONS = 262_780


def in_contact_transitions(root: Path) -> tuple[int, int, int]:
    """(episodes, transitions, in-contact transitions) of a finished dataset, read back
    through the verifying reader."""
    from sims.store import Dataset

    episodes = transitions = in_contact = 0
    for ep in Dataset(root).episodes(fields=["tool_in_contact"]):
        touch = ep.steps["tool_in_contact"]
        episodes += 1
        transitions += len(touch) - 1
        in_contact += int(np.sum(touch[:-1] & touch[1:]))
    return episodes, transitions, in_contact


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--backend", default="warp")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--worlds", type=int, default=3456)
    ap.add_argument("--episodes", type=int, default=6912)
    ap.add_argument("--steps", type=int, default=40, help="policy.max_steps")
    ap.add_argument("--shard", type=int, default=256, help="episodes per shard")
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 2) - 2))
    ap.add_argument("--set", action="append", default=[], help="extra config overrides k=v")
    ap.add_argument("--data", default="/tmp/drc-gpu-dataset", help="dataset directory")
    ap.add_argument("--label", default=None, help="section name in the result file")
    ap.add_argument("--keep", action="store_true", help="keep the dataset directory")
    ap.add_argument("--out", default="bench/results/gpu_dataset.json")
    args = ap.parse_args()
    t_start = time.perf_counter()

    from sims.config import load_generation_config
    from sims.generate import generate

    root = Path(args.data)
    if root.exists():
        shutil.rmtree(root)
    overrides = {
        "sim.backend": args.backend,
        "sim.device": args.device,
        f"sim.{args.backend}.worlds": args.worlds,
        "policy.max_steps": args.steps,
        "generate.episodes": args.episodes,
        "generate.episodes_per_shard": args.shard,
        "generate.workers": args.workers,
        "generate.executor": "stream",
        "generate.out": str(root),
        **dict(_override(x) for x in args.set),
    }
    cfg = load_generation_config(None, overrides)
    info = generate(cfg, progress=False)
    t_written = time.perf_counter()
    episodes, transitions, in_contact = in_contact_transitions(root)
    t_read = time.perf_counter()
    inspect = subprocess.run(
        [sys.executable, "-m", "drc", "inspect", str(root)], capture_output=True, text=True
    )
    wall = t_written - t_start
    section: dict[str, Any] = {
        "command": " ".join(sys.argv),
        "device": args.device,
        "device_name": _device_name(args.device),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "backend_versions": info.get("backend_versions"),
        "worlds": args.worlds,
        "episodes_asked": args.episodes,
        "episodes_kept": episodes,
        "transitions": transitions,
        "in_contact_transitions": in_contact,
        "paper_in_contact_transitions": PAPER_TRANSITIONS,
        "wall_s_end_to_end": wall,
        "goal_s": 120.0,
        "split_s": info["last_run"].get("split_s"),
        "generate_s": info["last_run"]["seconds"],
        "read_back_s": t_read - t_written,
        "in_contact_transitions_per_s": in_contact / wall,
        "dataset_bytes": sum(f.stat().st_size for f in root.rglob("*") if f.is_file()),
        "drc_inspect_exit_code": inspect.returncode,
        "drc_inspect_tail": inspect.stdout[-1500:] + inspect.stderr[-500:],
        "overrides": overrides,
    }
    label = args.label or f"{args.backend}-{args.device.split(':')[0]}"
    path = Path(args.out)
    result = json.loads(path.read_text()) if path.exists() else {"benchmark": "gpu_dataset"}
    result[label] = section
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1, default=float))
    print(json.dumps({k: v for k, v in section.items() if k != "drc_inspect_tail"}, indent=1))
    print(f"wrote {path}")
    if not args.keep:
        shutil.rmtree(root)


def _override(item: str) -> tuple[str, Any]:
    """`section.name=VALUE` (VALUE read as TOML, else a string)."""
    import tomllib

    key, _, value = item.partition("=")
    try:
        return key, tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key, value


def _device_name(device: str) -> str:
    if device == "cpu":
        return platform.processor() or platform.machine()
    import warp as wp

    return str(wp.get_device(device).name)


if __name__ == "__main__":
    main()
