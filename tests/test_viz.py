"""viz/ (`drc render`): videos of stored and freshly simulated episodes, the first frame
against a stored reference image, Rerun recordings read back with rerun's own reader, a
checkpoint's predictions beside the labels, and refusals of bad input.

The reference image `tests/data/render_first_frame.png` is frame 0 of episode 0 of a
synthetic dataset (`quick_dataset`, tests/conftest.py; no simulator: the same on every
machine) at 320×208 px. After a deliberate change of the drawing, rewrite it with
`DRC_UPDATE_REFERENCE=1 python -m pytest tests/test_viz.py -k first_frame` and look at it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

iio = pytest.importorskip("imageio.v3")
imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
rerun_chunk = pytest.importorskip("rerun.chunk")

from drc.commands.viz import register  # noqa: E402
from sims.frames import transform_points  # noqa: E402
from sims.store import Dataset  # noqa: E402
from viz.config import RenderConfig  # noqa: E402
from viz.episode import EpisodeView, load_episode  # noqa: E402
from viz.render import EpisodeAnimation, render  # noqa: E402
from viz.rerun_log import write_rerun  # noqa: E402

REFERENCE = Path(__file__).parent / "data" / "render_first_frame.png"
SMALL = {"render.width": 320, "render.height": 208}
FIRST_FRAME_TOLERANCE = 2.0
"""Mean absolute pixel difference (0–255 levels, over all pixels and channels) allowed
between a video's first frame and the reference: covers the video codec (MP4 ≈ 0.7, GIF
palette ≈ 1.0) and font rasterization; a frame a few steps later differs by > 3."""
RAW_TOLERANCE = 0.5
"""The same between the renderer's own frame and the (palette) reference PNG."""
TINY_TOML = """
[tool]
cells = 2
[policy]
max_steps = 4
settle_time = 0.1
[camera]
points = 32
width = 48
height = 36
"""


def drc(argv: list[str]) -> int:
    """Run a `drc` command line with `render` and `export` registered (as `drc.commands.viz.
    register` adds them); refusals raise, as `drc.cli.main` expects."""
    parser = argparse.ArgumentParser(prog="drc")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.run(args)


def drc_main(argv: list[str], monkeypatch) -> int:
    """The `drc` entry point itself (`drc.cli.main`) with `render`/`export` added if the
    parser does not have them yet: exit statuses and one-line errors."""
    import drc.cli

    build = drc.cli.build_parser

    def with_viz() -> argparse.ArgumentParser:
        parser = build()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        if "render" not in sub.choices:
            register(sub)
        return parser

    monkeypatch.setattr(drc.cli, "build_parser", with_viz)
    return drc.cli.main(argv)


def mean_diff(a: np.ndarray, b: np.ndarray) -> float:
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def png(path: Path) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(path).convert("RGB"))


def logged_block_vertices(chunks: list, entity: str, step: int, verts: np.ndarray) -> np.ndarray:
    """World x, z of the polygon `verts` (block frame) under the block transform logged at
    `entity` for `step` (axis-angle by Rodrigues' formula)."""
    batch = next(c for c in chunks if c.entity_path == entity).to_record_batch()
    row = batch.column("step").to_pylist().index(step)
    x, y, z = batch.column("Transform3D:translation").to_pylist()[row][0]
    rot = batch.column("Transform3D:rotation_axis_angle").to_pylist()[row][0]
    u, angle = np.asarray(rot["axis"]), rot["angle"]
    k = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    r = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k
    local = np.stack([verts[:, 0], np.zeros(len(verts)), verts[:, 1]], -1)
    return (local @ r.T + [x, y, z])[:, [0, 2]]


