"""sims/export.py (`drc export --format lerobot`): a LeRobot v3 dataset whose parquet holds
every step array exactly (read back with pyarrow and compared), whose metadata follows
LeRobot's published v3.0 layout (meta/info.json, stats.json, tasks.parquet, episodes), and
bad requests refused.

`lerobot` itself does not install next to the pinned torch, so it is not a test
dependency; `tests/lerobot_check.py EXPORT_DIR` loads an export with `LeRobotDataset` in an
environment that has it."""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

from drc.commands.viz import register  # noqa: E402
from learning.synthetic import write_synthetic_dataset  # noqa: E402
from sims.export import FIELD_MAP, ExportError, export_lerobot  # noqa: E402
from sims.scene import MAX_VERTICES  # noqa: E402
from sims.store import Dataset  # noqa: E402

CLOUD = 16
PAD = 20


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    return write_synthetic_dataset(
        tmp_path_factory.mktemp("syn") / "data",
        episodes=7,
        num_steps=6,
        cloud_points=CLOUD,
        seed=2,
        episodes_per_shard=3,
    )


@pytest.fixture(scope="module")
def exported(dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lerobot") / "drc_synthetic"
    export_lerobot(dataset, out, cloud_points=PAD)
    return out


def read_data(root: Path, info: dict) -> dict[str, np.ndarray]:
    """Every data file of the export, concatenated, as numpy arrays of the features' shapes."""
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    table = pa.concat_tables([pq.read_table(f) for f in files])
    out = {}
    for name, ft in info["features"].items():
        col = table.column(name).combine_chunks()
        shape = ft["shape"]
        if shape == [1]:
            arr = col.to_numpy(zero_copy_only=False)
        else:
            flat = col
            for _ in shape:
                flat = flat.flatten()
            arr = flat.to_numpy(zero_copy_only=False).reshape(len(table), *shape)
        assert arr.dtype == np.dtype(ft["dtype"]), (name, col.type)  # stored as declared
        out[name] = arr
    return out


def test_step_arrays_round_trip_exactly(dataset, exported):
    info = json.loads((exported / "meta" / "info.json").read_text())
    data = read_data(exported, info)
    episodes = list(Dataset(dataset).episodes())
    assert info["total_episodes"] == len(episodes)
    assert info["total_frames"] == sum(len(e.steps["time"]) for e in episodes)
    assert len(data["index"]) == info["total_frames"]
    np.testing.assert_array_equal(data["index"], np.arange(info["total_frames"]))
    for e, ep in enumerate(episodes):
        rows = data["episode_index"] == e
        st = ep.steps
        n = len(st["time"])
        assert rows.sum() == n
        np.testing.assert_array_equal(data["frame_index"][rows], np.arange(n))
        for field, feature in FIELD_MAP.items():
            got = data[feature][rows]
            want = st[field]
            if field == "tool_cloud":
                mask = data["observation.tool_cloud_mask"][rows]
                assert mask[:, :CLOUD].all() and not mask[:, CLOUD:].any()
                assert np.all(got[:, CLOUD:] == 0)
                got = got[:, :CLOUD]
            got = got.reshape(want.shape)
            assert got.dtype == want.dtype, field
            np.testing.assert_array_equal(got, want, err_msg=field)
        nv = ep.metadata["num_vertices"]
        verts = data["block_vertices"][rows]
        np.testing.assert_array_equal(
            verts[:, :nv], np.broadcast_to(ep.metadata["vertices"], (n, nv, 2))
        )
        np.testing.assert_array_equal(data["vertex_mask"][rows][0], np.arange(MAX_VERTICES) < nv)
        np.testing.assert_array_equal(
            data["timestamp"][rows], (np.arange(n) / info["fps"]).astype(np.float32)
        )


def test_metadata_follows_the_lerobot_v3_layout(dataset, exported):
    info = json.loads((exported / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["fps"] == 20 and isinstance(info["fps"], int)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None
    assert info["splits"] == {"train": f"0:{info['total_episodes']}"}
    for key in ("total_tasks", "chunks_size", "data_files_size_in_mb", "robot_type"):
        assert key in info
    feats = info["features"]
    for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[name]["shape"] == [1]
    assert feats["observation.tool_cloud"] == {
        "dtype": "float32",
        "shape": [PAD, 3],
        "names": ["point", "xyz"],
    }
    assert feats["env_force"]["shape"] == [MAX_VERTICES, 2]
    # every feature's column has that feature's fixed shape, typed as `datasets` stores it
    data = read_data(exported, info)
    schema = pq.read_schema(next((exported / "data").glob("chunk-000/file-000.parquet")))
    assert pa.types.is_floating(schema.field("time").type)
    assert schema.field("action").type == pa.list_(pa.float64(), 3)  # fixed-size list
    assert schema.field("env_force").type == pa.list_(pa.list_(pa.float64()))  # Array2D storage
    for name, ft in feats.items():
        assert data[name].shape[1:] == (tuple(ft["shape"]) if ft["shape"] != [1] else ())
    # episodes: one row each, frame ranges that tile the data, the data file they are in
    eps = pa.concat_tables(
        [pq.read_table(f) for f in sorted((exported / "meta" / "episodes").glob("*/*.parquet"))]
    ).to_pylist()
    assert [e["episode_index"] for e in eps] == list(range(info["total_episodes"]))
    assert eps[0]["dataset_from_index"] == 0
    for a, b in itertools.pairwise(eps):
        assert a["dataset_to_index"] == b["dataset_from_index"]
    assert eps[-1]["dataset_to_index"] == info["total_frames"]
    src = [e.metadata for e in Dataset(dataset).episodes()]
    for e, m in zip(eps, src, strict=True):
        assert e["length"] == e["dataset_to_index"] - e["dataset_from_index"] == m["num_steps"]
        path = exported / info["data_path"].format(
            chunk_index=e["data/chunk_index"], file_index=e["data/file_index"]
        )
        assert path.is_file()
        assert e["drc/index"] == m["index"] and json.loads(e["drc/metadata"])["seed"] == m["seed"]
        assert e["tasks"] == [f"{m['primitive']} the {m['shape']}"]
        assert e["stats/action/count"] == [e["length"]]
        assert np.asarray(e["stats/env_force/mean"]).shape == (MAX_VERTICES, 2)
        for key in ("meta/episodes/chunk_index", "meta/episodes/file_index"):
            assert e[key] == 0
    # tasks: indexed by task for pandas (LeRobot reads it with pd.read_parquet)
    tasks = pq.read_table(exported / "meta" / "tasks.parquet")
    pandas_meta = json.loads(tasks.schema.metadata[b"pandas"])
    assert pandas_meta["index_columns"] == ["task"]
    assert sorted(tasks.column("task_index").to_pylist()) == list(range(info["total_tasks"]))
    assert set(tasks.column("task").to_pylist()) == {e["tasks"][0] for e in eps}
    # statistics over all frames, per feature element
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    assert set(stats) == set(feats)
    for name in ("observation.state", "env_force", "tool_in_contact", "index"):
        x = data[name].astype(np.float64).reshape(len(data["index"]), *feats[name]["shape"])
        s = stats[name]
        assert set(s) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
        np.testing.assert_allclose(s["mean"], x.mean(0), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(s["std"], x.std(0), rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(s["min"], x.min(0))
        assert s["count"] == [len(x)]


def test_cli_export_and_refusals(dataset, tmp_path, capsys):
    def drc(argv):
        parser = argparse.ArgumentParser(prog="drc")
        register(parser.add_subparsers(dest="command", required=True))
        args = parser.parse_args(argv)
        return args.run(args)

    out = tmp_path / "lr"
    assert drc(["export", str(dataset), "--format", "lerobot", "--out", str(out)]) == 0
    assert "LeRobot v3.0, 7 episodes" in capsys.readouterr().out
    with pytest.raises(ExportError, match="allowed: lerobot"):
        drc(["export", str(dataset), "--format", "rlds", "--out", str(tmp_path / "x")])
    with pytest.raises(ExportError, match="exists and is not empty; pass --overwrite"):
        drc(["export", str(dataset), "--out", str(out)])
    before = (out / "meta" / "info.json").stat().st_mtime_ns
    assert drc(["export", str(dataset), "--out", str(out), "--overwrite"]) == 0
    assert (out / "meta" / "info.json").stat().st_mtime_ns != before
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(ExportError, match="not a LeRobot dataset"):
        drc(["export", str(dataset), "--out", str(other), "--overwrite"])
    assert (other / "keep.txt").read_text() == "mine"
    with pytest.raises(ExportError, match="inside it"):
        drc(["export", str(dataset), "--out", str(dataset / "lerobot")])
    with pytest.raises(ExportError, match="below the dataset's 16 points"):
        drc(["export", str(dataset), "--out", str(tmp_path / "y"), "--cloud-points", "8"])
    assert not (tmp_path / "y").exists()
    assert not list(tmp_path.glob(".*tmp"))


def test_export_imports_no_torch_or_simulator(dataset, tmp_path):
    code = (
        "import sys; from sims.export import export_lerobot; "
        f"export_lerobot({str(dataset)!r}, {str(tmp_path / 'lr')!r}); "
        "bad = [m for m in ('torch', 'mujoco', 'pydrake', 'warp', 'matplotlib') "
        "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
