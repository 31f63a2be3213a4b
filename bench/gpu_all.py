"""Every GPU figure on a bare device machine, in order of value, each under its own time
limit, resumable across calls: the one driver `bench/gpu_all.sh` starts (bench/README.md,
"GPU runs", says how to carry and call it).

Stages (value order; `STAGES`):
    check           the GPU, the imports and their versions (every call: what it finds decides
                    which stages can run this call)
    calibrate_warp  the search of Newton/Warp's three-set refit (`drc calibrate --config
                    configs/calibrate-warp.toml`, `calibrate.search_only`) on the machine's CPU
                    cores, one worker process a core, against Drake's labels carried in
                    `calib-reference.tar.gz` (`bench/gpu_carry.py prepare --labels`); the
                    search resumes across calls and, from the returned `evaluations.jsonl`
                    and `cma.pkl`, on any machine, where the same run without search_only
                    chooses, reports and writes the calibrated config
    dataset_warp    Newton's paper-size dataset end to end (bench/gpu_dataset.py)
    dataset_mujoco  MuJoCo Warp's paper-size dataset end to end (bench/gpu_dataset.py)
    warp_gpu        Newton throughput at 1/64/1,024/4,096 worlds with the time split, and the
                    batched-vs-alone check (bench/warp_gpu.py)
    mujoco_gpu      MuJoCo Warp against MuJoCo C, and its throughput at the same world counts
                    with the split (bench/mujoco_gpu.py)
    training        training windows/s before/after at batch 64/1,024/4,096 (bench/training.py)
    paper           the paper-scale run's GPU half (docs/results/paper-scale/run.sh with
                    STAGES="data train eval_same": data by the stream executor on MuJoCo Warp)

Everything lives under `--runs` (default runs/gpu-all): `stages.json` (each stage's status,
seconds, exit code, attempts), `results/` (the result JSONs, seeded from bench/results so a
device section merges into the whole file; `changed.json` names what this machine added),
`logs/`, and `paper/` (the paper-scale RUN). A stage that finished is skipped by the next
call; one that failed or ran out of time is tried again after the stages not yet tried; one
whose imports are missing (the wheels still to come) waits. After every stage, and every
minute during one, `--out` ($OUT) gets one tarball `gpu-all.tar.gz` (≤ 16 MiB: stages,
results, logs, the checkpoints where they fit, plots) that `bench/gpu_carry.py merge`
unpacks here.

    python3 bench/gpu_all.py                                   # on the GPU machine
    python3 bench/gpu_all.py --device cpu --tiny --runs /tmp/g # the same stages, tiny, on CPU

Standard library only: it runs before the carried wheels are checked.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULT_FILES = ("gpu_dataset.json", "warp_gpu.json", "mujoco_gpu.json", "training.json")
"""The result files stages write, seeded from bench/results (their other sections kept)."""
TARBALL = "gpu-all.tar.gz"
TARBALL_MAX = 16 * 2**20
"""Bytes: the most one file may have to come back from the device machine."""
LOG_TAIL = 256 * 2**10
"""Bytes of each stage's log kept in the tarball (its end)."""
REPACK_S = 60.0
"""Seconds between tarballs while a stage runs (its partial results survive a hard stop)."""
STOP_GRACE_S = 20.0
"""Seconds a stage has after SIGINT (generation keeps its finished shards) before SIGKILL."""
WORLDS = "1,64,1024,4096"
PAPER_WORLDS = 4096
"""MuJoCo Warp worlds per batch in the paper-scale data stage on a GPU."""
TINY_SETS = (
    "tool.cells=2",
    "policy.settle_time=0.1",
    "camera.points=32",
    "camera.width=48",
    "camera.height=36",
)
"""Config overrides of a tiny run (as tests/conftest.py's TINY: kernels other tests cached)."""
LABELS = "calib-reference"
"""The folder `calib-reference.tar.gz` unpacks to in the stash's site: the calibration label
cache (`calibrate.cache`) with Drake's labels of the fit set."""
CALIBRATE_TINY_SETS = (
    "calibrate.fit.episodes=6",
    "calibrate.max_evaluations=2",
    "policy.max_steps=8",
)
"""Overrides of the tiny calibrate stage: one episode of each (primitive, shape), two
evaluations, short episodes (the reference labels are simulated where none are carried)."""
PROBE_MODULES = (
    "numpy",
    "pydantic",
    "h5py",
    "torch",
    "piqp",
    "warp",
    "newton",
    "mujoco",
    "mujoco_warp",
    "sims",
    "learning",
)


