"""Generation as Ray tasks on a local 2-worker cluster: same dataset as the local executor,
and no episode lost or duplicated when a worker is killed mid-run."""

import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from sims.generate import generate
from sims.store import Dataset

ray = pytest.importorskip("ray", reason="Ray is installed with drc[ray] (CI installs it)")
pytest.importorskip("mujoco", reason="these runs use the MuJoCo backend")

from tests.test_store import tiny_config  # noqa: E402


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def same_dataset(a: Path, b: Path) -> None:
    ea = list(Dataset(a, verify=True).episodes())
    eb = list(Dataset(b, verify=True).episodes())
    assert [e.metadata["index"] for e in ea] == [e.metadata["index"] for e in eb]
    for x, y in zip(ea, eb, strict=True):
        for k in x.steps:
            np.testing.assert_array_equal(x.steps[k], y.steps[k], err_msg=k)


def test_ray_matches_the_local_executor(cluster, tmp_path):
    generate(tiny_config(tmp_path / "local"), progress=False)
    generate(tiny_config(tmp_path / "ray", executor="ray", workers=2), progress=False)
    same_dataset(tmp_path / "local", tmp_path / "ray")


def _shard_task_pids() -> list[int]:
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmd = (proc / "cmdline").read_bytes()
            except OSError:
                continue
            if b"ray::generate_shard" in cmd:
                pids.append(int(proc.name))
    return pids


def test_a_killed_worker_loses_no_episode(cluster, tmp_path):
    kw = {"episodes": 8, "episodes_per_shard": 2}
    killed: list[int] = []

    def kill_first_task_worker():
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            pids = _shard_task_pids()
            if pids:
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            time.sleep(0.05)

    killer = threading.Thread(target=kill_first_task_worker, daemon=True)
    killer.start()
    cfg = tiny_config(tmp_path / "ray", executor="ray", workers=2, **kw)
    cfg = cfg.model_copy(update={"policy": cfg.policy.model_copy(update={"max_steps": 8})})
    generate(cfg, progress=False)
    killer.join()
    assert killed, "no shard task was seen running"
    ref = cfg.model_copy(
        update={
            "generate": cfg.generate.model_copy(
                update={"executor": "local", "out": str(tmp_path / "ref")}
            )
        }
    )
    generate(ref, progress=False)
    same_dataset(tmp_path / "ref", tmp_path / "ray")
    assert Dataset(tmp_path / "ray").info["counts"]["episodes"] == 8
