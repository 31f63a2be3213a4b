"""learning/: windows and frames, the model, training (overfit, checkpoints, resume) and the
evaluation metrics. Small synthetic datasets written through the real store; CPU only."""

from __future__ import annotations

import copy
import json
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from learning.batches import DeviceWindows  # noqa: E402
from learning.checkpoint import CheckpointError, load_checkpoint, save_checkpoint  # noqa: E402
from learning.config import EvaluateConfig, TrainConfig  # noqa: E402
from learning.data import (  # noqa: E402
    CQP_KEYS,
    Normalizer,
    build_windows,
    dataset_stats,
    load_splits,
    read_episodes,
    split_episodes,
)
from learning.evaluate import (  # noqa: E402
    _vertices_world,
    compute_errors,
    env_force_errors,
    evaluate,
    format_table,
    predict_windows,
    rigid_prediction,
    solve_env_forces,
)
from learning.losses import (  # noqa: E402
    compute_losses,
    cqp_inputs,
    env_cqp_loss,
    env_cqp_weight_at,
    physical_scales,
)
from learning.model import DRCModel, PointNet, build_model  # noqa: E402
from learning.synthetic import write_synthetic_dataset  # noqa: E402
from learning.train import train  # noqa: E402
from sims.frames import rot, rotate_vectors  # noqa: E402
from sims.store import Episode  # noqa: E402

RUN = {"warmup_steps": 5, "log_every": 1000}
"""Training fields of the tiny runs here, besides the tiny model (tests/conftest.py)."""
H = 4
CONTACT_HEIGHT = 2e-3


@pytest.fixture(scope="module")
def dataset(synthetic_dataset):
    return synthetic_dataset(episodes=10, num_steps=10, cloud_points=32, seed=3)


@pytest.fixture(scope="module")
def episodes(dataset):
    ds, eps = read_episodes(dataset)
    return ds, eps


@pytest.fixture(scope="module")
def norm(episodes):
    ds, eps = episodes
    return Normalizer.from_stats(dataset_stats(eps), ds.info["config"], [e.metadata for e in eps])


def split_cfg(**kw) -> TrainConfig:
    """Windows of H transitions, 20 % validation and test episodes, no force filter."""
    base = {"horizon": H, "contact_height": CONTACT_HEIGHT, "max_force": 0.0}
    return TrainConfig(**{**base, "val_fraction": 0.2, "test_fraction": 0.2, **kw})


# ----------------------------------------------------------------------------- config
def test_config_sections_and_no_torch_import():
    from drc.config import load_config
    from sims.config import ConfigError

    cfg = load_config(None, {"train.horizon": 3, "evaluate.rho": 1e-2})
    assert cfg.train.horizon == 3 and cfg.evaluate.rho == 1e-2
    assert cfg.train.gamma == 0.1 and cfg.train.zeta == 1e-3 and cfg.train.alpha == 1.0
    with pytest.raises(ConfigError, match=r"train\.horizon"):
        load_config(None, {"train.horizon": 0})
    with pytest.raises(ConfigError, match="val_fraction"):
        load_config(None, {"train.val_fraction": 0.6, "train.test_fraction": 0.5})
    code = "import sys, learning.config, drc.config; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