@pytest.fixture(scope="module")
def mujoco_data(tmp_path_factory, tiny_config) -> Path:
    """A tiny MuJoCo dataset: one push, one pivot."""
    pytest.importorskip("mujoco")
    from sims.generate import generate

    out = tmp_path_factory.mktemp("mj") / "data"
    cfg = tiny_config(
        "mujoco",
        {
            "policy.max_steps": 6,
            "generate.episodes": 2,
            "generate.workers": 1,
            "generate.out": str(out),
        },
    )
    generate(cfg, progress=False, log=lambda s: None)
    return out


def _reference_frame(dataset: Path) -> np.ndarray:
    view = load_episode(dataset, 0)
    anim = EpisodeAnimation([view], RenderConfig(width=320, height=208))
    return anim.frame(0)


def test_video_frames_and_first_frame_match_the_reference(quick_dataset, tmp_path):
    frame0 = _reference_frame(quick_dataset)
    if os.environ.get("DRC_UPDATE_REFERENCE"):
        from PIL import Image

        REFERENCE.parent.mkdir(exist_ok=True)
        Image.fromarray(frame0).quantize(colors=64, method=Image.Quantize.MEDIANCUT).save(
            REFERENCE, optimize=True
        )
    ref = png(REFERENCE)
    assert REFERENCE.stat().st_size < 16_000
    assert mean_diff(frame0, ref) <= RAW_TOLERANCE
    steps = len(load_episode(quick_dataset, 0).steps["time"])
    sets = [f"--set=render.{k.split('.')[1]}={v}" for k, v in SMALL.items()]
    for suffix in (".mp4", ".gif"):
        out = tmp_path / f"ep{suffix}"
        assert drc(["render", str(quick_dataset), "--episode", "0", "--out", str(out), *sets]) == 0
        frames = list(iio.imiter(out))
        assert len(frames) == steps
        first = np.asarray(frames[0])[..., :3]
        assert mean_diff(first, ref) <= FIRST_FRAME_TOLERANCE, suffix
        assert mean_diff(np.asarray(frames[-1])[..., :3], ref) > FIRST_FRAME_TOLERANCE
    count, _ = imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "ep.mp4"))
    assert count == steps


def test_render_mujoco_episode_and_rerun_recording(mujoco_data, tmp_path, monkeypatch, capsys):
    ds = Dataset(mujoco_data)
    for ep in ds.episodes():
        out, rrd = tmp_path / f"ep{ep.metadata['index']}.mp4", tmp_path / "ep.rrd"
        argv = ["render", str(mujoco_data), "--episode", str(ep.metadata["index"])]
        argv += ["--out", str(out), "--rerun", str(rrd), "--overwrite"]
        assert drc_main(argv, monkeypatch) == 0
        steps = ep.steps
        n = len(steps["time"])
        count, secs = imageio_ffmpeg.count_frames_and_secs(str(out))
        assert count == n and secs == pytest.approx(n * 0.05, abs=0.051)
        # the recording, read back with rerun's own reader
        reader = rerun_chunk.RrdReader(rrd)
        assert [r.application_id for r in reader.recordings()] == ["drc"]
        chunks = reader.stream().to_chunks()
        by_path: dict[str, list] = {}
        for c in chunks:
            by_path.setdefault(c.entity_path, []).append(c)
        root = "/world/mujoco"
        for name in ("block", "gripper", "tool_cloud", "contacts", "forces/tool", "forces/ground"):
            rows = sum(c.num_rows for c in by_path[f"{root}/{name}"])
            assert rows == n, name
            assert all("step" in c.timeline_names for c in by_path[f"{root}/{name}"])
        assert all(c.is_static for c in by_path[f"{root}/block/prism"])
        cloud = {}
        for c in by_path[f"{root}/tool_cloud"]:
            batch = c.to_record_batch()
            step = batch.column("step").to_pylist()
            pos = batch.column("Points3D:positions").to_pylist()
            cloud.update(zip(step, pos, strict=True))
        assert sorted(cloud) == list(range(n))
        np.testing.assert_array_equal(
            np.asarray(cloud[n - 1], np.float32), steps["tool_cloud"][n - 1]
        )
        # the logged pose puts the prism where the planar pose puts the polygon (θ ≠ 0 in
        # the pivot)
        verts = np.asarray(ep.metadata["vertices"])
        np.testing.assert_allclose(
            logged_block_vertices(chunks, f"{root}/block", n - 1, verts),
            transform_points(steps["block_pose"][n - 1], verts),
            atol=1e-6,
        )
    assert abs(steps["block_pose"][-1, 2]) > 0.01  # the last episode is the pivot
    assert "wrote" in capsys.readouterr().out


