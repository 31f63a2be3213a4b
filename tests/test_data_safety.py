"""Nothing lost, nothing silent: each test injects one real fault — a second writer on the
same directory, flipped bytes in a shard, a smaller rerun, a resume with another split,
Ctrl-C mid-generation, unwritable outputs, a damaged manifest or checkpoint, a closed pipe,
bad config input — and checks the refusal or recovery. Datasets are tiny MuJoCo runs or
synthetic ones written through the real store; processes and signals are real."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np
import pytest

from drc.cli import main
from sims.config import load_generation_config
from sims.generate import generate
from sims.store import (
    CHECKSUMS,
    LOCK_NAME,
    MANIFEST,
    Dataset,
    DatasetError,
    DatasetLock,
    sha256_file,
    shard_name,
)

pytest.importorskip("mujoco", reason="the generation tests run the MuJoCo backend")

from tests.test_store import tiny_config

REPO = Path(__file__).resolve().parents[1]
CHILD_TIMEOUT = 120  # s: generous for a loaded 2-core machine; the runs take a few seconds
REAP_TIMEOUT = 5  # s: terminated workers are reaped within ~10 ms here


# ----------------------------------------------------------------------------- helpers
CHILD_ENV = {
    **os.environ,
    "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]),
}
"""Child processes import this checkout first."""


def _sigint_as_in_a_terminal() -> None:
    """In the child before exec: SIGINT at its default, as a shell gives a foreground
    command; a test suite started in the background (`&`, nohup) inherits it ignored."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def drc_process(args: list[str], **kw) -> subprocess.Popen:
    """`python -m drc ARGS` as a real child process."""
    return subprocess.Popen([sys.executable, "-m", "drc", *args], env=CHILD_ENV, text=True, **kw)


def run_program(program: str, args: list[str]) -> subprocess.CompletedProcess:
    """`python -c PROGRAM ARGS` run to its end as a real child process of this checkout,
    SIGINT at its default, its output captured as text."""
    return subprocess.run(
        [sys.executable, "-c", program, *args],
        env=CHILD_ENV,
        capture_output=True,
        text=True,
        timeout=CHILD_TIMEOUT,
        preexec_fn=_sigint_as_in_a_terminal,
    )


HOLD_LOCK = (
    "import sys, time; from sims.lock import DatasetLock\n"
    "with DatasetLock(sys.argv[1]):\n    print('held', flush=True); time.sleep(60)"
)
"""`python -c` program: hold the writer lock of directory argv[1], then print "held"."""


@contextmanager
def running_program(program: str, root: Path, ready: str) -> Iterator[subprocess.Popen]:
    """`python -c PROGRAM ROOT` as a real child process of this checkout, once it has printed
    the line `ready`; killed when the block ends."""
    child = subprocess.Popen(
        [sys.executable, "-c", program, str(root)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
        env=CHILD_ENV,
    )
    try:
        assert child.stdout.readline().strip() == ready
        yield child
    finally:
        child.kill()
        child.wait()


def write_toml(
    path: Path,
    seed: int,
    episodes: int,
    per_shard: int,
    workers: int = 1,
    max_steps: int = 3,
    cells: int = 1,
) -> Path:
    path.write_text(
        f"seed = {seed}\n[tool]\ncells = {cells}\n"
        f"[policy]\nmax_steps = {max_steps}\nsettle_time = 0.05\n"
        "[camera]\npoints = 32\nwidth = 32\nheight = 24\n"
        f"[generate]\nepisodes = {episodes}\nepisodes_per_shard = {per_shard}\n"
        f"workers = {workers}\n"
    )
    return path


def wait_for(predicate, what: str, timeout: float = CHILD_TIMEOUT) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def holds_lock(root: Path, pid: int) -> bool:
    try:
        return f'"pid": {pid},' in (root / LOCK_NAME).read_text()
    except OSError:
        return False


def flip_byte(path: Path, dataset: str = "steps/tool_force") -> None:
    """Flip one bit in the middle of the first stored chunk of `dataset` (its data, not the
    file's structure: the file still opens, and unchecked readers read wrong values)."""
    with h5py.File(path, "r") as h:
        chunk = h[dataset].id.get_chunk_info(0)
    offset = chunk.byte_offset + chunk.size // 2
    with open(path, "r+b") as f:
        f.seek(offset)
        byte = f.read(1)[0]
        f.seek(offset)
        f.write(bytes([byte ^ 0x10]))


def run(args: list[str], capsys) -> tuple[int, str, str]:
    code = main(args)
    out = capsys.readouterr()
    return code, out.out, out.err


def step_arrays(root: Path) -> list[tuple[int, dict[str, np.ndarray]]]:
    return [(e.metadata["index"], e.steps) for e in Dataset(root).episodes()]


def assert_same_episodes(a: Path, b: Path, count: int | None = None) -> None:
    ea, eb = step_arrays(a), step_arrays(b)
    if count is not None:
        ea = [e for e in ea if e[0] < count]
    assert [i for i, _ in ea] == [i for i, _ in eb]
    for (_, sa), (_, sb) in zip(ea, eb, strict=True):
        for k in sa:
            np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)