# ----------------------------------------------------------------------------- data
def test_windows_shapes_split_and_contact_filter(dataset, episodes, norm):
    splits, _, info = load_splits(dataset, split_cfg(split_seed=1))
    eps = info["split_episodes"]
    assert sorted(eps["train"] + eps["val"] + eps["test"]) == list(range(10))
    assert not set(eps["train"]) & set(eps["test"]) and len(eps["test"]) == 2
    again = split_episodes(range(10), 0.2, 0.2, seed=1)
    assert again == eps and split_episodes(range(10), 0.2, 0.2, seed=2) != eps
    ws = splits["train"]
    s = len(ws.arrays["ee_pose"])
    assert ws.arrays["cloud"].shape == (s, 32, 3) and ws.arrays["vertices"].shape == (s, 5, 4)
    assert ws.arrays["globals"].shape == (s, 4) and ws.arrays["tool"].shape == (s, 4)
    assert ws.window_steps().shape == (len(ws), H + 1)
    assert len(ws) == 6 * (10 - H)  # every start with T+1 steps left (all in contact)
    # padded vertices are zero features and masked
    pad = ~ws.arrays["vertex_mask"]
    assert np.all(ws.arrays["vertices"][pad] == 0)
    # an episode with one lost-contact step keeps only the windows that avoid it
    _, eps_list = episodes
    ep = copy.deepcopy(eps_list[0])
    ep.steps["tool_in_contact"][5] = False
    one = build_windows([ep], H, norm, CONTACT_HEIGHT)
    assert one.starts.tolist() == [0]  # steps 0..4 only; 6..9 is too short


def test_force_filter_and_window_statistics(dataset, episodes, norm):
    from learning.data import normalization_check, window_stats

    _, eps = episodes
    ep = copy.deepcopy(eps[1])
    ep.steps["tool_force"][:, 0] *= np.linspace(0.5, 1.5, 10)
    ep.steps["tool_force"][6] = [5000.0, 0.0]  # a simulator blow-up at step 6
    kept = build_windows([ep], H, norm, CONTACT_HEIGHT, max_force=20.0)
    assert kept.starts.tolist() == [0, 1] and kept.meta["windows_dropped_max_force"] == 4
    assert len(build_windows([ep], H, norm, CONTACT_HEIGHT, max_force=0.0)) == 10 - H
    # the outlier inflates plain statistics; window statistics leave it out
    stats = window_stats([ep], H, max_force=20.0)
    assert stats["tool_force_ee"]["max"][0] < 20.0
    polluted = Normalizer.from_stats(window_stats([ep], H, max_force=0.0), {}, [ep.metadata])
    flagged = normalization_check(build_windows([ep], H, polluted, CONTACT_HEIGHT, 20.0))
    assert any(f.startswith("tool fx") for f in flagged)
    assert not any(f.startswith(("tool p", "Δ")) for f in flagged), flagged
    splits, _, info = load_splits(dataset, split_cfg(normalization="windows", max_force=20.0))
    assert info["normalization"] == "windows" and not normalization_check(splits["train"])


def _transform_episode(ep: Episode, phi: float, shift: np.ndarray) -> Episode:
    """The same episode in a world rotated by φ about the origin and shifted by `shift`."""
    r = rot(phi)
    st = {k: v.copy() for k, v in ep.steps.items()}

    def pts(x):
        return x @ r.T + shift

    for key in ("ee_pose", "block_pose"):
        st[key][:, :2] = pts(st[key][:, :2])
        st[key][:, 2] += phi
    st["action"][:, :2] = st["action"][:, :2] @ r.T
    st["tool_point"] = pts(st["tool_point"])
    st["tool_force"] = st["tool_force"] @ r.T
    st["env_force"] = st["env_force"] @ r.T
    cloud = st["tool_cloud"].astype(np.float64)
    xz = pts(cloud[..., [0, 2]])
    st["tool_cloud"] = np.stack([xz[..., 0], cloud[..., 1], xz[..., 1]], -1).astype(np.float32)
    return Episode(ep.metadata, st)


