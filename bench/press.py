"""Convergence study of the tool on every backend: press force, hold swing, balance residual
and the hanging rest pose (`sims.press`), at the defaults and with each numerical setting
refined 2× (finer mesh, more solver iterations, smaller time step).

A default is converged when the press force moves < 3 % under each refinement, the block's
balance residual in the hold is ≤ 2e-3 N, the hold force swings ≤ 1 % and the hanging tool
rests within 0.1 mm and 0.1° of its nominal pose.

    python bench/press.py --backends mujoco,drake,warp          # writes bench/results/press.json
    python bench/press.py --backends warp --set sim.warp.iterations=40 --label vbd40
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import tomllib
from pathlib import Path

DEPTHS = (0.001, 0.003, 0.005)  # m past first touch
FORCE_CONVERGED_REL = 0.03
RESIDUAL_MAX = 2e-3  # N
SWING_MAX_REL = 0.01
REST_OFFSET_MAX = 1e-4  # m
REST_TILT_MAX_DEG = 0.1

REFINEMENTS: dict[str, dict[str, dict[str, object]]] = {
    "mujoco": {
        "cells x2": {"tool.cells": 6},
        "iterations x2": {"sim.mujoco.iterations": "x2"},
        "dt /2": {"sim.mujoco.dt": "/2"},
    },
    "drake": {
        "cells x2": {"tool.cells": 6},
        "dt /2": {"sim.drake.dt": "/2"},
    },
    "warp": {
        # VBD's Gauss–Seidel needs more iterations on a finer mesh (at 30 the 6-cell tool
        # rests 0.4 mm off): the finer mesh is solved to convergence, 100 iterations.
        "cells x2": {"tool.cells": 6, "sim.warp.iterations": 100},
        "iterations x2": {"sim.warp.iterations": "x2"},
        "dt /2": {"sim.warp.dt": "/2"},
    },
}
"""Per backend: name → overrides; "x2" / "/2" scale the base setting's value."""


def _resolve(base: dict[str, object], refinement: dict[str, object], cfg) -> dict[str, object]:
    out = dict(base)
    for key, value in refinement.items():
        if isinstance(value, str) and value[0] in "x/":
            node = cfg
            for part in key.split("."):
                node = getattr(node, part)
            value = node * 2 if value == "x2" else node / 2
        out[key] = value
    return out


def measure(backend: str, overrides: dict[str, object]) -> dict[str, object]:
    """Hanging test and presses at DEPTHS with one config; figures in SI units."""
    from sims.backends.base import make_backend
    from sims.config import load_generation_config
    from sims.press import analytic_press_force, run_hanging, run_press
    from sims.tool import Tool

    cfg = load_generation_config(None, {"sim.backend": backend, **overrides})
    sim = make_backend(cfg)
    tool = Tool.from_config(cfg.tool)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    try:
        hang = run_hanging(sim, cfg)
        presses = [run_press(sim, cfg, d) for d in DEPTHS]
    finally:
        sim.close()
    return {
        "overrides": overrides,
        "settings": sim.settings(),
        "rest_offset_m": hang.offset,
        "rest_sag_m": hang.sag,
        "rest_tilt_deg": hang.tilt_deg,
        "press": [
            {
                "depth_m": r.depth,
                "force_n": r.force,
                "analytic_n": analytic_press_force(tool, r.depth),
                "swing_n": r.swing,
                "swing_rel": r.swing_rel,
                "residual_n": r.residual,
                "moment_residual_nm": r.moment_residual,
                "penetration_m": r.penetration,
                "failure": r.failure,
            }
            for r in presses
        ],
        "cpu_s": time.process_time() - cpu0,
        "wall_s": time.perf_counter() - wall0,
    }


def verdict(default: dict, refined: dict[str, dict]) -> dict[str, object]:
    """Whether the default meets each convergence criterion, with the figures."""
    f0 = [p["force_n"] for p in default["press"]]
    moves = {
        name: max(abs(p["force_n"] - f) / f for p, f in zip(r["press"], f0, strict=True))
        for name, r in refined.items()
    }
    residual = max(p["residual_n"] for p in default["press"])
    swing = max(p["swing_rel"] for p in default["press"])
    return {
        "force_move_rel": moves,
        "force_converged": all(m < FORCE_CONVERGED_REL for m in moves.values()),
        "residual_n": residual,
        "residual_ok": residual <= RESIDUAL_MAX,
        "swing_rel": swing,
        "swing_ok": swing <= SWING_MAX_REL,
        "rest_ok": default["rest_offset_m"] <= REST_OFFSET_MAX
        and abs(default["rest_tilt_deg"]) <= REST_TILT_MAX_DEG,
    }


def markdown(results: dict[str, dict]) -> str:
    lines = [
        "| backend | setting | F 1 mm | F 3 mm | F 5 mm | swing | residual N | rest mm / ° "
        "| CPU s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for backend, r in results.items():
        for name, row in {"default": r["default"], **r["refined"]}.items():
            f = [f"{p['force_n']:.3f}" for p in row["press"]]
            sw = max(p["swing_rel"] for p in row["press"]) * 100
            res = max(p["residual_n"] for p in row["press"])
            rest = f"{row['rest_offset_m'] * 1e3:.3f} / {row['rest_tilt_deg']:.3f}"
            lines.append(
                f"| {backend} | {name} | {' | '.join(f)} | {sw:.2f} % | {res:.1e} | {rest} | "
                f"{row['cpu_s']:.1f} |"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--backends", default="mujoco,drake,warp")
    ap.add_argument("--set", action="append", default=[], help="field=value (TOML) for all runs")
    ap.add_argument("--no-refine", action="store_true", help="defaults only")
    ap.add_argument("--label", default="", help="suffix of the JSON file name")
    ap.add_argument("--out", default="bench/results")
    args = ap.parse_args()
    from sims.config import load_generation_config

    base: dict[str, object] = {}
    for item in args.set:
        key, _, value = item.partition("=")
        base[key.strip()] = tomllib.loads(f"v = {value}")["v"]
    results: dict[str, dict] = {}
    for backend in args.backends.split(","):
        cfg = load_generation_config(None, {"sim.backend": backend, **base})
        default = measure(backend, base)
        refined = {}
        if not args.no_refine:
            for name, ref in REFINEMENTS[backend].items():
                refined[name] = measure(backend, _resolve(base, ref, cfg))
        results[backend] = {
            "default": default,
            "refined": refined,
            "verdict": verdict(default, refined) if refined else None,
        }
        print(json.dumps({backend: results[backend]["verdict"]}), flush=True)
    from importlib.metadata import version

    record = {
        "benchmark": "press",
        "machine": {"platform": platform.platform(), "processor": platform.processor()},
        "versions": {p: version(p) for p in ("mujoco", "drake", "newton", "warp-lang")},
        "base_overrides": base,
        "results": results,
    }
    out = Path(args.out) / f"press{'_' + args.label if args.label else ''}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1))
    print(markdown(results))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