def test_checkpoint_predictions_beside_the_labels(quick_dataset, quick_checkpoint, tmp_path):
    from learning.predict import observation_inputs, predict_one_step
    from viz.predict import load_model, predict_episode

    view = load_episode(quick_dataset, 1)
    model, norm, ckpt = load_model(quick_checkpoint)
    pred = predict_episode(model, norm, ckpt, view.metadata, view.steps)
    n = view.num_steps
    touching = view.steps["tool_in_contact"]
    assert not pred["valid"][0]
    np.testing.assert_array_equal(pred["valid"][1:], touching[:-1])
    # step 3's prediction is the model's one-step prediction from step 2 with action[2]
    row = {k: v[2] for k, v in view.steps.items()}
    inputs = observation_inputs(view.metadata, row, norm, float(ckpt["train"]["contact_height"]))
    one = predict_one_step(
        model, norm, inputs, row["ee_pose"], row["block_pose"], view.steps["action"][2][None]
    )
    for k in ("block_pose", "tool_point", "tool_force"):
        np.testing.assert_allclose(pred[k][3], one[k][0], atol=1e-9)
    # CQP forces only at predicted contacts, and they hold the block up
    env = pred["env_force"][pred["valid"]]
    assert np.all(env[~pred["env_contact"][pred["valid"]]] == 0)
    assert np.all(env[..., 1].sum(-1) > 0)
    labels_only = EpisodeAnimation([view], RenderConfig(width=320, height=208)).frame(3)
    with_model = EpisodeView(view.metadata, view.steps, view.label, pred)
    drawn = EpisodeAnimation([with_model], RenderConfig(width=320, height=208)).frame(3)
    assert mean_diff(labels_only, drawn) > 0.5  # the prediction is drawn
    out, rrd = tmp_path / "pred.gif", tmp_path / "pred.rrd"
    argv = ["render", str(quick_dataset), "--episode", "1", "--checkpoint", str(quick_checkpoint)]
    argv += ["--set", "render.device=auto"]  # the CPU here, as train's and track's `auto`
    assert drc([*argv, "--out", str(out), "--rerun", str(rrd)]) == 0
    assert len(list(iio.imiter(out))) == n
    paths = {c.entity_path for c in rerun_chunk.RrdReader(rrd).stream().to_chunks()}
    assert {"/world/synthetic/model/block", "/world/synthetic/model/forces/ground"} <= paths


def test_fresh_episodes_side_by_side(tmp_path, monkeypatch):
    pytest.importorskip("mujoco")
    pytest.importorskip("pydrake")
    from sims.config import load_generation_config
    from viz.episode import simulate_episode

    cfg_file = tmp_path / "tiny.toml"
    cfg_file.write_text(TINY_TOML)
    out = tmp_path / "both.mp4"
    argv = ["render", "--backends", "drake,mujoco", "--seed", "3", "--episode", "1"]
    argv += ["--config", str(cfg_file), "--out", str(out), "--set", "render.width=320"]
    assert drc_main(argv, monkeypatch) == 0
    frames = list(iio.imiter(out))
    # the episode simulated alone on each backend: the video has a frame per step
    alone = [
        simulate_episode(load_generation_config(cfg_file, {"seed": 3, "sim.backend": b}), 1)
        for b in ("drake", "mujoco")
    ]
    assert len(frames) == max(v.num_steps for v in alone)
    assert frames[0].shape[:2] == (400, 640)  # two panels of 320 px
    assert alone[0].metadata["seed"] == alone[1].metadata["seed"]