@dataclass
class Context:
    """What a stage's command is made of: the device, the size, the directories."""

    device: str
    tiny: bool
    runs: Path
    stash: Path | None = None
    """Where gpu_all.sh gathered the carried files (DRC_GPU_STASH); None: not run by it."""
    python: str = sys.executable
    workers: int = max(1, (os.cpu_count() or 2) - 2)
    probe_modules: tuple[str, ...] = PROBE_MODULES

    @property
    def results(self) -> Path:
        return self.runs / "results"


@dataclass(frozen=True)
class Stage:
    """One figure: the modules it imports, the seconds it needs at the least (it starts only
    with that much of the call left) and at the most (then it is stopped), its command (argv
    and extra environment); `always`: run on every call (the check)."""

    name: str
    needs: tuple[str, ...]
    need_s: float
    limit_s: float
    command: Callable[[Context], tuple[list[str], dict[str, str]]]
    always: bool = False


def _probe_cmd(c: Context) -> tuple[list[str], dict[str, str]]:
    argv = [c.python, str(Path(__file__).resolve()), "--device", c.device]
    argv += ["--probe-modules", ",".join(c.probe_modules)]
    return [*argv, "--probe", str(c.runs / "probe.json")], {}


def _sets(c: Context, *extra: str) -> list[str]:
    return [a for s in ((*TINY_SETS, *extra) if c.tiny else extra) for a in ("--set", s)]


def _calibrate_warp_cmd(c: Context) -> tuple[list[str], dict[str, str]]:
    """The refit's search on the CPU cores (Warp's CPU device: the episodes the same as on the
    2-core machine, so the search resumes there), resumed from runs/calibrate-warp."""
    carried = c.stash / "site" / LABELS if c.stash is not None else None
    labels = carried if carried is not None and carried.is_dir() else c.runs / LABELS
    out = c.runs / "calibrate-warp"
    fields = (
        *(CALIBRATE_TINY_SETS if c.tiny else ()),
        f'calibrate.cache="{labels}"',
        f"calibrate.workers={1 if c.tiny else c.workers + 1}",  # 30 episodes: 2 each on 15
        "calibrate.search_only=true",
        f'calibrate.out="{out}"',
        f'calibrate.config_out="{out / "warp.toml"}"',
        'sim.device="cpu"',
    )
    argv = [c.python, "-m", "drc", "calibrate", "--config", "configs/calibrate-warp.toml"]
    return [*argv, *_sets(c, *fields)], {"OMP_NUM_THREADS": "1"}


def _dataset_cmd(backend: str) -> Callable[[Context], tuple[list[str], dict[str, str]]]:
    def cmd(c: Context) -> tuple[list[str], dict[str, str]]:
        size = ["--worlds", "4", "--episodes", "8", "--steps", "5", "--shard", "4"]
        engine = ['sim.mujoco.engine="warp"'] if backend == "mujoco" else []
        argv = [
            c.python,
            "bench/gpu_dataset.py",
            "--backend",
            backend,
            "--device",
            c.device,
            *(size if c.tiny else []),
            "--workers",
            str(1 if c.tiny else c.workers),
            "--data",
            str(c.runs / "tmp" / f"dataset-{backend}"),
            "--out",
            str(c.results / "gpu_dataset.json"),
            *_sets(c, *engine),
        ]
        return argv, {}

    return cmd


def _warp_gpu_cmd(c: Context) -> tuple[list[str], dict[str, str]]:
    size = ["--worlds", "2", "--tool-cells", "2", "--steps", "3"] if c.tiny else []
    argv = [c.python, "bench/warp_gpu.py", "--device", c.device, "--worlds", WORLDS, *size]
    return [*argv, "--check-batch", "--out", str(c.results / "warp_gpu.json")], {}