def test_frames_rigid_transform_of_the_world(episodes, norm):
    _, eps = episodes
    base = build_windows(eps[:3], H, norm, CONTACT_HEIGHT)
    # A shift along the table leaves every gripper-frame input and target unchanged ...
    moved = build_windows(
        [_transform_episode(e, 0.0, np.array([0.37, 0.0])) for e in eps[:3]],
        H,
        norm,
        CONTACT_HEIGHT,
    )
    for k in ("cloud", "vertices", "globals", "action", "delta", "tool", "env"):
        np.testing.assert_allclose(moved.arrays[k], base.arrays[k], atol=2e-4, err_msg=k)
    # ... so predictions agree in the gripper frame and move with the world.
    torch.manual_seed(0)
    model = DRCModel(16, (16, 32), (16,), 32, 32)
    p0 = predict_windows(model, base, norm, H)
    p1 = predict_windows(model, moved, norm, H)
    np.testing.assert_allclose(p1["block_pose"][..., 0] - 0.37, p0["block_pose"][..., 0], atol=1e-5)
    np.testing.assert_allclose(p1["block_pose"][..., 1:], p0["block_pose"][..., 1:], atol=1e-5)
    np.testing.assert_allclose(p1["tool_force"], p0["tool_force"], atol=1e-5)
    # A rotation of the whole world (gravity stays −z) changes only the gravity input, which
    # is the world's −z seen from the gripper: geometry, actions and targets are unchanged.
    phi = 0.3
    turned = build_windows(
        [_transform_episode(e, phi, np.array([0.1, 0.0])) for e in eps[:3]], H, norm, 1.0
    )
    ref = build_windows(eps[:3], H, norm, 1.0)  # tolerance 1 m: contact flags all set alike
    for k in ("cloud", "action", "delta", "tool", "env"):
        np.testing.assert_allclose(turned.arrays[k], ref.arrays[k], atol=2e-4, err_msg=k)
    np.testing.assert_allclose(turned.arrays["vertices"], ref.arrays["vertices"], atol=2e-4)
    g_ref = norm.denorm("gravity", ref.arrays["globals"][:, 2:].astype(np.float64))
    g_turned = norm.denorm("gravity", turned.arrays["globals"][:, 2:].astype(np.float64))
    np.testing.assert_allclose(g_turned, g_ref @ rot(-phi).T, atol=1e-5)


# ----------------------------------------------------------------------------- model
def test_model_shapes_and_masked_max_pool():
    torch.manual_seed(0)
    net = PointNet(4, (8, 16))
    pts = torch.randn(2, 5, 4)
    mask = torch.tensor([[True, True, True, False, False], [True] * 5])
    garbage = pts.clone()
    garbage[0, 3:] = 100.0
    assert torch.allclose(net(pts, mask), net(garbage, mask))
    assert not torch.allclose(net(pts), net(garbage))
    model = DRCModel(16, (16, 32), (16,), 32, 32)
    b, k, n = 3, H + 1, 20
    obs = {
        "cloud": torch.randn(b, k, n, 3),
        "vertices": torch.randn(b, k, 5, 4),
        "vertex_mask": torch.ones(b, k, 5, dtype=torch.bool),
        "globals": torch.randn(b, k, 4),
        "action": torch.randn(b, k, 3),
    }
    out = model(obs)
    assert out["latents"].shape == (b, k, 16) and out["delta"].shape == (b, k, 3)
    assert out["tool"].shape == (b, k, 4) and out["env"].shape == (b, k, 5, 2)
    # point order does not matter
    perm = torch.randperm(n)
    obs2 = {**obs, "cloud": obs["cloud"][:, :, perm]}
    assert torch.allclose(model(obs2)["delta"], out["delta"], atol=1e-6)


# ----------------------------------------------------------------------------- training
def _tiny_overfit(tmp_path, tiny_model, epochs, run="run", **fields):
    """Train the tiny model on a 3-episode synthetic dataset (one batch per epoch, no
    validation split: the epoch's training loss selects); returns history.json."""
    data = tmp_path / "data"
    if not data.exists():
        write_synthetic_dataset(data, episodes=3, num_steps=8, cloud_points=16, seed=5)
    tiny = {"batch_size": 64, "lr": 1e-2, "latent_size": 32, "hidden": 64, "head_hidden": 64}
    no_split = {"val_fraction": 0.0, "test_fraction": 0.0, "env_mlp_weight": 0.0}
    cfg = tiny_model.config(
        data, tmp_path / run, **RUN, **tiny, **no_split, epochs=epochs, **fields
    )
    train(cfg, log=lambda s: None)
    return json.loads((tmp_path / run / "history.json").read_text())


