"""`drc train` under torchrun: a 2-process CPU (gloo) DDP run gives the single-process run's
checkpoint, and only rank 0 writes outputs. CPU only, tiny model."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

torch = pytest.importorskip("torch")

from learning import distributed  # noqa: E402
from learning.checkpoint import load_checkpoint  # noqa: E402
from learning.model import build_model  # noqa: E402
from learning.synthetic import write_synthetic_dataset  # noqa: E402

DDP_ATOL = 1e-5
"""Max |parameter| difference DDP vs single process after the run. The two compute the same
gradient in a different float32 summation order (shard means averaged by an all-reduce vs
one batch mean), ~1e-7 relative; Adam turns each step's gradient into a step of ≈ lr
(≤ 1e-3 here), so rounding moves parameters by ≪ 1e-5, while a wrong shard or a missing
all-reduce moves them by ≈ lr."""
RUN = {
    "warmup_steps": 1,
    "log_every": 1,
    "batch_size": 8,
    "val_fraction": 0.25,
    "test_fraction": 0.0,
    "cloud_points": 12,
    "lr_schedule": "constant",
}
"""Training fields of the runs compared here, besides the tiny model (tests/conftest.py)."""


TORCHRUN = (sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes", "1")
TORCHRUN += ("--nproc_per_node", "2", "-m", "drc.cli")


@pytest.mark.slow
def test_ddp_two_processes_match_single_process(tmp_path, tiny_model):
    from drc.cli import main

    def _args(dataset, out, *extra: str, **kw) -> list[str]:
        args = ["train", "--dataset", str(dataset), "--out", str(out), "--epochs", "2", *extra]
        return args + tiny_model.with_(**RUN, **kw).set_args()

    data = write_synthetic_dataset(
        tmp_path / "data", episodes=4, num_steps=10, cloud_points=16, seed=3
    )
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"

    def torchrun(args: list[str]) -> subprocess.CompletedProcess:
        done = subprocess.run(
            [*TORCHRUN, *args],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
        return done

    # DDP: stop mid-epoch 1 (max_steps), resume to the end; single process: one go
    torchrun(_args(data, tmp_path / "ddp", max_steps=2))
    ddp = torchrun(_args(data, tmp_path / "ddp", "--resume", str(tmp_path / "ddp" / "last.pt")))
    assert main(_args(data, tmp_path / "single")) == 0

    a = load_checkpoint(tmp_path / "ddp" / "last.pt")
    b = load_checkpoint(tmp_path / "single" / "last.pt")
    # 18 training windows: 3 steps/epoch of 8, 8, 2 windows (the last: shards of 1 and 1)
    assert a["step"] == b["step"] == 6 and a["epoch"] == b["epoch"] == 2
    assert a["model"].keys() == b["model"].keys()  # the unwrapped module's state dict
    diff = max((a["model"][k] - b["model"][k]).abs().max().item() for k in a["model"])
    torch.manual_seed(a["train"]["seed"])
    init = build_model(a["train"]).state_dict()
    moved = max((a["model"][k] - init[k]).abs().max().item() for k in a["model"])
    print(f"max |param DDP − single| = {diff:.3e} (moved from init by up to {moved:.3e})")
    assert diff < DDP_ATOL < moved / 100, (diff, moved)
    for k, (sa, sb) in enumerate(
        zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values(), strict=True)
    ):
        assert torch.allclose(sa["exp_avg"], sb["exp_avg"], atol=1e-6, rtol=1e-4), k

    # one set of outputs, rank 0's: the same files as the single run, one TensorBoard
    # events file per launch
    files = {p.name for p in (tmp_path / "ddp").iterdir()}
    assert files == {p.name for p in (tmp_path / "single").iterdir()}, files
    assert len(list((tmp_path / "ddp" / "tb").iterdir())) == 2
    run = json.loads((tmp_path / "ddp" / "run.json").read_text())
    assert run["world_size"] == 2 and run["resumed_from"]
    assert json.loads((tmp_path / "single" / "run.json").read_text())["world_size"] == 1
    ha = json.loads((tmp_path / "ddp" / "history.json").read_text())
    hb = json.loads((tmp_path / "single" / "history.json").read_text())
    assert [h["step"] for h in ha] == [h["step"] for h in hb]
    for x, y in zip(ha, hb, strict=True):
        assert x["loss_pred"] == pytest.approx(y["loss_pred"], rel=1e-4)
    assert ddp.stdout.count("val epoch 2") == 1  # console lines from rank 0 only


def test_shard_weights_give_the_global_mean_gradient():
    """DDP averages rank gradients; shard-mean losses × weight reproduce the global batch
    mean for equal, unequal and empty shards (simulated ranks, no process group)."""
    w = torch.randn(3, requires_grad=True)
    x = torch.randn(7, 3, dtype=torch.float64).float()
    (g_ref,) = torch.autograd.grad((x @ w).pow(2).mean(), w)
    for world in (2, 3, 8):
        g = torch.zeros(3)
        for r in range(world):
            info = distributed.DistInfo(world, r, r)
            rows, weight = distributed.shard(torch.arange(7), info)
            (gr,) = torch.autograd.grad((x[rows] @ w).pow(2).mean() * weight, w)
            g += gr / world
        assert torch.allclose(g, g_ref, atol=1e-6), world


def test_batch_size_must_divide_by_world_size(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "3")
    monkeypatch.setenv("RANK", "0")
    with pytest.raises(ValueError, match=r"train\.batch_size = 8"):
        distributed.setup(torch.device("cpu"), 8)
