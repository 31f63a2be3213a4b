"""The GPU driver (bench/gpu_all.py, bench/gpu_all.sh, bench/gpu_carry.py) on CPU: the
two-call bundle with a small stand-in archive, and every stage at a tiny size end to end
with a second call that redoes nothing; so a GPU machine is never spent on a bug a CPU run
finds."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench import gpu_all, gpu_carry  # noqa: E402

CALL_TIMEOUT = 300
"""s for one driver call that runs the check stage (seconds here; its imports of every
simulator and torch took ~50 s on a loaded 2-core machine)."""
PART = 120_000
"""Bytes of a part of the stand-in split archive (~200 kB): two parts, two calls."""
PROBES = "drc_small_probe,drc_split_probe"
"""The stand-in packages the bundle test's check stage imports."""
TINY_TIMEOUT = 3600
"""s for every stage at the tiny size on the 2-core VM (Warp kernels cached by the backend
tests; a cold cache compiles for minutes more)."""


def _call(carry: Path, *args: str, stash: Path, out: Path) -> subprocess.CompletedProcess:
    """One device call as `bash CARRY/gpu_all.sh ARGS` with this Python."""
    env = {**os.environ, "DRC_GPU_STASH": str(stash), "OUT": str(out), "PYTHON": sys.executable}
    env.pop("PYTHONPATH", None)  # the call runs the carried project alone
    driver = ["--device", "cpu", "--stages", "check", "--probe-modules", PROBES]
    return subprocess.run(
        ["bash", str(carry / "gpu_all.sh"), *args, "--", *driver],
        env=env,
        capture_output=True,
        text=True,
        timeout=CALL_TIMEOUT,
    )


def _stand_in_site(root: Path) -> Path:
    """A site folder of two packages: `drc_small_probe` (in the small archive) and
    `drc_split_probe` (the archive that is split in two, as Warp's is)."""
    site = root / "site"
    (site / "drc_small_probe").mkdir(parents=True)
    (site / "drc_small_probe" / "__init__.py").write_text("VERSION = 'small'\n")
    big = site / "drc_split_probe"
    big.mkdir()
    (big / "__init__.py").write_text("VERSION = 'split'\n")
    (big / "payload.bin").write_bytes(os.urandom(200_000))  # incompressible: parts of size
    (site / "drc_split_probe-1.0.dist-info").mkdir()
    return site


def test_the_bundle_installs_across_two_calls_and_a_bare_machine_resumes(tmp_path):
    """Call 1 installs the small archive and waits for the split one's second part; call 2
    joins and installs it; a bare machine given the returned tarball resumes its stages."""
    carry = tmp_path / "carry"
    split = ("drc_split_probe", "drc_split_probe-")
    labels = tmp_path / "labels" / "0123456789abcdef"  # a label cache of one episode
    labels.mkdir(parents=True)
    (labels / "config.json").write_text("{}")
    (labels / "00001000.npz").write_bytes(b"stand-in")
    site_in = _stand_in_site(tmp_path)
    sizes = gpu_carry.prepare(
        carry, tmp_path / "wheels", REPO, split, site=site_in, part_bytes=PART, labels=labels.parent
    )
    assert sorted(sizes) == ["a", "b", "checkout"] and sizes["b"] > PART // 2
    assert (carry / "b" / gpu_carry.LABELS_ARCHIVE).exists()  # the last call carries them
    stash, out = tmp_path / "stash", tmp_path / "out1"
    first = _call(carry / "a", stash=stash, out=out)
    assert first.returncode == 0, first.stderr[-3000:]
    site = stash / "site"
    assert (site / "drc_small_probe" / "__init__.py").exists()
    assert not (site / "drc_split_probe").exists()
    assert "waiting for 1 of 2 parts" in first.stdout
    imports = json.loads((stash / "drc" / "runs" / "gpu-all" / "probe.json").read_text())["imports"]
    assert imports["drc_small_probe"] == "ok" and imports["drc_split_probe"].startswith("error")
    second = _call(carry / "b", stash=stash, out=tmp_path / "out2")
    assert second.returncode == 0, second.stderr[-3000:]
    assert (site / "drc_split_probe" / "payload.bin").stat().st_size == 200_000
    carried = site / gpu_all.LABELS / "0123456789abcdef" / "00001000.npz"
    assert carried.read_bytes() == b"stand-in"  # where the calibrate stage reads them
    imports = json.loads((stash / "drc" / "runs" / "gpu-all" / "probe.json").read_text())["imports"]
    assert imports["drc_split_probe"] == "ok"
    stages = json.loads((stash / "drc" / "runs" / "gpu-all" / "stages.json").read_text())
    assert stages["check"]["attempts"] == 2 and stages["check"]["status"] == "ok"

    gpu_carry.merge(tmp_path / "out2" / gpu_all.TARBALL, tmp_path / "results", carry / "state")
    bare = _call(
        carry / "a", str(carry / "a"), str(carry / "state"), stash=tmp_path / "s2", out=out
    )
    assert bare.returncode == 0, bare.stderr[-3000:]
    assert "state restored" in bare.stdout
    resumed = json.loads((tmp_path / "s2" / "drc" / "runs" / "gpu-all" / "stages.json").read_text())
    assert resumed["check"]["attempts"] == 3