def test_tiny_dataset_overfits(tmp_path, tiny_model):
    hist = _tiny_overfit(tmp_path, tiny_model, 300, val_every=50)
    assert load_checkpoint(tmp_path / "run" / "last.pt")["step"] == 300
    # a mean predictor would score ≈ the number of varying standardized components (> 10)
    assert hist[-1]["loss_pred"] < 0.2 and hist[-1]["loss_pred"] < hist[0]["loss_pred"] / 10
    assert hist[-1]["delta_pos_mm"] < 0.02 and hist[-1]["tool_force_n"] < 0.01, hist[-1]


BF16_LOSS_RATIO = 0.1
"""bf16 autocast keeps ~3 significant digits in the forward pass: the tiny overfit must still
fall tenfold (float32 reaches < 0.2 of a start > 10)."""
COMPILED_REL_TOL = 1e-4
"""torch.compile fuses and reorders float32 arithmetic: per-step losses agree with eager
mode to float32 rounding amplified over a few Adam steps, not bitwise."""


def test_bf16_autocast_trains(tmp_path, tiny_model):
    hist = _tiny_overfit(tmp_path, tiny_model, 150, precision="bf16")
    assert all(np.isfinite(h["loss"]) for h in hist)
    assert hist[-1]["loss_pred"] < hist[0]["loss_pred"] * BF16_LOSS_RATIO, (hist[0], hist[-1])
    ckpt = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ckpt["train"]["precision"] == "bf16"
    assert all(t.dtype == torch.float32 for t in ckpt["model"].values() if t.is_floating_point())


@pytest.mark.slow
def test_compiled_step_matches_eager(tmp_path, tiny_model):
    eager = _tiny_overfit(tmp_path, tiny_model, 3, run="eager")
    compiled = _tiny_overfit(tmp_path, tiny_model, 3, run="compiled", compile=True)
    for a, b in zip(eager, compiled, strict=True):
        assert b["loss"] == pytest.approx(a["loss"], rel=COMPILED_REL_TOL)


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory, tiny_model):
    out = tmp_path_factory.mktemp("run")
    cfg = tiny_model.config(
        dataset, out / "a", **RUN, epochs=2, batch_size=8, val_fraction=0.2, test_fraction=0.2
    )
    best = train(cfg, log=lambda s: None)
    return cfg, best


