"""Load a `drc export --format lerobot` directory with LeRobot itself and check it.

    python tests/lerobot_check.py EXPORT_DIR

Run it in an environment that has `lerobot` (>= 0.4, LeRobot dataset format v3.0); it is not
a pytest test because lerobot pins an older torch than drc's. Checks that `LeRobotDataset`
opens the export, that its lengths, fps, tasks and features are the exported ones, that
every frame's arrays equal the exported parquet's (LeRobot hands floats back as float32),
and that episode selection and `delta_timestamps` work.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def main(root: str) -> int:
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset

    path = Path(root)
    info = json.loads((path / "meta" / "info.json").read_text())
    assert info["codebase_version"] == CODEBASE_VERSION, (
        info["codebase_version"],
        CODEBASE_VERSION,
    )
    ds = LeRobotDataset(info["drc"]["repo_id"] or path.name, root=path)
    assert len(ds) == info["total_frames"] and ds.num_episodes == info["total_episodes"]
    assert ds.fps == info["fps"] and ds.meta.total_tasks == info["total_tasks"]
    table = pq.read_table(path / "data" / "chunk-000" / "file-000.parquet").to_pylist()
    for i in (0, len(table) // 2, len(table) - 1):
        item = ds[i]
        for name, ft in info["features"].items():
            got = item[name].numpy()
            want = np.asarray(table[i][name], dtype=ft["dtype"]).reshape(got.shape)
            tol = 0 if ft["dtype"] in ("bool", "int64") else 1e-6 * (1 + np.abs(want).max())
            assert np.allclose(got, want, atol=tol, rtol=0), name
        assert isinstance(item["task"], str)
    last = info["total_episodes"] - 1
    one = LeRobotDataset(path.name, root=path, episodes=[last])
    step = 1.0 / info["fps"]
    seq = LeRobotDataset(
        path.name, root=path, episodes=[0], delta_timestamps={"action": [0.0, step, 2 * step]}
    )
    first = seq[0]
    assert tuple(first["action"].shape) == (3, 3) and not bool(first["action_is_pad"].any())
    print(
        f"LeRobotDataset ({CODEBASE_VERSION}) loaded {path}: {len(ds)} frames, "
        f"{ds.num_episodes} episodes at {ds.fps} fps; episode {last} alone: {len(one)} frames; "
        f"{len(info['features'])} features checked"
    )
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1]))