@pytest.fixture(scope="module")
def six(tmp_path_factory) -> Path:
    """A finished 6-episode MuJoCo dataset, 2 episodes per shard."""
    out = tmp_path_factory.mktemp("six") / "data"
    generate(tiny_config(out, episodes=6), progress=False)
    return out


def copy_of(root: Path, tmp_path: Path, name: str = "copy") -> Path:
    out = tmp_path / name
    shutil.copytree(root, out)
    return out


# ----------------------------------------------------------------------------- 1. one writer
def test_second_generate_on_the_same_directory_is_refused_naming_the_holder(tmp_path, capsys):
    out = tmp_path / "data"
    # A's run lasts a second or two (B is refused within milliseconds of A's lock)
    a_cfg = write_toml(tmp_path / "a.toml", seed=1, episodes=4, per_shard=1, max_steps=20, cells=2)
    b_cfg = write_toml(tmp_path / "b.toml", seed=2, episodes=4, per_shard=1)
    a = drc_process(
        ["generate", "--config", str(a_cfg), "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        wait_for(lambda: holds_lock(out, a.pid) or a.poll() is not None, "the first writer")
        os.kill(a.pid, signal.SIGSTOP)  # A holds the lock mid-run, deterministically
        code, _, err = run(["generate", "--config", str(b_cfg), "--out", str(out)], capsys)
    finally:
        os.kill(a.pid, signal.SIGCONT)
    assert code == 2, err
    assert f"is locked by another writer: pid {a.pid}" in err and "drc generate" in err
    assert a.wait(CHILD_TIMEOUT) == 0, a.stderr.read()
    # the dataset is A's alone: one seed, one config digest in every shard, and it verifies
    info = Dataset(out).info
    assert info["seed"] == 1 and info["counts"]["episodes"] == 4
    for s in info["shards"]:
        with h5py.File(out / "data" / s["file"]) as h:
            assert h.attrs["config_digest"] == info["config_digest"]
    assert main(["inspect", str(out)]) == 0


def test_a_held_lock_protects_the_holders_partial_shards(tmp_path, capsys):
    out = tmp_path / "data"
    (out / "data").mkdir(parents=True)
    partial = out / "data" / (shard_name(0) + ".tmp")
    partial.write_bytes(b"being written by the holder")
    with running_program(HOLD_LOCK, out, "held") as holder:
        cfg = write_toml(tmp_path / "c.toml", seed=1, episodes=2, per_shard=1)
        code, _, err = run(["generate", "--config", str(cfg), "--out", str(out)], capsys)
        assert code == 2 and f"pid {holder.pid}" in err, err
        assert partial.exists()  # the refused writer swept nothing
        with pytest.raises(DatasetError, match=f"being written by pid {holder.pid}"):
            Dataset(out)  # readers wait for the writer too
    with DatasetLock(out):  # released when its holder died
        pass


# ----------------------------------------------------------------------------- 2. readers verify
def test_every_reader_refuses_a_flipped_byte(synthetic, trained_run, train_cmd, tmp_path, capsys):
    bad = copy_of(synthetic, tmp_path)
    flip_byte(bad / "data" / shard_name(1))
    ev_out = str(tmp_path / "ev")
    commands = {
        "inspect": ["inspect", str(bad)],
        "cqp": ["cqp", str(bad)],
        "train": train_cmd(bad, tmp_path / "t"),
        "evaluate": [
            "evaluate",
            "--checkpoint",
            str(trained_run / "best.pt"),
            "--dataset",
            str(bad),
            "--out",
            ev_out,
        ],
    }
    for name, args in commands.items():
        code, _, err = run(args, capsys)
        assert code == 2, (name, err)
        assert f"{shard_name(1)} does not match its checksum" in err, (name, err)
    assert not (tmp_path / "t" / "best.pt").exists()


def test_a_wrong_manifest_checksum_is_refused_unless_verification_is_off(
    synthetic, tmp_path, capsys
):
    root = copy_of(synthetic, tmp_path)
    info = json.loads((root / MANIFEST).read_text())
    info["shards"][0]["sha256"] = "0" * 64
    (root / MANIFEST).write_text(json.dumps(info))
    code, _, err = run(["cqp", str(root)], capsys)
    assert code == 2 and "does not match its checksum" in err
    code, out, _ = run(["cqp", str(root), "--no-verify"], capsys)
    assert code == 0 and "env force error" in out


def test_verification_hashes_a_shard_once_per_change(synthetic, tmp_path, monkeypatch):
    import sims.store as store

    root = copy_of(synthetic, tmp_path)
    Dataset(root)  # the copy has new inodes: hashed once, recorded in meta/checksums.json
    hashed = []
    real = store._hash_regular
    monkeypatch.setattr(store, "_hash_regular", lambda p, r: hashed.append(p.name) or real(p, r))
    Dataset(root)
    assert hashed == []
    with h5py.File(root / "data" / shard_name(0), "a") as h:
        h["steps"]["tool_force"][0] = [9.0, 9.0]
    with pytest.raises(DatasetError, match="checksum"):
        Dataset(root)
    assert hashed == [shard_name(0)]
    assert json.loads((root / CHECKSUMS).read_text())["format"] == "drc-checksums"


# ----------------------------------------------------------------------------- 3. no re-blessing
def test_rerun_regenerates_a_corrupt_shard_instead_of_blessing_it(six, tmp_path):
    out = copy_of(six, tmp_path)
    good = sha256_file(six / "data" / shard_name(1))
    flip_byte(out / "data" / shard_name(1))
    logs: list[str] = []
    info = generate(tiny_config(out, episodes=6), progress=False, log=logs.append)
    assert info["last_run"]["shards_written"] == 1
    assert any(shard_name(1) in m and "regenerating" in m for m in logs), logs
    assert sha256_file(out / "data" / shard_name(1)) == good  # the same bytes, made again
    assert_same_episodes(six, out)


def test_rerun_regenerates_an_unrecorded_shard(six, tmp_path):
    out = copy_of(six, tmp_path)
    (out / MANIFEST).unlink()
    (out / CHECKSUMS).unlink()  # as an interrupted run of an older drc leaves it
    logs: list[str] = []
    info = generate(tiny_config(out, episodes=6), progress=False, log=logs.append)
    assert info["last_run"]["shards_written"] == 3
    assert sum("no recorded checksum" in m for m in logs) == 3
    assert_same_episodes(six, out)


# ----------------------------------------------------------------------------- 4. no shrinking
def test_smaller_rerun_is_refused_and_truncation_is_deliberate(six, tmp_path, capsys):
    out = copy_of(six, tmp_path)
    before = {p.name: sha256_file(p) for p in sorted((out / "data").iterdir())}
    manifest = (out / MANIFEST).read_text()
    cfg = write_toml(tmp_path / "c.toml", seed=11, episodes=6, per_shard=2)
    code, _, err = run(
        ["generate", "--config", str(cfg), "--out", str(out), "--episodes", "4"], capsys
    )
    assert code == 2
    assert "holds 6 finished episodes" in err and "asks for 4" in err and "--truncate" in err
    assert {p.name: sha256_file(p) for p in sorted((out / "data").iterdir())} == before
    assert (out / MANIFEST).read_text() == manifest
    logs: list[str] = []
    info = generate(tiny_config(out, episodes=4), progress=False, truncate=True, log=logs.append)
    assert info["counts"]["episodes"] == 4 and info["last_run"]["shards_written"] == 0
    assert not (out / "data" / shard_name(2)).exists() and any("--truncate" in m for m in logs)
    assert_same_episodes(six, out, count=4)


# ----------------------------------------------------------------------------- 5. split on resume
def test_resume_with_another_split_is_refused(synthetic, trained_run, train_cmd, tmp_path, capsys):
    from learning.synthetic import write_synthetic_dataset

    run_dir = copy_of(trained_run, tmp_path, "run")
    last = str(run_dir / "last.pt")
    base = train_cmd(synthetic, run_dir, "--epochs", "2", "--resume", last)
    for field, value in (("split_seed", 1), ("val_fraction", 0.3), ("max_episodes", 8)):
        code, _, err = run([*base, "--set", f"train.{field}={value}"], capsys)
        assert code == 2, err
        assert f"train.{field} = {value} differs from the checkpoint's" in err
        assert "validation or test set" in err
    # same fields, but the dataset gained episodes (same config digest): the split moved
    more = write_synthetic_dataset(
        tmp_path / "more", episodes=14, num_steps=8, cloud_points=16, seed=3
    )
    args = [*base, "--dataset", str(more)]
    code, _, err = run(args, capsys)
    assert code == 2 and "split of" in err and "is not the checkpoint's" in err, err
    assert json.loads((run_dir / "history.json").read_text()) == json.loads(
        (trained_run / "history.json").read_text()
    )  # nothing was trained


# ----------------------------------------------------------------------------- 6. inspect checks
def _edit_manifest(root: Path, edit) -> None:
    info = json.loads((root / MANIFEST).read_text())
    edit(info)
    (root / MANIFEST).write_text(json.dumps(info))


def test_inspect_checks_the_shard_set_counts_and_finiteness(synthetic, tmp_path, capsys):
    # a manifest that lists fewer shards than exist (its counts made to agree)
    fewer = copy_of(synthetic, tmp_path, "fewer")

    def drop_last(info):
        last = info["shards"].pop()
        for key in ("episodes", "ok", "steps"):
            info["counts"][key] -= last[key]

    _edit_manifest(fewer, drop_last)
    code, _, err = run(["inspect", str(fewer)], capsys)
    assert code == 2 and f"does not list ({shard_name(2)}; it lists 2 of 3)" in err, err
    # counts that differ from the shards'
    counts = copy_of(synthetic, tmp_path, "counts")
    _edit_manifest(counts, lambda info: info["counts"].update(ok=info["counts"]["ok"] + 1))
    code, _, err = run(["inspect", str(counts)], capsys)
    assert code == 2 and "counts.ok = 11, its shards hold 10" in err, err
    # NaN labels whose checksum was updated to match
    nan = copy_of(synthetic, tmp_path, "nan")
    with h5py.File(nan / "data" / shard_name(1), "a") as h:
        h["steps"]["env_force"][3, 0, 1] = np.nan
    digest = sha256_file(nan / "data" / shard_name(1))
    _edit_manifest(nan, lambda info: info["shards"][1].update(sha256=digest))
    code, _, err = run(["inspect", str(nan)], capsys)
    assert code == 2 and "non-finite value(s) in `env_force`" in err and "episode #" in err
    code, _, err = run(["cqp", str(nan)], capsys)
    assert code == 2 and "non-finite" in err
    assert main(["inspect", str(synthetic)]) == 0


# ----------------------------------------------------------------------------- 7. no tracebacks
def test_ctrl_c_during_generate_exits_cleanly_and_the_run_resumes(tmp_path):
    out = tmp_path / "data"
    cfg = write_toml(
        tmp_path / "c.toml", seed=5, episodes=200, per_shard=1, workers=2, max_steps=20, cells=2
    )
    child = drc_process(
        ["generate", "--config", str(cfg), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        preexec_fn=_sigint_as_in_a_terminal,
    )
    try:
        wait_for(
            lambda: (out / "data" / shard_name(0)).exists() or child.poll() is not None,
            "the first shard",
        )
        os.killpg(child.pid, signal.SIGINT)  # as Ctrl-C: the whole process group
        _, err = child.communicate(timeout=CHILD_TIMEOUT)
    finally:
        if child.poll() is None:
            os.killpg(child.pid, signal.SIGKILL)
    assert child.returncode == 130, err
    assert (
        "Traceback" not in err
        and "interrupted:" in err
        and "run the same command again to resume" in err
    )
    finished = sorted(int(p.name[6:12]) for p in (out / "data").glob("shard-*.h5"))
    assert finished and len(finished) < 200
    # resume up to the last finished shard: the gaps are simulated, plus any shard a worker
    # renamed into place but the stopped parent never recorded (at most one per worker)
    n = finished[-1] + 1
    same = load_generation_config(cfg, {"generate.out": str(out), "generate.episodes": n})
    logs: list[str] = []
    info = generate(same, progress=False, log=logs.append)
    unrecorded = sum("no recorded checksum" in m for m in logs)
    assert unrecorded <= 2, logs
    assert info["last_run"]["shards_written"] == n - len(finished) + unrecorded
    assert not list((out / "data").glob("*.tmp"))
    Dataset(out)


CTRL_C_INSIDE_WAIT = """
import os, signal, sys, time
import concurrent.futures._base as base

enter, calls = base._AcquireFutures.__enter__, []

def enter_then_ctrl_c(self):
    enter(self)  # this thread now holds every pending future's lock
    calls.append(self)
    if len(calls) == 2:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # the SIGINT handler runs here, the locks still held

base._AcquireFutures.__enter__ = enter_then_ctrl_c
from drc.cli import main
sys.exit(main(sys.argv[1:]))
"""
"""`python -c` program: `drc ARGS` with a Ctrl-C landing inside `concurrent.futures.wait`
while it holds the futures' locks, a moment a real Ctrl-C can hit."""


def test_ctrl_c_while_the_parent_holds_the_futures_locks_does_not_hang(tmp_path):
    # A KeyboardInterrupt raised there left a future's lock held: the pool's manager thread
    # blocked on it and the interpreter hung at exit, after printing the message.
    out = tmp_path / "data"
    cfg = write_toml(
        tmp_path / "c.toml", seed=5, episodes=40, per_shard=1, workers=2, max_steps=20, cells=2
    )
    args = ["generate", "--config", str(cfg), "--out", str(out)]
    child = run_program(CTRL_C_INSIDE_WAIT, args)
    assert child.returncode == 130, child.stderr
    assert "Traceback" not in child.stderr and "interrupted:" in child.stderr
    assert not list((out / "data").glob("*.tmp"))


def test_an_error_mid_run_stops_the_pool_and_gives_sigint_back(tmp_path, monkeypatch):
    # While a pool runs, SIGINT only sets a flag; a run cut short by an error must put the
    # handler back (or a later Ctrl-C in the same Python would do nothing) and stop workers.
    import multiprocessing

    import sims.generate as gen

    def disk_full(self, *args) -> None:  # recording a finished shard: the pool is running
        raise OSError(28, "No space left on device")

    cfg = write_toml(tmp_path / "c.toml", seed=5, episodes=8, per_shard=1, workers=2)
    before = signal.getsignal(signal.SIGINT)
    monkeypatch.setattr(gen.ChecksumRecord, "add", disk_full)
    same = load_generation_config(cfg, {"generate.out": str(tmp_path / "data")})
    with pytest.raises(OSError, match="No space left") as raised:
        generate(same, progress=False)
    # `raised` keeps the traceback and so the run's frames alive, as an interactive session
    # does: nothing may rely on the garbage collector closing the run
    assert signal.getsignal(signal.SIGINT) is before
    # the workers are terminated; the pool's manager thread may be the one that reaps them
    wait_for(lambda: not multiprocessing.active_children(), "the workers' exit", REAP_TIMEOUT)
    assert raised.traceback


def test_unwritable_outputs_are_refused_with_the_path(synthetic, trained_run, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    cfg = write_toml(tmp_path / "c.toml", seed=1, episodes=2, per_shard=1)
    code, _, err = run(["generate", "--config", str(cfg), "--out", str(blocker / "d")], capsys)
    assert code == 2 and f"cannot create the dataset directory {blocker / 'd'}" in err, err
    code, _, err = run(["cqp", str(synthetic), "--json", str(blocker / "r.json")], capsys)
    assert code == 2 and str(blocker / "r.json") in err and "not an existing directory" in err
    code, _, err = run(
        ["evaluate", "--checkpoint", str(trained_run / "best.pt"), "--out", str(blocker / "ev")],
        capsys,
    )
    assert code == 2 and str(blocker) in err and "not a directory" in err, err
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            code, _, err = run(["generate", "--config", str(cfg), "--out", str(ro / "d")], capsys)
            assert code == 2 and "Permission denied" in err, err
            code, _, err = run(["cqp", str(synthetic), "--json", str(ro / "r.json")], capsys)
            assert code == 2 and "no permission" in err, err
        finally:
            ro.chmod(0o755)


def test_damaged_manifest_and_checkpoint_are_refused_with_a_message(
    synthetic, trained_run, tmp_path, capsys
):
    import torch

    from learning.checkpoint import load_checkpoint

    root = copy_of(synthetic, tmp_path)
    (root / MANIFEST).write_text("[1, 2]")
    code, _, err = run(["inspect", str(root)], capsys)
    assert code == 2 and "not a drc manifest (a JSON object expected, found a JSON list)" in err
    info = json.loads((synthetic / MANIFEST).read_text())
    del info["shards"]
    (root / MANIFEST).write_text(json.dumps(info))
    code, _, err = run(["cqp", str(root)], capsys)
    assert code == 2 and "has no `shards`" in err and "rebuild it" in err, err
    ckpt = load_checkpoint(trained_run / "best.pt")
    del ckpt["train"]
    torch.save(ckpt, tmp_path / "no-train.pt")
    code, _, err = run(["evaluate", "--checkpoint", str(tmp_path / "no-train.pt")], capsys)
    assert code == 2 and "lacks `train`" in err, err


def test_a_closed_pipe_ends_inspect_quietly(synthetic):
    read_end, write_end = os.pipe()
    os.close(read_end)  # as `drc inspect D | head` once head has exited
    child = drc_process(
        ["inspect", str(synthetic), "--json"], stdout=write_end, stderr=subprocess.PIPE
    )
    os.close(write_end)
    _, err = child.communicate(timeout=CHILD_TIMEOUT)
    assert child.returncode == 141 and err == "", err


# ----------------------------------------------------------------------------- 8. clear messages
def test_config_input_mistakes_are_named(tmp_path, capsys):
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "small.toml").write_text("")
    code, _, err = run(["generate", "--config", str(tmp_path / "configs")], capsys)
    assert code == 2 and "is a directory; name a TOML file in it (it holds small.toml)" in err
    latin = tmp_path / "latin1.toml"
    latin.write_bytes("# réglages\nseed = 1\n".encode("latin-1"))
    code, _, err = run(["generate", "--config", str(latin)], capsys)
    assert code == 2 and f"config file {latin} is not UTF-8" in err, err
    cfg = write_toml(tmp_path / "c.toml", seed=1, episodes=2, per_shard=1)
    out = str(tmp_path / "d")
    for bad in ("=3", "train..epochs=3", " =3"):
        code, _, err = run(["generate", "--config", str(cfg), "--out", out, "--set", bad], capsys)
        assert code == 2 and "not a dotted config field name" in err, (bad, err)
    for value in ("inf", "nan", "-inf"):
        args = [
            "generate",
            "--config",
            str(cfg),
            "--out",
            out,
            "--set",
            f"sim.mujoco.armature={value}",
        ]
        code, _, err = run(args, capsys)
        assert code == 2 and "`sim.mujoco.armature`" in err and "finite number" in err, err
    (tmp_path / "inf.toml").write_text("[scene]\nmass = [0.3, inf]\n")
    code, _, err = run(["generate", "--config", str(tmp_path / "inf.toml"), "--out", out], capsys)
    assert code == 2 and "`scene.mass.1` = inf" in err
    assert not Path(out).exists()


def test_one_episode_dataset_is_refused_for_validation(tmp_path, capsys, train_cmd):
    pytest.importorskip("torch")
    from learning.synthetic import write_synthetic_dataset

    one = write_synthetic_dataset(tmp_path / "one", episodes=1, num_steps=8, cloud_points=16)
    args = train_cmd(one, tmp_path / "t")
    code, _, err = run(args, capsys)
    assert code == 2 and "validation split (train.val_fraction = 0.1) 0 episode(s)" in err, err
    assert "train.val_fraction = 0" in err and "1 ok episodes" in err
    code, out, err = run(
        [*args, "--set", "train.val_fraction=0", "--set", "train.test_fraction=0"], capsys
    )
    assert code == 0, err
    assert "val: none" in out and "best.pt is chosen on each epoch's mean training loss" in out
    assert "training loss of epoch 1" in out
    assert json.loads((tmp_path / "t" / "history.json").read_text())[-1]["on"] == "train"


def test_non_finite_loss_is_an_error_not_a_silent_success(synthetic, tmp_path, capsys, train_cmd):
    pytest.importorskip("torch")
    nan = copy_of(synthetic, tmp_path, "nan")
    with h5py.File(nan / "data" / shard_name(0), "a") as h:
        h["steps"]["tool_cloud"][:, 0, 0] = np.nan  # one cloud point of every step
    digest = sha256_file(nan / "data" / shard_name(0))
    _edit_manifest(nan, lambda info: info["shards"][0].update(sha256=digest))
    args = train_cmd(nan, tmp_path / "t")
    code, _, err = run(args, capsys)
    assert code == 2 and "non-finite value(s) in `tool_cloud`" in err, err
    code, _, err = run([*args, "--overwrite", "--no-verify"], capsys)
    assert code == 2 and "validation loss is nan at epoch 1" in err and "drc inspect" in err, err
    assert not (tmp_path / "t" / "best.pt").exists()