def test_checkpoint_round_trip_and_resume(trained, dataset, tmp_path):
    cfg, best = trained
    raw = load_checkpoint(best)  # safe loading (weights_only) works on our files
    for key in ("model", "optimizer", "config", "normalization", "step", "split", "train"):
        assert key in raw
    ckpt = load_checkpoint(best)
    model = build_model(ckpt["train"])
    model.load_state_dict(ckpt["model"])
    norm = Normalizer.from_dict(ckpt["normalization"])
    test = load_splits(dataset, split_cfg(), norm=norm, which=("test",))[0]["test"]
    trained_pred = predict_windows(model, test, norm, H)
    # save → load gives a model that predicts exactly what the one in memory did (a model no
    # file holds yet: the trained one moved off its checkpoint)
    torch.manual_seed(1)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    before = predict_windows(model, test, norm, H)
    save_checkpoint(tmp_path / "moved.pt", {**ckpt, "model": model.state_dict()})
    again = load_checkpoint(tmp_path / "moved.pt")
    loaded = build_model(again["train"])
    loaded.load_state_dict(again["model"])
    after = predict_windows(loaded, test, Normalizer.from_dict(again["normalization"]), H)
    assert set(after) == set(before)
    for k in before:
        np.testing.assert_array_equal(after[k], before[k], err_msg=k)
    assert np.abs(before["block_pose"] - trained_pred["block_pose"]).max() > 1e-6
    for name in ("config.json", "run.json", "history.json", "last.pt"):
        assert (best.parent / name).exists(), name
    assert list((best.parent / "tb").iterdir())
    run_info = json.loads((best.parent / "run.json").read_text())
    assert run_info["seed"] == cfg.seed and "torch" in run_info["versions"]
    # interrupted mid-epoch (max_steps) then resumed == uninterrupted, bitwise
    per_epoch = raw["step"] // 2
    part = cfg.model_copy(update={"out": str(tmp_path / "b"), "max_steps": per_epoch + 1})
    train(part, log=lambda s: None)
    mid = load_checkpoint(tmp_path / "b" / "last.pt")
    assert mid["step"] == per_epoch + 1 and mid["next_batch"] == 1
    rest = cfg.model_copy(update={"out": str(tmp_path / "b")})
    train(rest, resume=tmp_path / "b" / "last.pt", log=lambda s: None)
    a = load_checkpoint(best.parent / "last.pt")
    b = load_checkpoint(tmp_path / "b" / "last.pt")
    assert a["step"] == b["step"]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    # a used out directory is refused; a mismatched model size is refused on resume
    with pytest.raises(ValueError, match="already holds"):
        train(rest, log=lambda s: None)
    with pytest.raises(ValueError, match="latent_size"):
        train(rest.model_copy(update={"latent_size": 8}), resume=tmp_path / "b" / "last.pt")