def _mujoco_gpu_cmd(c: Context) -> tuple[list[str], dict[str, str]]:
    size = ["--episodes", "2", "--worlds", "2", "--max-steps", "4", "--tool-cells", "2"]
    argv = [c.python, "bench/mujoco_gpu.py", "--device", c.device, "--worlds", WORLDS]
    argv += [*(size if c.tiny else []), "--check-batch"]
    return [*argv, "--out", str(c.results / "mujoco_gpu.json")], {}


def _training_cmd(c: Context) -> tuple[list[str], dict[str, str]]:
    if c.tiny:
        size = ["--batch-size", "8", "--steps", "1", "--warmup", "1", "--seeds", "0"]
        size += ["--threads", "1", "--models", "cpu-small"]
    else:
        size = ["--batch-size", "64,1024,4096", "--models", "default"]
    argv = [c.python, "bench/training.py", "--devices", c.device, "--modes", "before,after"]
    return [*argv, *size, "--out", str(c.results / "training.json")], {}


def _paper_cmd(c: Context) -> tuple[list[str], dict[str, str]]:
    """run.sh's GPU half; its data on the device through the stream executor (MuJoCo Warp,
    the calibrated options)."""
    worlds = 8 if c.tiny else PAPER_WORLDS
    data_set = [
        f'sim.device="{c.device}"',
        'sim.mujoco.engine="warp"',
        'generate.executor="stream"',
        f"sim.mujoco.worlds={worlds}",
    ]
    env = {
        "RUN": str(c.runs / "paper"),
        "STAGES": "data train eval_same",
        "DRC": f"{c.python} -m drc",
        "DEVICE": c.device,
        "WORKERS": str(1 if c.tiny else c.workers),
        "DATA_SET": " ".join(_sets(c, *data_set, *(["policy.max_steps=8"] if c.tiny else []))),
    }
    if c.tiny:
        env.update(CONFIG="configs/quickstart.toml", EPISODES="24", EPOCHS="1")
    return ["bash", "docs/results/paper-scale/run.sh"], env


STAGES = (
    Stage("check", (), 10, 180, _probe_cmd, always=True),
    Stage("calibrate_warp", ("warp", "newton", "sims"), 120, 570, _calibrate_warp_cmd),
    Stage("dataset_warp", ("warp", "newton", "sims"), 180, 540, _dataset_cmd("warp")),
    Stage("dataset_mujoco", ("warp", "mujoco_warp", "sims"), 180, 540, _dataset_cmd("mujoco")),
    Stage("warp_gpu", ("warp", "newton", "sims"), 240, 570, _warp_gpu_cmd),
    Stage("mujoco_gpu", ("warp", "mujoco_warp", "sims"), 240, 570, _mujoco_gpu_cmd),
    Stage("training", ("torch", "learning"), 180, 570, _training_cmd),
    Stage("paper", ("torch", "mujoco_warp", "learning", "piqp"), 90, 1e9, _paper_cmd),
)
"""Value order: the Warp refit's search (an open issue's figure), the datasets, the
throughput figures, training, the paper-scale run (which takes what the call has left: run.sh
resumes each of its stages on the next call)."""


@dataclass
class Ledger:
    """stages.json: per stage its status (ok, failed, timeout; waiting and no_time are not
    attempts), seconds summed over attempts, last exit code, attempts, host."""

    path: Path
    stages: dict[str, dict] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path) -> Ledger:
        return cls(path, json.loads(path.read_text()) if path.exists() else {})

    def status(self, name: str) -> str | None:
        return self.stages.get(name, {}).get("status")

    def record(self, name: str, status: str, **fields: object) -> None:
        entry = self.stages.setdefault(name, {"attempts": 0, "seconds": 0.0})
        if status in ("ok", "failed", "timeout"):
            entry["attempts"] += 1
            entry["seconds"] = round(entry["seconds"] + float(fields.pop("seconds", 0.0)), 1)
        entry.update(status=status, host=socket.gethostname(), **fields)
        _write_json(self.path, self.stages)


def order(ledger: Ledger, names: list[str]) -> list[Stage]:
    """The stages to try this call, in value order: those never attempted (or waiting) first,
    then those that failed or ran out of time; finished ones are left out."""
    chosen = [s for s in STAGES if s.name in names]
    fresh = [s for s in chosen if ledger.status(s.name) not in ("ok", "failed", "timeout")]
    retry = [s for s in chosen if ledger.status(s.name) in ("failed", "timeout")]
    return [s for s in chosen if s.always] + [s for s in fresh + retry if not s.always]


