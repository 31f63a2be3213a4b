"""Contact QP benchmark: single-instance solvers (CVXPY rebuilt, CVXPY Parameters, piqp)
and the batched exact solver (numpy, torch CPU, torch CUDA if present) -> one JSON.

    python bench/cqp.py [--out bench/results/cqp.json] [--n-single 200] [--sizes 1e4 1e6]

Runs on one CPU core (BLAS/OpenMP/torch threads = 1). Instances are the realistic
Table I distribution of ``contactqp._reference.random_instances`` (K = 1..3 ground
contacts). Without cvxpy/piqp (e.g. a GPU box) the single-instance part is skipped.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

import contactqp as cq  # noqa: E402
from bench._machine import machine  # noqa: E402
from contactqp import _reference as ref  # noqa: E402

CQP_PACKAGES = ("numpy", "scipy", "piqp", "cvxpy", "clarabel", "torch")
ARGS = ("com", "mass", "mu", "tool_point", "tool_force", "contact_points", "mask")


def bench_single(base: dict, n: int, block: int = 25) -> dict:
    """Median µs per relaxed solve (wall and CPU). Methods alternate in blocks of
    instances, so they see the same machine load, each with its own warm caches."""
    cvx = ref.CvxpyReference()
    solver = cq.PlanarCQP()
    exact = cq.solve_batch(*(base[k][:n] for k in ARGS))
    insts = [ref.instance(base, i) for i in range(n)]
    methods = {
        "cvxpy_rebuilt": lambda inst: cvx.solve(inst, rebuild=True)["forces"],
        "cvxpy_parameters": lambda inst: cvx.solve(inst)["forces"],
        "piqp": lambda inst: solver.solve(**inst).contact_forces,
    }
    wall: dict[str, list] = {k: [] for k in methods}
    cpu: dict[str, list] = {k: [] for k in methods}
    forces: dict[str, list] = {k: [None] * n for k in methods}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for inst in insts[:20]:  # warm-up: DPP compilation, piqp setups
            for fn in methods.values():
                fn(inst)
        for s0 in range(0, n, block):
            for name, fn in methods.items():
                for i in range(s0, min(s0 + block, n)):
                    c0, t0 = time.process_time(), time.perf_counter()
                    forces[name][i] = fn(insts[i])
                    wall[name].append(time.perf_counter() - t0)
                    cpu[name].append(time.process_time() - c0)
    feas = [i for i in range(n) if exact.status[i] == cq.Status.OPTIMAL]

    def maxerr(a: str, b: str | None) -> float:
        return float(
            max(
                np.abs(
                    forces[a][i] - (forces[b][i] if b else exact.forces[i][base["mask"][i]])
                ).max()
                for i in feas
            )
        )

    med = {k: statistics.median(v) * 1e6 for k, v in wall.items()}
    med_cpu = {k: statistics.median(v) * 1e6 for k, v in cpu.items()}
    return {
        "instances": n,
        "median_us": med,
        "median_cpu_us": med_cpu,
        "speedup_piqp_vs_cvxpy_rebuilt": med["cvxpy_rebuilt"] / med["piqp"],
        "speedup_piqp_vs_cvxpy_parameters": med["cvxpy_parameters"] / med["piqp"],
        "speedup_piqp_vs_cvxpy_rebuilt_cpu": med_cpu["cvxpy_rebuilt"] / med_cpu["piqp"],
        "max_force_error_N": {
            "piqp_vs_exact": maxerr("piqp", None),
            "piqp_vs_cvxpy": maxerr("piqp", "cvxpy_parameters"),
            "cvxpy_vs_exact": maxerr("cvxpy_parameters", None),
        },
        "infeasible_instances": int((exact.status == cq.Status.INFEASIBLE).sum()),
        "piqp_tolerances": {
            "eps_abs": cq.common.PIQP_EPS_ABS,
            "eps_rel": cq.common.PIQP_EPS_REL,
            "eps_duality_gap_abs": cq.common.PIQP_EPS_GAP_ABS,
            "eps_duality_gap_rel": cq.common.PIQP_EPS_GAP_REL,
        },
    }


def timed(fn, reps: int, sync=None) -> tuple[float, float]:
    """Best wall and best CPU seconds over reps."""
    wall = cpu = float("inf")
    for _ in range(reps):
        if sync:
            sync()
        t, c = time.perf_counter(), time.process_time()
        fn()
        if sync:
            sync()
        wall, cpu = min(wall, time.perf_counter() - t), min(cpu, time.process_time() - c)
    return wall, cpu


def bench_batched(
    base: dict, sizes: list[int], device: str, rng: np.random.Generator, only: list | None
) -> dict:
    out: dict = {}
    exact_ref = []
    for i in range(200):  # independent dense-KKT reference for the exactness check
        r = ref.kkt_reference(ref.instance(base, i))
        exact_ref.append(r)
    first = cq.solve_batch(*(base[k][:200] for k in ARGS))
    err = 0.0
    for i, r in enumerate(exact_ref):
        if r is not None:
            err = max(err, np.abs(first.forces[i][base["mask"][i]] - r[0]).max())
    out["max_force_error_vs_kkt_reference_N"] = float(err)
    backends = [("numpy", None)]
    try:
        import torch

        torch.set_num_threads(1)
        backends.append(("torch_cpu", torch.device("cpu")))
        if device in ("auto", "cuda") and torch.cuda.is_available():
            backends.append(("torch_cuda", torch.device("cuda")))
            out["cuda_device"] = torch.cuda.get_device_name(0)
    except ImportError:
        torch = None
    backends = [b for b in backends if not only or b[0] in only]
    for size in sizes:
        idx = rng.integers(0, len(base["mass"]), size)
        data = [base[k][idx] for k in ARGS]
        ref_np = None
        for name, dev in backends:
            args = data if dev is None else [torch.as_tensor(a, device=dev) for a in data]
            sync = torch.cuda.synchronize if dev is not None and dev.type == "cuda" else None
            res = cq.solve_batch(*args)  # warm-up (also the answer compared below)
            reps = 3 if size <= 100_000 else 2
            wall, cpu = timed(lambda a=args: cq.solve_batch(*a), reps, sync)
            entry = {"wall_s": wall, "solves_per_s": size / wall}
            if dev is None or dev.type == "cpu":
                entry.update(cpu_s=cpu, solves_per_cpu_s=size / cpu)
            forces = res.forces if dev is None else res.forces.cpu().numpy()
            if ref_np is None:
                ref_np = forces
            else:
                entry["max_abs_diff_vs_numpy_N"] = float(np.abs(forces - ref_np).max())
            st = res.status if dev is None else res.status.cpu().numpy()
            entry["status_counts"] = {
                str(cq.Status(s)): int((st == s).sum()) for s in set(st.tolist())
            }
            out.setdefault(name, {})[f"{size:.0e}"] = entry
            print(f"  {name:10s} B={size:.0e}: {size / wall / 1e6:.2f} M solves/s wall", flush=True)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="bench/results/cqp.json")
    p.add_argument("--n-single", type=int, default=200)
    p.add_argument("--sizes", type=float, nargs="+", default=[1e4, 1e6])
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    p.add_argument("--skip-single", action="store_true")
    p.add_argument("--backends", nargs="+", choices=["numpy", "torch_cpu", "torch_cuda"])
    a = p.parse_args()
    t0 = time.perf_counter()
    rng = np.random.default_rng(12345)
    base = ref.random_instances(rng, 20000)
    res: dict = {
        "machine": machine(CQP_PACKAGES, threads=1),
        "problem": {
            "rho": cq.RHO,
            "gravity": cq.GRAVITY,
            "distribution": "Table I blocks, K=1..3 ground contacts, tool 0.5-5 N",
        },
    }
    try:
        import cvxpy  # noqa: F401
        import piqp  # noqa: F401

        have_single = not a.skip_single
    except ImportError:
        have_single = False
    if have_single:
        print("single-instance solvers ...", flush=True)
        res["single"] = bench_single(base, a.n_single)
        for key in ("median_us", "median_cpu_us"):
            print(f"  {key}:", {k: round(v, 1) for k, v in res["single"][key].items()})
    print("batched ...", flush=True)
    res["batched"] = bench_batched(base, [int(s) for s in a.sizes], a.device, rng, a.backends)
    goals = {}
    if have_single:
        s = res["single"]
        goals["piqp_speedup_vs_rebuilt_ge_300_wall"] = s["speedup_piqp_vs_cvxpy_rebuilt"] >= 300
        goals["piqp_speedup_vs_rebuilt_ge_300_cpu"] = s["speedup_piqp_vs_cvxpy_rebuilt_cpu"] >= 300
        goals["piqp_agrees_with_cvxpy_1e-6_N"] = s["max_force_error_N"]["piqp_vs_cvxpy"] <= 1e-6
    b = res["batched"]
    cpu_rates = [e.get("solves_per_cpu_s", 0) for e in b.get("numpy", {}).values()]
    cpu_rates += [e.get("solves_per_cpu_s", 0) for e in b.get("torch_cpu", {}).values()]
    goals["batched_ge_2e6_per_cpu_core_s"] = max(cpu_rates, default=0) >= 2e6
    goals["batched_exact_1e-8_N"] = b["max_force_error_vs_kkt_reference_N"] <= 1e-8
    res["goals"] = goals
    res["machine"]["loadavg_end"] = list(os.getloadavg())
    res["runtime_s"] = time.perf_counter() - t0
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2, default=float) + "\n")
    print(f"wrote {out} ({res['runtime_s']:.0f} s); goals: {goals}")


if __name__ == "__main__":
    main()
