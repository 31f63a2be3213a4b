"""Dataset store and generation driver: atomic shards, resume, refusal of bad files, and
output independent of the worker count. Runs real (tiny) MuJoCo episodes."""

import json
import shutil

import h5py
import numpy as np
import pytest

from sims.config import GenerationConfig
from sims.generate import generate
from sims.schema import STEP_FIELD_NAMES
from sims.store import (
    PHYSICS_VERSION,
    STAT_FIELDS,
    Dataset,
    DatasetError,
    sha256_file,
    shard_name,
)

pytest.importorskip("mujoco", reason="the store tests generate with the MuJoCo backend")


def tiny_config(out, **generate_overrides) -> GenerationConfig:
    return GenerationConfig(
        seed=11,
        sim={"backend": "mujoco"},
        tool={"cells": 1},
        policy={"max_steps": 3, "settle_time": 0.05},
        camera={"points": 32, "width": 32, "height": 24},
        generate={
            "episodes": 5,
            "episodes_per_shard": 2,
            "workers": 1,
            "out": str(out),
            **generate_overrides,
        },
    )


def arrays(root):
    ds = Dataset(root, verify=True)
    return [(e.metadata["index"], e.steps) for e in ds.episodes()], ds


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "data"
    generate(tiny_config(out), progress=False)
    return out


def test_manifest_counts_and_stats(reference):
    ds = Dataset(reference, verify=True)
    info = ds.info
    assert info["counts"]["episodes"] == 5
    assert info["counts"]["ok"] + info["counts"]["rejected"] == 5
    assert len(info["shards"]) == 3
    assert info["config"]["seed"] == 11 and info["backend"] == "mujoco"
    assert "mujoco" in info["backend_versions"]
    eps = list(ds.episodes())
    # statistics of the stored float fields only, over the in-contact steps
    assert list(info["stats"]) == list(STAT_FIELDS)
    force = np.concatenate([e.steps["tool_force"][e.steps["tool_in_contact"]] for e in eps])
    assert info["stats"]["tool_force"]["count"] == len(force) > 0
    np.testing.assert_allclose(info["stats"]["tool_force"]["mean"], force.mean(0), atol=1e-12)
    assert [e.metadata["index"] for e in eps] == sorted(e.metadata["index"] for e in eps)
    assert set(eps[0].steps) == set(STEP_FIELD_NAMES)


def test_same_seed_same_arrays_whatever_the_worker_count(reference, tmp_path):
    out = tmp_path / "data"
    generate(tiny_config(out, workers=2), progress=False)
    a, _ = arrays(reference)
    b, _ = arrays(out)
    assert [i for i, _ in a] == [i for i, _ in b]
    for (_, sa), (_, sb) in zip(a, b, strict=True):
        for k in sa:
            np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