def test_a_corrupt_part_is_refused_not_installed(tmp_path):
    carry = tmp_path / "carry"
    split = ("drc_split_probe", "drc_split_probe-")
    gpu_carry.prepare(
        carry, tmp_path / "wheels", REPO, split, site=_stand_in_site(tmp_path), part_bytes=PART
    )
    part = carry / "b" / f"{gpu_carry.SPLIT_ARCHIVE}.part2"
    data = bytearray(part.read_bytes())
    data[10] ^= 0xFF
    part.write_bytes(bytes(data))
    parts = tmp_path / "stash" / "parts"
    parts.mkdir(parents=True)
    for d in ("a", "b"):
        for f in (carry / d).iterdir():
            (parts / f.name).write_bytes(f.read_bytes())
    status = gpu_all.install(tmp_path / "stash")
    assert status[gpu_carry.SMALL_ARCHIVE] == "installed now"
    assert status[gpu_carry.SPLIT_ARCHIVE].startswith("corrupt")
    assert not (tmp_path / "stash" / "site" / "drc_split_probe").exists()


def test_stages_go_in_value_order_untried_before_retried():
    ledger = gpu_all.Ledger(Path(os.devnull))
    ledger.stages = {"dataset_warp": {"status": "failed"}, "warp_gpu": {"status": "ok"}}
    names = [s.name for s in gpu_all.STAGES]
    got = [s.name for s in gpu_all.order(ledger, names)]
    assert got[0] == "check" and got[-1] == "dataset_warp" and "warp_gpu" not in got
    assert got[1:-1] == [n for n in names if n not in ("check", "dataset_warp", "warp_gpu")]


@pytest.mark.slow
def test_every_stage_runs_tiny_on_cpu_and_a_second_call_redoes_nothing(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "out"
    argv = [sys.executable, str(REPO / "bench" / "gpu_all.py"), "--device", "cpu", "--tiny"]
    argv += ["--runs", str(runs), "--out", str(out), "--deadline", str(TINY_TIMEOUT)]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=TINY_TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    stages = json.loads((runs / "stages.json").read_text())
    logs = {n: (runs / "logs" / f"{n}.log").read_text()[-2000:] for n in stages}
    assert {n: s["status"] for n, s in stages.items()} == dict.fromkeys(
        [s.name for s in gpu_all.STAGES], "ok"
    ), logs
    results = runs / "results"
    dataset = json.loads((results / "gpu_dataset.json").read_text())
    assert dataset["warp-cpu"]["in_contact_transitions"] > 0
    assert dataset["mujoco-cpu"]["in_contact_transitions"] > 0
    warp = json.loads((results / "warp_gpu.json").read_text())["cpu"]
    assert [c["worlds"] for c in warp["cases"] if c["mode"] == "backend"] == [2]
    assert warp["batch_check"]["diverging_world"]["status"] == "rejected"
    mujoco = json.loads((results / "mujoco_gpu.json").read_text())["cpu"]
    assert [r["worlds"] for r in mujoco["throughput"]] == [2]
    assert mujoco["batch_check"]["diverging_world"]["status"] == "rejected"
    runs_ = json.loads((results / "training.json").read_text())["runs"]
    modes = {(r["mode"], r["batch_size"]) for r in runs_[-1]["results"]}
    assert modes == {("before", 8), ("after", 8)}
    assert (runs / "paper" / "eval" / "same" / "eval.json").exists()
    searched = runs / "calibrate-warp" / "start-0" / "evaluations.jsonl"
    assert len(searched.read_text().splitlines()) >= 2  # calibrate.max_evaluations, tiny
    changed = json.loads((results / "changed.json").read_text())
    assert set(changed) == set(gpu_all.RESULT_FILES)

    with tarfile.open(out / gpu_all.TARBALL) as tar:
        names = set(tar.getnames())
    assert (out / gpu_all.TARBALL).stat().st_size <= gpu_all.TARBALL_MAX
    assert {"stages.json", "results/warp_gpu.json", "paper/train/best.pt"} <= names
    assert "calibrate-warp/start-0/cma.pkl" in names  # the search resumes from what returns
    assert not any(n.endswith(".h5") for n in names)
    here = tmp_path / "bench-results"  # a copy of bench/results, merged into
    here.mkdir()
    for name in gpu_all.RESULT_FILES:
        if (REPO / "bench" / "results" / name).exists():
            (here / name).write_bytes((REPO / "bench" / "results" / name).read_bytes())
    gpu_carry.merge(out / gpu_all.TARBALL, here, tmp_path / "state")
    assert json.loads((here / "warp_gpu.json").read_text())["cpu"] == warp
    assert json.loads((here / "training.json").read_text())["runs"] == runs_
    assert (tmp_path / "state" / gpu_all.TARBALL).exists()  # what the next call carries

    again = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=CALL_TIMEOUT)
    assert again.returncode == 0, again.stderr[-3000:]
    after = json.loads((runs / "stages.json").read_text())
    assert all(after[n]["attempts"] == 1 for n in after if n != "check"), after