def test_unsafe_or_foreign_checkpoint_refused(tmp_path):
    import argparse

    # any pickled class (here an argparse.Namespace) would run code on a plain torch.load
    torch.save(
        {"format": "drc-checkpoint", "version": 1, "x": argparse.Namespace(a=1)},
        tmp_path / "evil.pt",
    )
    with pytest.raises(CheckpointError, match="safely"):
        load_checkpoint(tmp_path / "evil.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a drc checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_checkpoint_with_an_invalid_train_section_is_refused(trained, tmp_path):
    _, best = trained
    raw = load_checkpoint(best)
    raw["train"]["horizon"] = 0
    torch.save(raw, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=r"`train\.horizon` = 0.*ge 1"):
        load_checkpoint(tmp_path / "bad.pt")
    raw["train"] = {**raw["train"], "horizon": 4, "point_widths": "wide"}
    torch.save(raw, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=r"`train\.point_widths`"):
        load_checkpoint(tmp_path / "bad.pt")


# ----------------------------------------------------------------------------- evaluation
def test_env_force_error_definition():
    true = np.array([[[0.0, 2.0], [0.0, 1.0], [0.0, 0.0]]])
    pred = np.array([[[0.0, 2.5], [0.0, 0.0], [0.3, 0.4]]])
    true_c = np.array([[True, True, False]])
    pred_c = np.array([[True, False, True]])
    per_vertex, total = env_force_errors(pred, true, pred_c, true_c)
    # union = all three vertices: errors 0.5, 1.0 (missed contact), 0.5 (spurious)
    np.testing.assert_allclose(per_vertex, [2.0 / 3.0])
    np.testing.assert_allclose(total, [np.hypot(0.3, 2.9 - 3.0)])


def test_metrics_on_hand_made_predictions(episodes, norm):
    _, eps = episodes
    ws = build_windows(eps[:4], H, norm, CONTACT_HEIGHT)
    steps = ws.window_steps()
    a = ws.arrays
    true_pose = a["block_pose"][steps]
    offset = np.array([0.6e-3, 0.8e-3, np.deg2rad(0.25)])  # 1 mm, 0.25°
    pred = {
        "block_pose": true_pose + offset,
        "tool_point": a["tool_point"][steps] + np.array([0.0, 2e-3]),
        "tool_force": a["tool_force"][steps] + np.array([0.06, -0.08]),
        "env_mlp": a["env_force"][steps] + np.array([0.03, 0.04]),
    }
    pred["block_pose"][..., 1] -= 0.8e-3 * 2  # keep contacts: pose error (0.6, −0.8) mm
    err = compute_errors(ws, pred, H, 1e-3, CONTACT_HEIGHT)
    np.testing.assert_allclose(err["position_mm"]["model"], 1.0, atol=1e-9)
    np.testing.assert_allclose(err["rotation_deg"]["model"], 0.25, atol=1e-9)
    np.testing.assert_allclose(err["tool_point_mm"]["model"], 2.0, atol=1e-9)
    np.testing.assert_allclose(err["tool_force_n"]["model"], 0.1, atol=1e-9)
    # the MLP keeps forces at the predicted contacts, which are the true ones here
    np.testing.assert_allclose(err["contact_accuracy"]["model"], 1.0)
    np.testing.assert_allclose(err["env_force_n"]["mlp"], 0.05, atol=1e-9)
    # the synthetic labels are balanced: the CQP on true inputs recovers them (ρ-relaxed)
    assert np.nanmax(err["env_force_n"]["cqp_true_inputs"]) < 0.02
    # Rigid: the block slides with the gripper's x motion, so with x-only actions it is exact
    ws2 = copy.deepcopy(ws)
    aw = ws2.arrays["action_world"]
    aw[:, 1:] = 0.0
    for e in range(ws2.num_episodes):
        rows = np.flatnonzero(ws2.arrays["episode"] == e)
        ee0 = ws2.arrays["ee_pose"][rows[0]]
        ws2.arrays["ee_pose"][rows] = ee0 + np.vstack([[0, 0, 0], np.cumsum(aw[rows[:-1]], 0)])
    np.testing.assert_allclose(
        rigid_prediction(ws2, H), ws2.arrays["block_pose"][steps], atol=1e-12
    )
    err2 = compute_errors(ws2, pred, H, 1e-3, CONTACT_HEIGHT)
    np.testing.assert_allclose(err2["position_mm"]["rigid"], 0.0, atol=1e-9)


# ----------------------------------------------------------------------------- env CQP loss
CQP_FEED_TOL = 1e-6
"""m / N: the loss builds the CQP's inputs in float64 from float32 normalizer scales, the
evaluation in float64 throughout; their CQP inputs agree to float32 rounding."""


def _cqp_setup(dataset, tiny_model, **fields):
    split = {k: getattr(split_cfg(), k) for k in ("val_fraction", "test_fraction", "max_force")}
    tc = tiny_model.config(dataset, "unused", **split, env_cqp_weight=1.0, **fields)
    splits, norm_, _ = load_splits(dataset, tc, which=("train",))
    torch.manual_seed(0)
    model = build_model(tc)
    ws = splits["train"]
    batch = DeviceWindows(ws, torch.device("cpu"), cqp=True).batch(np.arange(len(ws)))
    return tc, model, ws, norm_, batch


def _heads(model, batch):
    encoded = model.encode(batch)[batch["index"][:, 0]]  # each window's l_0
    return model.heads(model.rollout(encoded, batch["action"][:, :-1]))


def test_env_cqp_loss_is_fed_as_evaluation(dataset, tiny_model):
    """The loss's CQP inputs are `drc evaluate`'s (poses composed, frames, contacts), and its
    value is the exact CQP's forces against the labels, in the MLP loss's units."""
    tc, model, ws, norm_, batch = _cqp_setup(dataset, tiny_model)
    scales = physical_scales(norm_, "cpu")
    with torch.no_grad():
        out = _heads(model, batch)
        x = cqp_inputs(out, batch, tc, scales)
        parts = env_cqp_loss(out, batch, tc, scales)
    pred = predict_windows(model, ws, norm_, H)
    steps = ws.window_steps()
    verts = _vertices_world(ws, steps, pred["block_pose"])
    contact = (verts[..., 1] <= tc.contact_height) & batch["vertex_mask"][batch["index"]].numpy()
    for key, want in (
        ("com", pred["block_pose"][..., :2]),
        ("tool_point", pred["tool_point"]),
        ("tool_force", pred["tool_force"]),
        ("vertices", verts),
        ("ee", pred["ee_pose"]),
    ):
        np.testing.assert_allclose(x[key].numpy(), want, atol=CQP_FEED_TOL, err_msg=key)
    np.testing.assert_array_equal(x["contact"].numpy(), contact)
    a = ws.arrays
    forces, infeasible = solve_env_forces(
        pred["block_pose"][..., :2],
        a["mass"][steps],
        a["mu"][steps],
        a["gravity"][steps],
        pred["tool_point"],
        pred["tool_force"],
        verts,
        contact,
        1e-3,
    )
    err = rotate_vectors(-pred["ee_pose"][..., 2], forces - a["env_force"][steps])
    per_step = ((err / norm_.scale["env_force"]) ** 2).sum((-1, -2)) * ~infeasible
    assert float(parts["loss_env_cqp"]) == pytest.approx(per_step.sum(1).mean(), rel=1e-5)
    assert float(parts["cqp_skipped"]) == pytest.approx(infeasible.mean())


def test_env_cqp_weight_adds_only_its_term(dataset, tiny_model):
    """Weight 0 never runs the CQP (a batch without its arrays trains); weight w adds
    w·L_cqp, whose gradient reaches the tool head and not the motion head (pose detached);
    the warm-up ramps the weight."""
    tc, model, _, norm_, batch = _cqp_setup(dataset, tiny_model)
    scales = physical_scales(norm_, "cpu")
    plain = {k: v for k, v in batch.items() if k not in CQP_KEYS}
    off, parts_off = compute_losses(model, plain, tc.model_copy(update={"env_cqp_weight": 0.0}))
    assert float(parts_off["loss_env_cqp"]) == 0.0
    on, parts_on = compute_losses(
        model, batch, tc.model_copy(update={"env_cqp_weight": 0.5}), scales
    )
    want = float(off.detach()) + 0.5 * float(parts_on["loss_env_cqp"])
    assert float(on.detach()) == pytest.approx(want, rel=1e-6)
    model.zero_grad()
    env_cqp_loss(_heads(model, batch), batch, tc, scales)["loss_env_cqp"].backward()
    assert all(p.grad is None or not p.grad.any() for p in model.motion.parameters())
    assert any(p.grad is not None and p.grad.any() for p in model.tool.parameters())
    ramp = tc.model_copy(update={"env_cqp_weight": 2.0, "env_cqp_warmup_steps": 10})
    assert [env_cqp_weight_at(s, ramp) for s in (0, 5, 10, 50)] == [0.0, 1.0, 2.0, 2.0]


def test_training_through_the_cqp_lowers_its_error(tmp_path, tiny_model):
    hist = _tiny_overfit(tmp_path, tiny_model, 100, val_every=20, env_cqp_weight=1.0)
    assert all(np.isfinite(h["loss_env_cqp"]) for h in hist)
    assert hist[-1]["env_cqp_n"] < 0.5 * hist[0]["env_cqp_n"], (hist[0], hist[-1])


def check_figures(result: dict, out) -> None:
    """motion.png and tool.png are images of their figures' size, and the figures draw the
    result's per-step means: one bar per step and method, one line point per step."""
    from matplotlib.container import BarContainer
    from matplotlib.image import imread

    from learning.evaluate import (
        FIGURE_DPI,
        METRIC_METHODS,
        MOTION_PANELS,
        motion_figure,
        tool_figure,
    )

    def drawn(values):
        return np.array([np.nan if v is None else v for v in values], float)

    motion, tool = motion_figure(result), tool_figure(result)
    for name, fig in (("motion.png", motion), ("tool.png", tool)):
        w, h = fig.get_size_inches() * FIGURE_DPI
        assert imread(out / name).shape[:2] == (round(h), round(w)), name
    assert len(motion.axes) == len(MOTION_PANELS)
    for ax, (metric, _) in zip(motion.axes, MOTION_PANELS, strict=True):
        bars = [c for c in ax.containers if isinstance(c, BarContainer)]
        methods = [m for m in METRIC_METHODS[metric] if m != "cqp_true_inputs"]
        assert len(bars) == len(methods), metric
        for bar, method in zip(bars, methods, strict=True):
            heights = [p.get_height() for p in bar.patches]
            want = drawn(result["steps"][metric][method]["mean"])
            np.testing.assert_array_equal(heights, want, err_msg=f"{metric} {method}")
    point_ax, force_ax = tool.axes
    for ax, metric in ((point_ax, "tool_point_mm"), (force_ax, "tool_force_n")):
        want = drawn(result["steps"][metric]["model"]["mean"])
        np.testing.assert_array_equal(ax.lines[0].get_ydata(), want, err_msg=metric)


def test_evaluate_writes_report(trained, tmp_path):
    _, best = trained
    result = evaluate(best, EvaluateConfig(out=str(tmp_path / "eval")), log=lambda s: None)
    assert result["split"] == "test" and result["windows"] > 0
    for name in ("eval.json", "eval.md"):
        assert (tmp_path / "eval" / name).stat().st_size > 0, name
    check_figures(result, tmp_path / "eval")
    data = json.loads((tmp_path / "eval" / "eval.json").read_text())
    pos = data["steps"]["position_mm"]
    assert len(pos["model"]["mean"]) == H and len(pos["rigid"]["mean"]) == H
    assert set(data["steps"]["env_force_n"]) == {"cqp", "mlp", "cqp_true_inputs"}
    table = format_table(result)
    assert table.count("\n") == H + 3 and "env CQP" in table
    # another dataset (another config digest) is evaluated whole; its "test" split is not ours
    other = write_synthetic_dataset(
        tmp_path / "other", episodes=3, num_steps=8, cloud_points=32, seed=11
    )
    whole = evaluate(best, EvaluateConfig(dataset=str(other)), log=lambda s: None)
    assert whole["split"] == "all" and whole["episodes"] == 3
    with pytest.raises(ValueError, match="split 'all'"):
        evaluate(best, EvaluateConfig(dataset=str(other), split="test"), log=lambda s: None)


def test_cli_train_and_evaluate(dataset, tmp_path, tiny_model):
    from drc.cli import main

    out = tmp_path / "cli"
    args = ["train", "--dataset", str(dataset), "--out", str(out), "--epochs", "1"]
    assert main([*args, *tiny_model.with_(**RUN).set_args()]) == 0
    assert (
        main(["evaluate", "--checkpoint", str(out / "best.pt"), "--out", str(tmp_path / "ev")]) == 0
    )
    assert (tmp_path / "ev" / "eval.md").exists()
    assert main(["evaluate", "--checkpoint", str(tmp_path / "missing.pt")]) == 2


def test_a_stratified_split_holds_every_class_in_its_share():
    """train.stratify: each (shape, primitive) class is split on its own, as the paper's test
    set holds 500 push and 500 pivot episodes per class; deterministic for a seed."""
    from learning.data import split_episodes

    classes = [f"{s}/{p}" for s in ("rectangle", "triangle", "pentagon") for p in ("push", "pivot")]
    indices = list(range(6 * 120))
    labels = [classes[i % 6] for i in indices]
    split = split_episodes(indices, 1 / 12, 1 / 12, 7, labels)
    for name in ("val", "test"):
        counts = {c: sum(labels[i] == c for i in split[name]) for c in classes}
        assert set(counts.values()) == {10}, (name, counts)
    assert sorted(split["train"] + split["val"] + split["test"]) == indices
    assert split == split_episodes(indices, 1 / 12, 1 / 12, 7, labels)
    assert split != split_episodes(indices, 1 / 12, 1 / 12, 8, labels)