def test_one_worker_per_listed_device_gives_the_same_arrays(reference, tmp_path):
    out = tmp_path / "data"
    generate(tiny_config(out, devices=["cpu", "cpu"]), progress=False)
    a, _ = arrays(reference)
    b, _ = arrays(out)
    for (_, sa), (_, sb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(sa["tool_wrench"], sb["tool_wrench"])


def test_a_later_first_episode_holds_the_same_episodes(reference, tmp_path):
    """Episodes 2..4 on their own (generate.first_episode = 2) are bitwise episodes 2..4 of
    the dataset that starts at 0; resuming with another first_episode is refused."""
    out = tmp_path / "data"
    info = generate(tiny_config(out, first_episode=2, episodes=3), progress=False)
    assert info["counts"]["episodes"] == 3 and len(info["shards"]) == 2
    a = dict(arrays(reference)[0])
    b, _ = arrays(out)
    assert [i for i, _ in b] == [i for i in sorted(a) if i >= 2]
    for i, steps in b:
        for k in steps:
            np.testing.assert_array_equal(steps[k], a[i][k], err_msg=f"episode {i} {k}")
    with pytest.raises(DatasetError, match=r"generate\.first_episode = 0"):
        generate(tiny_config(out, episodes=5), progress=False)


def test_interrupted_generation_resumes_without_duplicates_or_gaps(reference, tmp_path):
    out = tmp_path / "data"
    shutil.copytree(reference, out)
    (out / "meta" / "info.json").unlink()  # as if stopped before the manifest
    (out / "data" / shard_name(1)).unlink()  # a shard never written
    (out / "data" / (shard_name(2) + ".tmp")).write_bytes(b"half a shard")  # killed mid-write
    info = generate(tiny_config(out), progress=False)
    assert info["last_run"]["shards_written"] == 1
    assert not (out / "data" / (shard_name(2) + ".tmp")).exists()  # stale partial removed
    a, _ = arrays(reference)
    b, _ = arrays(out)
    assert [i for i, _ in a] == [i for i, _ in b]
    for (_, sa), (_, sb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(sa["block_pose"], sb["block_pose"])


def test_truncated_shard_is_refused_and_regenerated(reference, tmp_path):
    out = tmp_path / "data"
    shutil.copytree(reference, out)
    path = out / "data" / shard_name(0)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=r"corrupt or truncated|checksum"):
        list(Dataset(out, verify=True).episodes())
    with pytest.raises(DatasetError, match="corrupt or truncated"):
        list(Dataset(out, verify=False).episodes())
    generate(tiny_config(out), progress=False)  # resume replaces the broken shard
    Dataset(out, verify=True)


def test_modified_shard_fails_its_checksum(reference, tmp_path):
    out = tmp_path / "data"
    shutil.copytree(reference, out)
    with h5py.File(out / "data" / shard_name(0), "a") as h:
        h["steps"]["tool_force"][0] = [99.0, 99.0]
    with pytest.raises(DatasetError, match="checksum"):
        Dataset(out, verify=True)


def test_foreign_version_and_foreign_files_are_refused(reference, tmp_path):
    out = tmp_path / "data"
    shutil.copytree(reference, out)
    with h5py.File(out / "data" / shard_name(0), "a") as h:
        h.attrs["schema_version"] = "0.1"
    with pytest.raises(DatasetError, match="checksum"):  # verified by default
        Dataset(out)
    with pytest.raises(DatasetError, match=r"schema version 0\.1.*regenerate"):
        list(Dataset(out, verify=False).episodes())
    info = json.loads((out / "meta" / "info.json").read_text())
    info["schema_version"] = "9.9"
    (out / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"schema version 9\.9"):
        Dataset(out)
    with h5py.File(tmp_path / "foreign.h5", "w") as h:
        h["x"] = 1
    (tmp_path / "foreign" / "meta").mkdir(parents=True)
    (tmp_path / "foreign" / "meta" / "info.json").write_text('{"format": "other"}')
    with pytest.raises(DatasetError, match="not a drc dataset"):
        Dataset(tmp_path / "foreign")
    with pytest.raises(DatasetError, match="no meta"):
        Dataset(tmp_path)


def test_data_made_with_the_old_physics_is_refused_with_how_to_regenerate(reference, tmp_path):
    """Datasets from before the one-tool physics (no recorded physics version) are refused by
    readers and by a resumed generation, with the reason and the command that regenerates."""
    out = tmp_path / "data"
    shutil.copytree(reference, out)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["physics_version"] == PHYSICS_VERSION
    del info["physics_version"]
    (out / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(DatasetError, match=r"physics version 1.*changed.*drc generate"):
        Dataset(out)
    with h5py.File(out / "data" / shard_name(1), "a") as h:
        del h.attrs["physics_version"]
    # as an older drc recorded it: the shard's checksum is its own (resume parses only a
    # shard that matches its recorded checksum)
    record = json.loads((out / "meta" / "checksums.json").read_text())
    record["shards"][shard_name(1)] = {"sha256": sha256_file(out / "data" / shard_name(1))}
    (out / "meta" / "checksums.json").write_text(json.dumps(record))
    with pytest.raises(DatasetError, match=r"shard-000001\.h5 was made with physics version 1"):
        generate(tiny_config(out), progress=False)


def test_resume_with_another_config_is_refused(reference, tmp_path):
    out = tmp_path / "data"
    shutil.copytree(reference, out)
    other = tiny_config(out).model_copy(update={"seed": 12})
    with pytest.raises(DatasetError, match="another config"):
        generate(other, progress=False)


def test_digest_covers_only_what_decides_the_data(monkeypatch):
    import sims.store
    from drc.config import Config
    from sims.store import config_digest, config_digest_v1, digest_matches

    base = Config().model_dump(mode="json")
    same = Config(
        train={"epochs": 3},
        sim={"warp": {"dt": 0.001}},
        generate={"workers": 7, "out": "elsewhere"},
        tool={"cells": Config().tool.cells},  # a default written out is still the default
    ).model_dump(mode="json")
    assert config_digest(base) == config_digest(same)
    changed_configs = (
        Config(seed=1),
        Config(sim={"mujoco": {"dt": 0.002}}),
        Config(camera={"points": 64}),
        Config(generate={"episodes_per_shard": 8}),
    )
    digests = {config_digest(c.model_dump(mode="json")) for c in changed_configs}
    assert len(digests) == len(changed_configs) and config_digest(base) not in digests
    # a field that did not exist when a dataset was made, added at its default (or one
    # removed while at its default), leaves that dataset's digest as it was
    older = json.loads(json.dumps(base))
    del older["tool"]["cells"], older["sim"]["mujoco"]["dt"]
    assert config_digest(older) == config_digest(base)
    assert config_digest(older) != config_digest(Config(tool={"cells": 5}).model_dump(mode="json"))
    # what a default means is pinned by the physics version
    before = config_digest(base)
    monkeypatch.setattr(sims.store, "PHYSICS_VERSION", PHYSICS_VERSION + 1)
    assert config_digest(base) != before
    monkeypatch.undo()
    # datasets written under the earlier rule (every field hashed) still match their config
    assert config_digest_v1(base) != config_digest(base)
    assert digest_matches(config_digest_v1(base), same)
    assert not digest_matches(config_digest_v1(base), changed_configs[0].model_dump(mode="json"))


def test_force_blow_up_is_rejected_with_its_reason():
    from sims.backends.base import StepResult
    from sims.episode import check_state

    cfg = GenerationConfig()
    state = StepResult(
        time=0.1,
        ee_pose=np.zeros(3),
        block_pose=np.zeros(3),
        block_velocity=np.zeros(3),
        env_force=np.array([[0.0, 130.0], [0.0, 1.0]]),
        vertex_contact=np.ones(2, bool),
        tool_wrench=np.array([3.0, -125.0, 0.0]),
        tool_centroid=np.zeros(2),
        tool_in_contact=True,
        max_penetration=0.0,
        tool_surface_vertices=np.zeros((0, 3)),
        tool_surface_triangles=np.zeros((0, 3), int),
    )
    assert "force blow-up 130 N > sim.max_force 25.0 N" in check_state(cfg, state)
    state.tool_wrench[:] = [1.0, -2.0, 0.0]
    state.env_force[0, 1] = 2.0
    assert check_state(cfg, state) == ""
