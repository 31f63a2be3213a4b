"""Convergence study of the tool on every backend: press force, hold swing, balance residual
and the hanging rest pose (`sims.press`) at the default mesh and a 2× finer one, with the
tool upright and tilted, each numerical setting refined 2× (more solver iterations, smaller
time step), and the dynamic press's viscous force against Kelvin–Voigt's β·E·a·v.

A default is converged when the press force moves < 3 % under each refinement (the finer
mesh included), the block's balance residual in the hold is ≤ 2e-3 N, the hold force swings
≤ 1 % and the hanging tool rests within 0.1 mm and 0.1° of its nominal pose — upright and
tilted alike.

    python bench/press.py --backends mujoco,drake,warp          # writes bench/results/press.json
    python bench/press.py --backends warp --set sim.warp.iterations=40 --label vbd40
    python bench/press.py --backends warp --cells 3 --label warp_cells3   # no 2× finer mesh
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

DEPTHS = (0.001, 0.003, 0.005)  # m past first touch
MESHES = (3, 6)  # tool.cells: the default and the 2× finer mesh
TILTS_DEG = (0.0, 36.0)  # tool (and pressed face) tilt
SPEEDS = (0.01, 0.02)  # m/s of the dynamic press
FORCE_CONVERGED_REL = 0.03
RESIDUAL_MAX = 2e-3  # N
SWING_MAX_REL = 0.01
REST_OFFSET_MAX = 1e-4  # m
REST_TILT_MAX_DEG = 0.1

REFINEMENTS: dict[str, dict[str, dict[str, object]]] = {
    "mujoco": {"iterations x2": {"sim.mujoco.iterations": "x2"}, "dt /2": {"sim.mujoco.dt": "/2"}},
    "drake": {"dt /2": {"sim.drake.dt": "/2"}},
    "warp": {"iterations x2": {"sim.warp.iterations": "x2"}, "dt /2": {"sim.warp.dt": "/2"}},
}
"""Per backend, numerical refinements of the default case (default mesh, upright): name →
overrides; "x2" / "/2" scale the setting's value in the case's config."""


def _config(backend: str, overrides: dict[str, object]):
    from sims.config import load_generation_config

    return load_generation_config(None, {"sim.backend": backend, **overrides})


def _resolve(base: dict[str, object], refinement: dict[str, object], cfg) -> dict[str, object]:
    out = dict(base)
    for key, value in refinement.items():
        if isinstance(value, str) and value[0] in "x/":
            node = cfg
            for part in key.split("."):
                node = getattr(node, part)
            if node is None and key == "sim.warp.iterations":  # the per-mesh default
                from sims.backends.warp_fem import vbd_iterations

                node = vbd_iterations(cfg.tool.cells)
            value = node * 2 if value == "x2" else node / 2
        out[key] = value
    return out


def measure(backend: str, overrides: dict[str, object], tilt_deg: float = 0.0) -> dict:
    """Hanging test and presses at DEPTHS with one config and tilt; figures in SI units."""
    from sims.backends.base import make_backend
    from sims.press import (
        HANG_STEPS,
        HOLD_STEPS,
        PRESS_STEPS,
        analytic_press_force,
        run_hanging,
        run_press,
    )
    from sims.tool import Tool

    cfg = _config(backend, overrides)
    p = cfg.policy
    simulated = p.settle_time + HANG_STEPS * p.control_period
    simulated += len(DEPTHS) * (p.settle_time + (PRESS_STEPS + HOLD_STEPS) * p.control_period)
    sim = make_backend(cfg)
    tool = Tool.from_config(cfg.tool)
    tilt = float(np.radians(tilt_deg))
    cpu0, wall0 = time.process_time(), time.perf_counter()
    try:
        hang = run_hanging(sim, cfg, tilt)
        presses = [run_press(sim, cfg, d, tilt) for d in DEPTHS]
    finally:
        sim.close()
    cpu = time.process_time() - cpu0
    return {
        "overrides": overrides,
        "tilt_deg": tilt_deg,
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
        "cpu_s": cpu,
        "wall_s": time.perf_counter() - wall0,
        "simulated_s": simulated,
        "cpu_s_per_simulated_s": cpu / simulated,
    }


def dynamic(backend: str, overrides: dict[str, object]) -> dict:
    """Viscous force of the dynamic press at SPEEDS against β·E·a·v (`sims.press`)."""
    from sims.backends.base import make_backend
    from sims.press import (
        REFERENCE_SPEED,
        analytic_viscous_force,
        damping_time,
        run_dynamic_press,
        viscous_force,
    )
    from sims.tool import Tool

    cfg = _config(backend, overrides)
    sim = make_backend(cfg)
    tool = Tool.from_config(cfg.tool)
    beta = damping_time(cfg)
    cpu0 = time.process_time()
    try:
        slow = run_dynamic_press(sim, cfg, REFERENCE_SPEED)
        rows = {}
        for v in SPEEDS:
            fast = run_dynamic_press(sim, cfg, v)
            f, a = viscous_force(fast, slow), analytic_viscous_force(tool, v, beta)
            rows[f"{v * 1e3:g} mm/s"] = {
                "speed_m_s": v,
                "viscous_n": f,
                "analytic_n": a,
                "ratio": f / a,
                "depths_m": fast.depths.tolist(),
                "forces_n": fast.forces.tolist(),
            }
    finally:
        sim.close()
    return {
        "overrides": overrides,
        "damping_time_s": beta,
        "reference_speed_m_s": REFERENCE_SPEED,
        "speeds": rows,
        "cpu_s": time.process_time() - cpu0,
    }


def _forces(row: dict) -> list[float]:
    return [p["force_n"] for p in row["press"]]


def _move(row: dict, other: dict) -> float:
    """Largest relative press-force move from `other` to `row` over DEPTHS."""
    return max(abs(f - g) / g for f, g in zip(_forces(row), _forces(other), strict=True))


def verdict(row: dict, refined: dict[str, dict]) -> dict[str, object]:
    """Whether one case meets each rule, with the figures; `refined` holds the cases whose
    press force it must be within FORCE_CONVERGED_REL of (the 2× finer mesh, …)."""
    moves = {name: _move(row, r) for name, r in refined.items()}
    residual = max(p["residual_n"] for p in row["press"])
    swing = max(p["swing_rel"] for p in row["press"])
    return {
        "force_move_rel": moves,
        "force_converged": all(m < FORCE_CONVERGED_REL for m in moves.values()),
        "residual_n": residual,
        "residual_ok": residual <= RESIDUAL_MAX,
        "swing_rel": swing,
        "swing_ok": swing <= SWING_MAX_REL,
        "rest_ok": row["rest_offset_m"] <= REST_OFFSET_MAX
        and abs(row["rest_tilt_deg"]) <= REST_TILT_MAX_DEG,
    }


def _case(cells: int, tilt: float) -> str:
    return f"cells {cells}, tilt {tilt:g}°"


def run_backend(
    backend: str,
    base: dict[str, object],
    refine: bool,
    dyn: bool,
    meshes: tuple[int, ...] = MESHES,
) -> dict:
    """Every case of one backend: meshes × tilts, the refinements, the dynamic press. With
    `meshes` = the default mesh alone, no case is compared with the 2× finer one."""
    cases = {
        _case(c, t): measure(backend, {**base, "tool.cells": c}, t)
        for c in meshes
        for t in TILTS_DEG
    }
    coarse, fine = MESHES
    default = _case(coarse, 0.0)
    refined = {}
    if refine:
        cfg = _config(backend, {**base, "tool.cells": coarse})
        for name, ref in REFINEMENTS[backend].items():
            over = _resolve({**base, "tool.cells": coarse}, ref, cfg)
            refined[name] = measure(backend, over)
    verdicts = {}
    for c in meshes:
        for t in TILTS_DEG:
            finer = cases.get(_case(fine, t))
            against = {"cells x2": finer} if c == coarse and finer else {}
            if c == coarse and t == 0.0:
                against.update(refined)
            verdicts[_case(c, t)] = verdict(cases[_case(c, t)], against)
    out = {"cases": cases, "refined": refined, "default_case": default, "verdict": verdicts}
    if dyn:
        out["dynamic"] = dynamic(backend, base)
    return out


def markdown(results: dict[str, dict]) -> str:
    """The press/rest/residual table (and the refinements), then the dynamic press table."""
    lines = [
        "| backend | case | F 1 mm | F 3 mm | F 5 mm | vs 2× finer | swing | residual N "
        "| rest mm / ° | CPU s per simulated s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for backend, r in results.items():
        rows = {**r["cases"], **{f"{r['default_case']}, {k}": v for k, v in r["refined"].items()}}
        for name, row in rows.items():
            f = [f"{x:.3f}" for x in _forces(row)]
            moves = r["verdict"].get(name, {}).get("force_move_rel", {})
            mv = f"{moves['cells x2'] * 100:.1f} %" if "cells x2" in moves else "–"
            sw = max(p["swing_rel"] for p in row["press"]) * 100
            res = max(p["residual_n"] for p in row["press"])
            rest = f"{row['rest_offset_m'] * 1e3:.3f} / {row['rest_tilt_deg']:.3f}"
            lines.append(
                f"| {backend} | {name} | {' | '.join(f)} | {mv} | {sw:.2f} % | {res:.1e} | "
                f"{rest} | {row['cpu_s_per_simulated_s']:.2f} |"
            )
    dyn = {b: r["dynamic"] for b, r in results.items() if "dynamic" in r}
    if dyn:
        lines += [
            "",
            "| backend | speed | viscous N | β·E·a·v N | ratio |",
            "|---|---|---|---|---|",
        ]
        for backend, d in dyn.items():
            for name, s in d["speeds"].items():
                lines.append(
                    f"| {backend} | {name} | {s['viscous_n']:.4f} | {s['analytic_n']:.4f} | "
                    f"{s['ratio']:.3f} |"
                )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--backends", default="mujoco,drake,warp")
    ap.add_argument("--set", action="append", default=[], help="field=value (TOML) for all runs")
    ap.add_argument("--no-refine", action="store_true", help="no iteration / time-step runs")
    ap.add_argument("--no-dynamic", action="store_true", help="no dynamic press")
    ap.add_argument(
        "--cells",
        default=",".join(map(str, MESHES)),
        help=f"tool.cells of the cases: {MESHES[0]} alone skips the 2× finer mesh (its cost)",
    )
    ap.add_argument("--label", default="", help="suffix of the JSON file name")
    ap.add_argument("--out", default="bench/results")
    args = ap.parse_args()
    meshes = tuple(int(c) for c in args.cells.split(","))
    if meshes not in (MESHES, MESHES[:1]):
        ap.error(f"--cells: {','.join(map(str, MESHES))} or {MESHES[0]}, not {args.cells}")
    base: dict[str, object] = {}
    for item in args.set:
        key, _, value = item.partition("=")
        base[key.strip()] = tomllib.loads(f"v = {value}")["v"]
    results: dict[str, dict] = {}
    for backend in args.backends.split(","):
        results[backend] = run_backend(
            backend, base, not args.no_refine, not args.no_dynamic, meshes
        )
        print(json.dumps({backend: results[backend]["verdict"]}), flush=True)
    from importlib.metadata import version

    record = {
        "benchmark": "press",
        "command": " ".join(["bench/press.py", *sys.argv[1:]]),
        "machine": {"platform": platform.platform(), "processor": platform.processor()},
        "versions": {p: version(p) for p in ("mujoco", "drake", "newton", "warp-lang")},
        "base_overrides": base,
        "timing": "cpu_s: time.process_time of the process (robust to other load)",
        "results": results,
    }
    out = Path(args.out) / f"press{'_' + args.label if args.label else ''}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1))
    print(markdown(results))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