def run_stage(stage: Stage, ctx: Context, seconds: float, out: Path | None) -> tuple[str, int]:
    """Run a stage's command for at most `seconds` (SIGINT, then SIGKILL after STOP_GRACE_S),
    its output into logs/<name>.log; the tarball renewed every REPACK_S. (status, exit)."""
    argv, extra = stage.command(ctx)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", **extra}
    log_path = ctx.runs / "logs" / f"{stage.name}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("a") as log:
        log.write(f"\n== {time.strftime('%Y-%m-%dT%H:%M:%S')} {' '.join(argv)}\n")
        log.write("".join(f"   {k}={v}\n" for k, v in extra.items()))
        log.flush()
        proc = subprocess.Popen(
            argv, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        t0 = last_pack = time.monotonic()
        while proc.poll() is None:
            if time.monotonic() - t0 > seconds:
                _stop(proc)
                return "timeout", proc.returncode
            if out is not None and time.monotonic() - last_pack > REPACK_S:
                pack(ctx.runs, out)
                last_pack = time.monotonic()
            time.sleep(0.5)
    return ("ok" if proc.returncode == 0 else "failed"), proc.returncode


def _stop(proc: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGINT, STOP_GRACE_S), (signal.SIGKILL, 10.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(wait)
            return
        except subprocess.TimeoutExpired:
            continue


def drive(ctx: Context, names: list[str], deadline_s: float, out: Path | None) -> dict[str, dict]:
    """Run this call's stages (`order`) within `deadline_s` seconds of the call's start
    (DRC_GPU_T0, the epoch second gpu_all.sh began; else now); returns stages.json."""
    began = float(os.environ.get("DRC_GPU_T0", time.time()))
    t0 = time.monotonic() - max(0.0, time.time() - began)
    ctx.runs.mkdir(parents=True, exist_ok=True)
    (ctx.runs / "probe.json").unlink(missing_ok=True)  # this call's check decides
    _seed_results(ctx.results)
    ledger = Ledger.load(ctx.runs / "stages.json")
    for stage in order(ledger, names):
        left = deadline_s - (time.monotonic() - t0)
        missing = _missing(ctx.runs / "probe.json", stage.needs)
        if missing:
            ledger.record(stage.name, "waiting", missing=missing)
            continue
        if left < stage.need_s:
            ledger.record(stage.name, "no_time", seconds_left=round(left, 1))
            continue
        t = time.monotonic()
        print(f"gpu_all: {stage.name} (at most {min(stage.limit_s, left):.0f} s)", flush=True)
        status, code = run_stage(stage, ctx, min(stage.limit_s, left), out)
        seconds = time.monotonic() - t
        ledger.record(stage.name, status, seconds=seconds, exit=code, this_call_s=seconds)
        print(f"gpu_all: {stage.name} {status} after {seconds:.0f} s (exit {code})", flush=True)
        _mark_changed(ctx.results)
        if out is not None:
            pack(ctx.runs, out)
    if out is not None:
        pack(ctx.runs, out)
    return ledger.stages


def _missing(probe_path: Path, needs: tuple[str, ...]) -> list[str]:
    """What a stage needs that this call's check did not find: modules that did not import,
    "gpu" where the device is CUDA and torch or Warp saw none (all, if no check ran)."""
    if not needs:
        return []
    probe = json.loads(probe_path.read_text()) if probe_path.exists() else {}
    imports = probe.get("imports", {})
    missing = [m for m in needs if not str(imports.get(m, "")).startswith("ok")]
    return missing if probe.get("device_ok") else ["gpu", *missing]


def _seed_results(results: Path) -> None:
    """Copy bench/results' files into results/ once, and remember them (`seed/`)."""
    (results / "seed").mkdir(parents=True, exist_ok=True)
    for name in RESULT_FILES:
        src = REPO / "bench" / "results" / name
        if src.exists() and not (results / name).exists():
            (results / name).write_bytes(src.read_bytes())
            (results / "seed" / name).write_bytes(src.read_bytes())


def _mark_changed(results: Path) -> None:
    """results/changed.json: per result file, the top-level keys this machine added or
    changed against the seed (what `gpu_carry.py merge` takes)."""
    changed = {}
    for name in RESULT_FILES:
        path, seed = results / name, results / "seed" / name
        if not path.exists():
            continue
        try:
            now = json.loads(path.read_text())
        except json.JSONDecodeError:
            continue  # being written; the next mark sees it whole
        before = json.loads(seed.read_text()) if seed.exists() else {}
        keys = [k for k in now if now[k] != before.get(k)]
        if keys:
            changed[name] = keys
    _write_json(results / "changed.json", changed)


def pack(runs: Path, out: Path) -> Path:
    """out/gpu-all.tar.gz of everything small under `runs` (JSON, logs' ends, plots,
    checkpoints), at most TARBALL_MAX bytes: what does not fit (largest first: checkpoints,
    then plots) is named in the tarball's packed.json instead."""
    keep, left_out = _pack_list(runs)
    out.mkdir(parents=True, exist_ok=True)
    while True:
        data = _tar(runs, keep, left_out)
        if len(data) <= TARBALL_MAX or not keep:
            break
        big = max((p for p in keep if p.suffix in (".pt", ".png")), key=_size, default=None)
        big = big or max(keep, key=_size)
        keep.remove(big)
        left_out.append(f"{big.relative_to(runs)} ({_size(big)} bytes: over the tarball's size)")
    tmp = out / (TARBALL + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, out / TARBALL)
    return out / TARBALL


def _size(p: Path) -> int:
    return p.stat().st_size


def _pack_list(runs: Path) -> tuple[list[Path], list[str]]:
    keep, left_out = [], []
    small = {".json", ".jsonl", ".png", ".csv", ".txt", ".md", ".toml", ".log", ".pkl"}
    for p in sorted(runs.rglob("*")):
        if not p.is_file() or "tmp" in p.relative_to(runs).parts or p.name.endswith(".tmp"):
            continue
        if p.suffix == ".pt" or (p.suffix in small and ".h5" not in p.name):
            if p.suffix == ".pt" and _size(p) > TARBALL_MAX:
                left_out.append(f"{p.relative_to(runs)} ({_size(p)} bytes: over 16 MiB)")
                continue
            keep.append(p)
    return keep, left_out


def _tar(runs: Path, files: list[Path], left_out: list[str]) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for p in files:
            rel = str(p.relative_to(runs))
            if p.suffix == ".log" and _size(p) > LOG_TAIL:
                with p.open("rb") as f:
                    f.seek(-LOG_TAIL, os.SEEK_END)
                    _add_bytes(tar, rel, f.read())
            else:
                tar.add(p, arcname=rel)
        info = {"host": socket.gethostname(), "time": time.time(), "left_out": left_out}
        _add_bytes(tar, "packed.json", json.dumps(info, indent=1).encode())
    return buf.getvalue()


def _add_bytes(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size, info.mtime = len(data), int(time.time())
    tar.addfile(info, io.BytesIO(data))


def _write_json(path: Path, obj: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    os.replace(tmp, path)


def probe(path: Path, device: str, modules: tuple[str, ...] = PROBE_MODULES) -> int:
    """The `check` stage: which of `modules` import (with versions) and what GPUs torch and
    Warp see; exit 1 when `device` is CUDA and a framework that imported sees none."""
    import importlib

    report: dict[str, object] = {"host": socket.gethostname(), "python": sys.version}
    imports: dict[str, str] = {}
    for name in modules:
        try:
            mod = importlib.import_module(name)
            imports[name] = f"ok {getattr(mod, '__version__', '')}".strip()
        except Exception as err:  # a missing or broken wheel: the stages needing it wait
            imports[name] = f"error {type(err).__name__}: {err}"
    report["imports"] = imports
    gpus = {}  # framework → GPUs it sees, for those that imported
    if "torch" in sys.modules:
        torch = sys.modules["torch"]
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        report["torch_cuda"] = [torch.cuda.get_device_name(i) for i in range(n)]
        gpus["torch"] = n
    if "warp" in sys.modules:
        wp = sys.modules["warp"]
        wp.config.quiet = True
        wp.init()
        report["warp_devices"] = [str(d) for d in wp.get_devices()]
        gpus["warp"] = wp.get_cuda_device_count()
    if shutil.which("nvidia-smi"):
        smi = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, check=False)
        report["nvidia_smi"] = (smi.stdout + smi.stderr).strip()
    cuda_ok = not device.startswith("cuda") or (bool(gpus) and all(gpus.values()))
    report["device"], report["device_ok"] = device, bool(cuda_ok)
    _write_json(path, report)
    print(json.dumps(report, indent=1))
    return 0 if cuda_ok else 1


def install(stash: Path) -> dict[str, str]:
    """Put what the calls carried so far to use: the carried files gathered in
    stash/parts (SHA256SUMS names each archive and its parts), each archive whose parts are
    all there checked and unpacked into stash/site once, and a returned tarball (state)
    unpacked into runs/gpu-all where this machine holds none. Returns archive → status."""
    import hashlib

    parts, site = stash / "parts", stash / "site"
    site.mkdir(parents=True, exist_ok=True)
    sums = _read_sums(parts / "SHA256SUMS")
    status = {}
    for archive, (digest, pieces) in sums.items():
        marker = site / f".installed-{archive}-{digest[:16]}"
        if marker.exists():
            status[archive] = "installed"
            continue
        have = [parts / p for p in pieces if (parts / p).exists()]
        if len(have) < len(pieces):
            status[archive] = f"waiting for {len(pieces) - len(have)} of {len(pieces)} parts"
            continue
        h = hashlib.sha256()
        for p in have:
            h.update(p.read_bytes())
        if h.hexdigest() != digest:
            status[archive] = "corrupt (SHA-256 differs): carry its parts again"
            continue
        joined = io.BytesIO(b"".join(p.read_bytes() for p in have))
        with tarfile.open(fileobj=joined, mode="r:*") as tar:  # xz or gzip
            tar.extractall(site, filter="data")
        marker.touch()
        status[archive] = "installed now"
    state = parts / TARBALL
    runs = REPO / "runs" / "gpu-all"
    if state.exists() and not (runs / "stages.json").exists():
        runs.mkdir(parents=True, exist_ok=True)
        with tarfile.open(state, "r:gz") as tar:
            tar.extractall(runs, filter="data")
        status[TARBALL] = "state restored"
    print(json.dumps(status, indent=1), flush=True)
    return status


def _read_sums(path: Path) -> dict[str, tuple[str, list[str]]]:
    """SHA256SUMS lines `digest  archive  part part ...` (one digest of the joined parts)."""
    out = {}
    if path.exists():
        for line in path.read_text().splitlines():
            digest, archive, *pieces = line.split()
            out[archive] = (digest, pieces or [archive])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--device", default="cuda", help="cuda (the GPU machine) or cpu (a test)")
    p.add_argument("--tiny", action="store_true", help="a few worlds and steps (a CPU test)")
    p.add_argument("--runs", type=Path, default=REPO / "runs" / "gpu-all")
    p.add_argument("--out", type=Path, default=os.environ.get("OUT"), help="tarball folder")
    p.add_argument("--deadline", type=float, default=540.0, help="seconds for this call")
    p.add_argument("--stages", default=",".join(s.name for s in STAGES))
    p.add_argument("--probe-modules", default=",".join(PROBE_MODULES), help="what check imports")
    p.add_argument("--install", type=Path, metavar="STASH", help="unpack carried archives only")
    p.add_argument("--probe", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    modules = tuple(args.probe_modules.split(","))
    if args.probe:
        return probe(args.probe, args.device, modules)
    if args.install:
        install(args.install)
        return 0
    names = args.stages.split(",")
    unknown = sorted(set(names) - {s.name for s in STAGES})
    if unknown:
        p.error(f"--stages: {', '.join(unknown)} unknown; the stages: {_stage_names()}")
    stash = Path(os.environ["DRC_GPU_STASH"]) if os.environ.get("DRC_GPU_STASH") else None
    ctx = Context(args.device, args.tiny, args.runs.resolve(), stash, probe_modules=modules)
    stages = drive(ctx, names, args.deadline, args.out)
    print(json.dumps({k: v.get("status") for k, v in stages.items()}))
    return 0


def _stage_names() -> str:
    return ", ".join(s.name for s in STAGES)


if __name__ == "__main__":
    sys.exit(main())
