"""learning/batches.py: grouped batches (each distinct observation encoded once) give the
per-window losses and gradients; the window draw of `train.windows_per_epoch`; resumed runs
continue the draw bitwise. Small synthetic datasets through the real store; CPU only."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from learning.batches import DeviceWindows, WindowDraw, group_bounds, group_size  # noqa: E402
from learning.checkpoint import load_checkpoint  # noqa: E402
from learning.config import TrainConfig  # noqa: E402
from learning.data import load_splits  # noqa: E402
from learning.losses import compute_losses, physical_scales  # noqa: E402
from learning.model import DRCModel, _LinearMax  # noqa: E402
from learning.train import train  # noqa: E402

H = 4
GROUPED_RTOL = 1e-10
"""Relative difference allowed between the grouped and the per-window loss and gradients,
in float64: the two sum the same per-window terms in another order (the grouped one adds
each observation's latent gradients from its windows before the encoder's backward), so
they differ by rounding alone, ~1e-16 per operation; a wrong gather (a window reading
another step's latent) changes them at O(1)."""
LINEAR_MAX_ATOL = 1e-12
"""float64: `_LinearMax` against linear + amax; the same products summed in another order."""
BF16_GRAD_RTOL = 0.05
"""Relative gradient error of a small PointNet under bfloat16 autocast (8 mantissa bits,
~0.4 % per rounding, a few dozen roundings) against float32; a wrong backward is O(1) off."""


@pytest.fixture(scope="module")
def windows(synthetic_dataset):
    """Training windows of a 10-episode dataset (10 steps each, 6 windows an episode)."""
    data = synthetic_dataset(episodes=10, num_steps=10, cloud_points=32, seed=3)
    cfg = TrainConfig(horizon=H, val_fraction=0.0, test_fraction=0.0, max_force=0.0)
    splits, norm, _ = load_splits(data, cfg, which=("train",))
    return splits["train"], norm


def per_window_losses(model, ws, rows, cfg):
    """The paper's losses (Sec. IV-A-2) written out for each window on its own: every window
    encodes its T+1 observations itself (no sharing), as training did before grouping."""
    steps = ws.window_steps(rows)
    a = {k: torch.as_tensor(ws.arrays[k][steps]) for k in ws.arrays if k in KEYS}
    a = {k: v.double() if v.is_floating_point() else v for k, v in a.items()}
    encoded = model.encode(a)  # (B, T+1, L)
    latents = model.rollout(encoded[:, 0], a["action"][:, :-1])
    out = model.heads(latents, detach_env=cfg.env_mlp_detach)
    delta = (out["delta"][:, 1:] - a["delta"][:, :-1]).pow(2).sum(-1).sum(1).mean()
    tool = out["tool"] - a["tool"]
    point = tool[..., :2].pow(2).sum(-1).sum(1).mean()
    force = tool[..., 2:].pow(2).sum(-1).sum(1).mean()
    target = encoded[:, 1:] if cfg.latent_target_grad else encoded[:, 1:].detach()
    consistency = (target - latents[:, 1:]).pow(2).sum(-1).sum(1).mean()
    norm = latents.norm(dim=-1).sum(1).mean()
    mask = a["vertex_mask"][..., None].double()
    env = ((out["env"] - a["env"]) * mask).pow(2).sum((-1, -2)).sum(1).mean()
    pred = delta + cfg.alpha * point + cfg.beta * force
    return pred + cfg.gamma * consistency + cfg.zeta * norm + cfg.env_mlp_weight * env, pred


KEYS = ("cloud", "vertices", "vertex_mask", "globals", "action", "delta", "tool", "env")


@pytest.mark.parametrize("target_grad", [False, True])
def test_grouped_step_gives_the_per_window_loss_and_gradients(windows, target_grad):
    ws, norm = windows
    cfg = TrainConfig(horizon=H, latent_target_grad=target_grad, env_mlp_detach=False)
    torch.manual_seed(0)
    model = DRCModel(16, (16, 32), (16,), 32, 32).double()
    # windows of three episodes: runs that overlap (share observations) and lone ones
    rows = np.array([0, 1, 2, 3, 7, 8, 20, 25, 26, 13])
    batch = DeviceWindows(ws, torch.device("cpu")).batch(rows)
    assert batch["cloud"].shape[0] < len(rows) * (H + 1)  # fewer encoder passes
    batch = {k: v.double() if v.is_floating_point() else v for k, v in batch.items()}
    scales = {k: v.double() for k, v in physical_scales(norm, "cpu").items()}
    loss, parts = compute_losses(model, batch, cfg, scales)
    grads = torch.autograd.grad(loss, list(model.parameters()))
    ref, ref_pred = per_window_losses(model, ws, rows, cfg)
    ref_grads = torch.autograd.grad(ref, list(model.parameters()))
    assert loss.item() == pytest.approx(ref.item(), rel=GROUPED_RTOL)
    assert parts["loss_pred"].item() == pytest.approx(ref_pred.item(), rel=GROUPED_RTOL)
    for (name, _), g, r in zip(model.named_parameters(), grads, ref_grads, strict=True):
        scale = float(r.abs().max())
        assert scale > 0, name  # every parameter gets gradient, encoder included
        assert float((g - r).abs().max()) <= GROUPED_RTOL * scale, name


def test_linear_max_has_the_gradients_of_linear_then_amax():
    torch.manual_seed(0)
    h = torch.randn(4, 7, 5, dtype=torch.float64, requires_grad=True)
    w = torch.randn(6, 5, dtype=torch.float64, requires_grad=True)
    b = torch.randn(6, dtype=torch.float64, requires_grad=True)
    mask = torch.rand(4, 7) > 0.4
    mask[:, 0] = True
    for m in (mask, None):
        fused = lambda h, w, b, m=m: _LinearMax.apply(h, w, b, m)  # noqa: E731
        assert torch.autograd.gradcheck(fused, (h, w, b))
        ref = torch.nn.functional.linear(h, w, b)
        if m is not None:
            ref = ref.masked_fill(~m[..., None], float("-inf"))
        weights = torch.randn(4, 6, dtype=torch.float64)
        mine = torch.autograd.grad((_LinearMax.apply(h, w, b, m) * weights).sum(), (h, w, b))
        theirs = torch.autograd.grad((ref.amax(-2) * weights).sum(), (h, w, b))
        for x, y in zip(mine, theirs, strict=True):
            assert float((x - y).abs().max()) < LINEAR_MAX_ATOL


def test_point_nets_of_many_points_take_the_fused_path_under_autocast_too():
    from learning.model import SPARSE_BACKWARD_MIN_POINTS, PointNet

    torch.manual_seed(0)
    net = PointNet(3, (8, 16))
    for points in (SPARSE_BACKWARD_MIN_POINTS, 5):  # fused, and amax for few points
        x = torch.randn(6, points, 3)
        (g_ref,) = torch.autograd.grad(net(x).pow(2).sum(), [net.point_mlp[0].weight])
        reference = net.point_mlp(x).amax(-2)
        np.testing.assert_allclose(net(x).detach(), reference.detach(), rtol=1e-6)
        with torch.autocast("cpu", torch.bfloat16):
            out = net(x)
        (g,) = torch.autograd.grad(out.float().pow(2).sum(), [net.point_mlp[0].weight])
        assert g.dtype == torch.float32 and torch.isfinite(g).all()
        assert float((g - g_ref).norm() / g_ref.norm()) < BF16_GRAD_RTOL, points


def test_groups_stay_in_one_episode_and_batches_mix_several(windows):
    ws, _ = windows
    bounds = group_bounds(ws, 4)
    episode = ws.arrays["episode"][ws.starts]
    sizes = np.diff(bounds)
    assert bounds[0] == 0 and bounds[-1] == len(ws) and sizes.max() <= 4
    for lo, hi in itertools.pairwise(bounds):
        assert len(set(episode[lo:hi])) == 1
    assert sorted(set(sizes)) == [3]  # 6 windows an episode: two near-equal runs, not 4 + 2
    assert group_size(32, 64) == 32 and group_size(32, 16) == 8 and group_size(5, 1) == 1
    draw = WindowDraw(group_bounds(ws, group_size(32, 12)), seed=0, batch_size=12)
    rows = draw.epoch_rows(0)
    for b in range(draw.batches):
        assert len(set(episode[draw.batch_rows(rows, b)])) >= 2


def test_windows_per_epoch_draws_the_count_and_covers_every_episode(windows):
    ws, _ = windows
    n = len(ws)  # 60 windows, 10 episodes
    bounds = group_bounds(ws, 3)
    draw = WindowDraw(bounds, seed=7, batch_size=8, windows_per_epoch=25)
    assert draw.per_epoch == 25 and draw.batches == 4  # 8 + 8 + 8 + 1
    epochs = [draw.epoch_rows(e) for e in range(12)]  # 300 windows: 5 passes
    assert all(len(e) == 25 for e in epochs)
    stream = np.concatenate(epochs)
    for p in range(5):  # each pass is every window exactly once ...
        assert sorted(stream[p * n : (p + 1) * n]) == list(range(n))
    episode = ws.arrays["episode"][ws.starts]
    assert len(set(episode[np.concatenate(epochs[:3])])) == 10  # ... so ⌈60/25⌉ epochs see all
    assert len(set(episode[epochs[0]])) < 10  # while one epoch does not
    again = WindowDraw(bounds, seed=7, batch_size=8, windows_per_epoch=25)
    np.testing.assert_array_equal(again.epoch_rows(5), epochs[5])  # a function of the seed
    other = WindowDraw(bounds, seed=8, batch_size=8, windows_per_epoch=25)
    assert not np.array_equal(other.epoch_rows(0), epochs[0])
    assert WindowDraw(bounds, 0, 8, None).per_epoch == n  # None: every window once
    assert WindowDraw(bounds, 0, 8, 10 * n).per_epoch == n  # at most one pass


def test_windows_per_epoch_is_validated():
    from drc.config import load_config
    from sims.config import ConfigError

    assert load_config(None, {}).train.windows_per_epoch is None
    assert load_config(None, {"train.windows_per_epoch": 262_780}).train.windows_per_epoch
    for bad in (0, -5, 10**10):
        with pytest.raises(ConfigError, match=r"train\.windows_per_epoch"):
            load_config(None, {"train.windows_per_epoch": bad})
    with pytest.raises(ConfigError, match=r"train\.group_windows"):
        load_config(None, {"train.group_windows": 0})
    with pytest.raises(ConfigError, match=r"train\.val_batch_size"):
        load_config(None, {"train.val_batch_size": 0})


def test_resume_continues_the_draw_bitwise(synthetic_dataset, tmp_path, tiny_model):
    data = synthetic_dataset(episodes=10, num_steps=10, cloud_points=32, seed=3)
    fields = {"warmup_steps": 2, "log_every": 1000, "batch_size": 8, "cloud_points": 12}
    cfg = tiny_model.config(data, tmp_path / "a", **fields, epochs=3, windows_per_epoch=20)
    train(cfg, log=lambda s: None)
    whole = load_checkpoint(tmp_path / "a" / "last.pt")
    assert whole["step"] == 3 * 3 and whole["epoch"] == 3  # ⌈20 / 8⌉ steps an epoch
    history = json.loads((tmp_path / "a" / "history.json").read_text())
    assert [h["step"] for h in history] == [3, 6, 9]
    # stopped mid-epoch 2 (max_steps), resumed to the end: the same run, bitwise
    part = cfg.model_copy(update={"out": str(tmp_path / "b"), "max_steps": 4})
    train(part, log=lambda s: None)
    mid = load_checkpoint(tmp_path / "b" / "last.pt")
    assert (mid["epoch"], mid["next_batch"]) == (1, 1)
    rest = cfg.model_copy(update={"out": str(tmp_path / "b")})
    train(rest, resume=tmp_path / "b" / "last.pt", log=lambda s: None)
    resumed = load_checkpoint(tmp_path / "b" / "last.pt")
    assert resumed["step"] == whole["step"]
    for k, v in whole["model"].items():
        assert torch.equal(v, resumed["model"][k]), k
    for k, v in whole["optimizer"]["state"].items():
        assert torch.equal(v["exp_avg"], resumed["optimizer"]["state"][k]["exp_avg"]), k
    # a resume that would change the draw is refused, naming the field
    for field, value in (("windows_per_epoch", 30), ("group_windows", 2), ("batch_size", 4)):
        changed = rest.model_copy(update={field: value, "epochs": 4})
        with pytest.raises(ValueError, match=rf"train\.{field} = {value}.*draw"):
            train(changed, resume=tmp_path / "b" / "last.pt", log=lambda s: None)


INIT_ATOL = 1e-12
"""Weights after one epoch at lr 1e-30: AdamW moves each by ≤ lr (10⁻³⁰), far below this."""
TRAINED_MOVE = 1e-6
"""One epoch at the default lr moves the weights by far more than this (10⁻³ a step)."""


def test_init_from_starts_with_the_checkpoint_weights_and_normalizer(
    synthetic_dataset, tmp_path, tiny_model
):
    first = synthetic_dataset(episodes=10, num_steps=10, cloud_points=32, seed=3)
    other = synthetic_dataset(episodes=10, num_steps=10, cloud_points=32, seed=4)
    fields = {"warmup_steps": 0, "log_every": 1000, "batch_size": 8, "cloud_points": 12}
    base = tiny_model.config(first, tmp_path / "a", **fields, epochs=1)
    train(base, log=lambda s: None)
    a = load_checkpoint(tmp_path / "a" / "last.pt")

    still = {"lr": 1e-30, "epochs": 1, "dataset": str(other)}  # a fine-tune that cannot move
    tuned = base.model_copy(
        update={**still, "out": str(tmp_path / "b"), "init_from": str(tmp_path / "a" / "last.pt")}
    )
    train(tuned, log=lambda s: None)
    b = load_checkpoint(tmp_path / "b" / "last.pt")
    fresh = base.model_copy(update={**still, "out": str(tmp_path / "c")})
    train(fresh, log=lambda s: None)
    c = load_checkpoint(tmp_path / "c" / "last.pt")
    for k, v in a["model"].items():
        assert torch.allclose(b["model"][k], v, rtol=0.0, atol=INIT_ATOL), k
    moved = max(float((c["model"][k] - v).abs().max()) for k, v in a["model"].items())
    assert moved > TRAINED_MOVE  # the same run without init_from is not the checkpoint
    assert b["normalization"] == a["normalization"] != c["normalization"]
    assert b["step"] == c["step"] and b["optimizer"]["state"]  # a fresh optimizer and schedule
    run = json.loads((tmp_path / "b" / "run.json").read_text())
    assert run["initialized_from"] == str(tmp_path / "a" / "last.pt")

    wider = tuned.model_copy(update={"out": str(tmp_path / "d"), "hidden": 48})
    with pytest.raises(ValueError, match=r"train\.hidden = 48 differs from the train\.init_from"):
        train(wider, log=lambda s: None)