def test_bad_input_is_refused_with_a_message(quick_dataset, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # where the default --out (episode-<I>.mp4) would go

    def err(argv: list[str]) -> str:
        assert drc_main(argv, monkeypatch) == 2
        return capsys.readouterr().err

    data = str(quick_dataset)
    assert "--episode 7 is out of range" in err(["render", data, "--episode", "7"])
    assert "holds ok episodes 0–3 (4 of 4)" in err(["render", data, "--episode", "7"])
    msg = err(["render", data, "--out", str(tmp_path / "x.avi")])
    assert "unknown format '.avi'; allowed: .mp4, .gif, .png" in msg
    out = tmp_path / "x.gif"
    out.write_bytes(b"old")
    assert "exists; pass --overwrite" in err(["render", data, "--out", str(out)])
    assert out.read_bytes() == b"old"
    assert drc_main(["render", data, "--out", str(out), "--overwrite"], monkeypatch) == 0
    assert out.read_bytes()[:3] == b"GIF"
    assert "name a DATASET, or --backend" in err(["render"])
    assert "not both" in err(["render", data, "--backend", "mujoco"])
    assert "applies to simulated episodes" in err(["render", data, "--seed", "1"])
    assert "sim.backend 'bullet' is not known" in err(["render", "--backend", "bullet"])
    assert "unknown config field `render.widht`" in err(["render", data, "--set", "render.widht=3"])
    mp4 = str(tmp_path / "odd.mp4")
    assert "multiples of 16" in err(["render", data, "--out", mp4, "--set", "render.width=330"])
    assert "does not exist" in err(["render", data, "--checkpoint", str(tmp_path / "none.pt")])
    assert "render.device" in err(["render", data, "--set", "render.device=gpu"])
    assert "--step 99 is out of range: 0–7" in err(
        ["render", data, "--out", str(tmp_path / "s.png"), "--step", "99"]
    )
    rrd = str(tmp_path / "r.txt")
    assert "ends in .rrd" in err(["render", data, "--rerun", rrd])
    assert not list(tmp_path.glob("*.tmp*"))


def test_missing_extra_is_named(quick_dataset, tmp_path, monkeypatch):
    for name in ("imageio", "imageio.v2", "rerun"):
        monkeypatch.setitem(sys.modules, name, None)  # as if not installed
    with pytest.raises(ImportError, match=r"MP4 output needs .*pip install 'drc\[viz\]'"):
        render([load_episode(quick_dataset, 0)], tmp_path / "x.mp4")
    with pytest.raises(ImportError, match=r"Rerun output .*pip install 'drc\[viz\]'"):
        write_rerun([load_episode(quick_dataset, 0)], tmp_path / "x.rrd")
    assert not list(tmp_path.iterdir())


def test_rerun_static_scene(quick_dataset, tmp_path):
    views = [load_episode(quick_dataset, 0), load_episode(quick_dataset, 2)]
    info = write_rerun(views, tmp_path / "two.rrd")
    assert info["entities"] == ["world/synthetic", "world/synthetic_2"]
    store = rerun_chunk.RrdReader(tmp_path / "two.rrd").stream().collect()
    assert "/world/synthetic_2/block/prism" in store.summary()
    readme = [
        c
        for c in rerun_chunk.RrdReader(tmp_path / "two.rrd").stream().to_chunks()
        if c.entity_path == "/README"
    ]
    text = readme[0].to_record_batch().column("TextDocument:text").to_pylist()[0]
    assert "m per N" in json.dumps(text)


def test_importing_the_commands_is_light():
    code = (
        "import sys, argparse, drc.commands.viz as c; p = argparse.ArgumentParser(); "
        "c.register(p.add_subparsers()); "
        "bad = [m for m in ('matplotlib', 'torch', 'imageio', 'rerun', 'pyarrow', 'mujoco', "
        "'pydrake', 'warp', 'h5py') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
