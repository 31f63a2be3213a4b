"""Nothing lost when a process dies, a disk fills or a reader races a writer: each test
injects one real fault — `kill -9` of generate's parent, SIGTERM, a full disk (a small tmpfs
in a private mount namespace), a reader and a writer on one directory, a stale writer's
worker, hostile files (symlinks to devices, FIFOs, shards declaring huge or foreign arrays,
deeply nested JSON and TOML), a damaged checkpoint, a stop between best.pt and last.pt —
and checks the refusal or recovery. Processes, signals, file systems and files are real."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from drc.cli import main
from sims.lock import DatasetLock, LockError, LockOwner
from sims.store import MANIFEST, Dataset, DatasetError, shard_name

pytest.importorskip("mujoco", reason="the generation tests run the MuJoCo backend")

from tests.test_data_safety import (
    CHILD_ENV,
    CHILD_TIMEOUT,
    HOLD_LOCK,
    REPO,
    _sigint_as_in_a_terminal,
    copy_of,
    drc_process,
    run,
    run_program,
    running_program,
    wait_for,
    write_toml,
)

WORKER_DEATH_S = 5.0
"""Seconds within which a worker must be gone after its parent dies: the kernel sends
SIGKILL at once (PR_SET_PDEATHSIG), ~10 ms here; the rest is slack for a loaded machine."""
STALE_S = 1.0
"""A file modified this long after a kill was written by a process that outlived it (a
rename in flight at the kill lands within milliseconds)."""


def pool_workers(parent: int) -> list[int]:
    """Pids of the generation workers of process `parent` (not its resource tracker)."""
    out = subprocess.run(["pgrep", "-P", str(parent)], capture_output=True, text=True).stdout
    pids = []
    for pid in map(int, out.split()):
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if b"spawn_main" in cmd and b"resource_tracker" not in cmd:
            pids.append(pid)
    return pids


def gone(pid: int) -> bool:
    """Whether process `pid` has exited (a zombie has)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] in "ZX"
    except OSError:
        return True


def started_generate(tmp_path: Path, **kw) -> tuple[subprocess.Popen, Path, list[int]]:
    """A 2-worker `drc generate` child that has written its first shard, and its workers."""
    out = tmp_path / "data"
    cfg = write_toml(tmp_path / "c.toml", seed=5, episodes=60, per_shard=1, workers=2, max_steps=12)
    child = drc_process(
        ["generate", "--config", str(cfg), "--out", str(out)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        preexec_fn=_sigint_as_in_a_terminal,
        **kw,
    )
    wait_for(
        lambda: any((out / "data").glob("shard-*.h5")) or child.poll() is not None,
        "the first shard",
    )
    workers = pool_workers(child.pid)
    assert child.poll() is None and len(workers) == 2, child.stderr.read()
    return child, out, workers


# ----------------------------------------------------------------------------- 1. process death
def test_kill_9_of_the_parent_takes_its_workers_and_nothing_more_is_written(tmp_path):
    child, out, workers = started_generate(tmp_path)
    child.kill()
    child.wait()
    killed = time.time()
    wait_for(lambda: all(gone(w) for w in workers), "the workers' death", WORKER_DEATH_S)
    time.sleep(STALE_S)
    late = [p.name for p in (out / "data").iterdir() if p.stat().st_mtime > killed + STALE_S]
    assert late == []
    with DatasetLock(out):  # the lock went with the parent; no one else writes
        pass


def test_sigterm_ends_generate_and_its_workers_with_a_message(tmp_path):
    for to_group in (False, True):  # to the parent alone, and to the process group (as `kill`)
        where = tmp_path / ("group" if to_group else "parent")
        where.mkdir()
        child, _, workers = started_generate(where, start_new_session=True)
        (os.killpg if to_group else os.kill)(child.pid, signal.SIGTERM)
        _, err = child.communicate(timeout=CHILD_TIMEOUT)
        assert child.returncode == 143, err
        assert "Traceback" not in err and "terminated (SIGTERM)" in err, err
        assert "run the same command again to resume" in err
        wait_for(lambda w=workers: all(map(gone, w)), "the workers' exit", WORKER_DEATH_S)


def test_a_writer_that_lost_the_lock_renames_nothing(tmp_path):
    from learning.synthetic import write_synthetic_dataset
    from sims.shard import write_shard

    src = write_synthetic_dataset(tmp_path / "src", episodes=2, num_steps=4, cloud_points=8)
    results = _results_of(src)
    out = tmp_path / "data"
    with running_program(HOLD_LOCK, out, "held") as holder:
        stale = LockOwner(str(out), "0" * 16)  # a worker of an earlier writer of `out`
        with pytest.raises(LockError, match=f"held by pid {holder.pid}"):
            write_shard(out / "data" / shard_name(0), 0, "digest", results, stale)
    with pytest.raises(LockError, match="no writer holds its lock"):
        write_shard(out / "data" / shard_name(0), 0, "digest", results, stale)
    assert list((out / "data").iterdir()) == []  # no shard, no temporary file
    with DatasetLock(out) as lock:  # the holder's own token passes
        write_shard(out / "data" / shard_name(0), 0, "digest", results, lock.owner)
    assert (out / "data" / shard_name(0)).is_file()


def _results_of(root: Path) -> list:
    from sims.episode import EpisodeResult

    class Spec:
        def __init__(self, index: int):
            self.index = index

    return [
        EpisodeResult(Spec(e.metadata["index"]), "ok", "", e.steps, e.metadata)
        for e in Dataset(root).episodes()
    ]


# ----------------------------------------------------------------------------- 2. full disk
def _namespace_prefix() -> list[str]:
    """How to get a private mount namespace here: as any user where user namespaces are
    allowed (`unshare -rm`), else as root (`unshare -m`)."""
    for prefix in (["unshare", "-rm"], ["unshare", "-m"]):
        probe = [*prefix, "sh", "-c", "mount -t tmpfs -o size=64k none /mnt 2>/dev/null || "
                 "mount -t tmpfs -o size=64k none /tmp"]  # fmt: skip
        try:
            if subprocess.run(probe, capture_output=True, timeout=30).returncode == 0:
                return prefix
        except (OSError, subprocess.TimeoutExpired):
            pass
    pytest.skip("no private mount namespace (unshare) for a small tmpfs")


DRC = f"{sys.executable} -m drc"


def on_small_disk(tmp_path: Path, size: str, script: str) -> dict[str, str]:
    """Run sh `script` where $DISK is a fresh tmpfs of `size` (seen by this script only) and
    $LOGS a directory outside it; returns the files the script wrote into $LOGS."""
    disk, logs = tmp_path / "disk", tmp_path / "logs"
    disk.mkdir()
    logs.mkdir()
    body = f'mount -t tmpfs -o size={size} none "{disk}" || exit 99\n{script}'
    env = {**CHILD_ENV, "DISK": str(disk), "LOGS": str(logs)}
    p = subprocess.run(
        [*_namespace_prefix(), "sh", "-c", body],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=10 * CHILD_TIMEOUT,
    )
    assert p.returncode == 0, p.stderr
    return {f.name: f.read_text() for f in logs.iterdir()}


def test_a_full_disk_stops_every_writer_with_one_message_and_nothing_partial(
    tmp_path, synthetic, train_cmd
):
    cfg = write_toml(tmp_path / "c.toml", seed=5, episodes=12, per_shard=1, workers=2)
    # ~290 kB left for training: best.pt (~190 kB) fits, last.pt beside it does not
    train = shlex.join(train_cmd(synthetic, "DISK/t", "--epochs", "2")).replace("DISK", "$DISK")
    logs = on_small_disk(
        tmp_path,
        "100k",
        f"""
{DRC} generate --config {cfg} --out $DISK/data 2>$LOGS/gen.err >/dev/null; echo $? >$LOGS/gen.rc
ls -a $DISK/data/data >$LOGS/gen.ls
mount -o remount,size=8m $DISK
{DRC} generate --config {cfg} --out $DISK/data >/dev/null 2>&1; echo $? >$LOGS/resume.rc
rm -r $DISK/data
dd if=/dev/zero of=$DISK/filler bs=1k count=7900 2>/dev/null
{DRC} {train} 2>$LOGS/train.err >/dev/null; echo $? >$LOGS/train.rc
dd if=/dev/zero of=$DISK/rest bs=1k 2>/dev/null
{DRC} render {synthetic} --episode 1 --out $DISK/a.mp4 2>$LOGS/mp4.err; echo $? >$LOGS/mp4.rc
ls $DISK >$LOGS/mp4.ls
rm $DISK/filler $DISK/rest
{DRC} {train} 2>$LOGS/rerun.err >/dev/null; echo $? >$LOGS/rerun.rc
""",
    )
    disk = tmp_path / "disk"
    for name, path in (("gen", disk / "data"), ("train", disk / "t"), ("mp4", disk / "a.mp4")):
        err = logs[f"{name}.err"]
        assert logs[f"{name}.rc"].strip() == "2", (name, err)
        lines = re.findall(r"drc \w+: [^\r\n]*", err)  # between progress-bar updates
        assert len(lines) == 1 and "error: cannot write" in lines[0] and str(path) in lines[0], err
        assert "Traceback" not in err, err
    assert "needs" in logs["gen.err"] and "free there" in logs["gen.err"]
    assert not [n for n in logs["gen.ls"].split() if n.endswith(".tmp")]  # nothing partial
    assert logs["resume.rc"].strip() == "0"  # the same command resumes once there is space
    assert "a.mp4" not in logs["mp4.ls"].split()  # no unreadable MP4 left under its name
    # a plain rerun over what the failed run kept is refused, not written over
    assert logs["rerun.rc"].strip() == "2" and "already holds a training run" in logs["rerun.err"]


# ----------------------------------------------------------------------------- 3. readers/writer
def test_a_writer_is_refused_while_a_reader_reads_naming_it(tmp_path, capsys):
    cfg = write_toml(tmp_path / "c.toml", seed=4, episodes=3, per_shard=4)
    out = tmp_path / "data"
    assert run(["generate", "--config", str(cfg), "--out", str(out)], capsys)[0] == 0
    before = (out / MANIFEST).read_text()
    reading = (
        "import sys, time; from sims.store import Dataset\n"
        "ds = Dataset(sys.argv[1]); print('reading', flush=True); time.sleep(60)"
    )
    with running_program(reading, out, "reading") as reader:
        args = ["generate", "--config", str(cfg), "--out", str(out), "--episodes", "6"]
        code, _, err = run(args, capsys)
        assert code == 2 and f"is being read by pid {reader.pid}" in err, err
        assert (out / MANIFEST).read_text() == before  # the shard it reads was not rewritten
    assert run(args, capsys)[0] == 0  # the reader is gone: so is its lock


def test_a_shard_replaced_after_verification_is_refused_not_read(tmp_path):
    from learning.synthetic import write_synthetic_dataset

    root = write_synthetic_dataset(tmp_path / "d", episodes=8, num_steps=4, cloud_points=8)
    ds = Dataset(root)
    ds.close()  # as a reader whose lock could not be taken (a read-only directory)
    shard = root / "data" / shard_name(1)
    copy = shard.with_name("copy")
    shutil.copy(shard, copy)
    os.replace(copy, shard)  # same bytes, another file: what a writer's rename does
    with pytest.raises(DatasetError, match="changed after this reader verified it"):
        list(ds.episodes())


# ----------------------------------------------------------------------------- 4. hostile files
def _hostile(shard: Path, field: str, declared: int | None = None, dtype: str = "f8") -> None:
    """Rewrite `shard` with `field` (a step field or metadata_json) declaring `declared`
    rows (sparse: the file stays small) or holding `dtype` data."""
    with h5py.File(shard, "a") as h:
        where = h if field == "metadata_json" else h["steps"]
        old = where[field]
        shape, kind = old.shape, old.dtype
        del where[field]
        if declared is not None:
            where.create_dataset(field, shape=(declared, *shape[1:]), dtype=kind, chunks=True)
        elif dtype == "S":
            where.create_dataset(field, data=np.array([b"x" * 8] * shape[0]))
        else:
            where.create_dataset(field, data=np.full(shape, 100, dtype))


def test_hostile_shards_are_refused_before_anything_is_allocated(synthetic, tmp_path, capsys):
    cases = {
        "steps/block_pose": ("block_pose", 400_000_000, "f8"),
        "string": ("block_pose", None, "S"),
        "int8": ("block_pose", None, "i1"),
        "metadata_json": ("metadata_json", 3 << 30, "u1"),
    }
    for name, (field, declared, dtype) in cases.items():
        root = copy_of(synthetic, tmp_path, name.replace("/", "_"))
        _hostile(root / "data" / shard_name(1), field, declared, dtype)
        for cmd in (["inspect", str(root), "--no-verify"], ["cqp", str(root), "--no-verify"]):
            code, out, err = run(cmd, capsys)
            assert code == 2, (name, cmd[0], out, err)
            assert (
                f"{shard_name(1)}: `{field if field == 'metadata_json' else 'steps/' + field}`"
                in err
            )
        code, _, err = run(["inspect", str(root)], capsys)  # verified: its checksum first
        assert code == 2 and "does not match its checksum" in err, err


def test_files_that_are_not_regular_are_never_opened(synthetic, tmp_path, capsys):
    root = copy_of(synthetic, tmp_path)
    shard = root / "data" / shard_name(1)
    shard.unlink()
    shard.symlink_to("/dev/zero")  # a verifying reader used to hash it for ever
    child = drc_process(["inspect", str(root)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _, err = child.communicate(timeout=CHILD_TIMEOUT)
    assert child.returncode == 2 and "a character device, not a regular file" in err, err
    shard.unlink()
    os.mkfifo(shard)
    code, _, err = run(["inspect", str(root), "--no-verify"], capsys)
    assert code == 2 and "is a FIFO, not a regular file" in err, err
    shard.unlink()
    shard.symlink_to(synthetic / "data" / shard_name(1))  # a regular file out of the dataset
    code, _, err = run(["inspect", str(root)], capsys)
    assert code == 2 and "is a symlink out of" in err, err


def test_a_resume_replaces_a_fifo_and_never_parses_a_mismatched_shard(tmp_path, capsys):
    cfg = write_toml(tmp_path / "c.toml", seed=3, episodes=6, per_shard=2)
    out = tmp_path / "data"
    args = ["generate", "--config", str(cfg), "--out", str(out)]
    assert run(args, capsys)[0] == 0
    _hostile(out / "data" / shard_name(0), "metadata_json", 3 << 30)  # 3 GB if ever read
    fifo = out / "data" / shard_name(1)
    fifo.unlink()
    os.mkfifo(fifo)
    child = drc_process(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _, err = child.communicate(timeout=CHILD_TIMEOUT)
    assert child.returncode == 0, err
    assert f"{shard_name(0)} is unusable (it does not match the SHA-256" in err
    assert f"{shard_name(1)} is unusable (shard {fifo} is a FIFO" in err
    assert main(["inspect", str(out)]) == 0


def test_deeply_nested_json_and_toml_are_refused_with_the_file(synthetic, tmp_path, capsys):
    deep = "[" * 100_000 + "]" * 100_000
    root = copy_of(synthetic, tmp_path, "manifest")
    (root / MANIFEST).write_text(deep)
    for cmd in (["inspect", str(root)], ["cqp", str(root), "--no-verify"]):
        code, _, err = run(cmd, capsys)
        assert code == 2 and f"{root / MANIFEST} nests arrays or objects too deeply" in err, err
    root = copy_of(synthetic, tmp_path, "checksums")
    (root / "meta" / "checksums.json").write_text(deep)  # a cache: ignored, every shard hashed
    assert run(["inspect", str(root)], capsys)[0] == 0
    toml = tmp_path / "deep.toml"
    toml.write_text("[scene]\nmass = " + "[" * 5000 + "]" * 5000 + "\n")
    code, _, err = run(["generate", "--config", str(toml)], capsys)
    assert code == 2 and f"config file {toml} nests tables or arrays more than 16" in err, err
    plain = write_toml(tmp_path / "c.toml", seed=1, episodes=2, per_shard=1)
    deep_set = ["--set", "scene.mass=" + "[" * 5000 + "]" * 5000]
    code, _, err = run(["generate", "--config", str(plain), *deep_set], capsys)
    assert code == 2 and "--set scene.mass=...: the value nests" in err, err


def test_counts_take_no_booleans_and_outputs_need_a_name(tmp_path, capsys):
    cfg = write_toml(tmp_path / "c.toml", seed=1, episodes=2, per_shard=1)
    cfg.write_text(cfg.read_text().replace("episodes = 2", "episodes = true"))
    code, _, err = run(["generate", "--config", str(cfg), "--out", str(tmp_path / "d")], capsys)
    assert code == 2 and "`generate.episodes` = True" in err and "is a boolean" in err, err
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        code, _, err = run(["generate", "--config", str(cfg), "--out", ""], capsys)
    finally:
        os.chdir(cwd)
    assert code == 2 and "`generate.out` = ''" in err and not (tmp_path / "meta").exists()
    code, _, err = run(["train", "--out", " "], capsys)
    assert code == 2 and "`train.out`" in err


# ----------------------------------------------------------------------------- 5. checkpoints
def test_a_damaged_checkpoint_is_refused_before_torch_reads_it(trained_run, tmp_path, capsys):
    best = tmp_path / "best.pt"
    evaluate = ["evaluate", "--checkpoint", str(best), "--out", str(tmp_path / "e")]
    raw = bytearray((trained_run / "best.pt").read_bytes())
    middle = len(raw) // 2
    raw[middle : middle + 64] = bytes(b ^ 0x5A for b in raw[middle : middle + 64])
    best.write_bytes(bytes(raw))
    code, _, err = run(evaluate, capsys)
    assert code == 2 and f"checkpoint {best} does not match its checksum" in err, err
    best.write_bytes(bytes(raw[:middle]))
    code, _, err = run(evaluate, capsys)
    assert code == 2 and "truncated or damaged" in err, err
    best.unlink()
    best.symlink_to("/dev/zero")
    code, _, err = run(evaluate, capsys)
    assert code == 2 and "not a regular file" in err, err


SIGINT_AT_SECOND_BEST = """
import os, signal, sys
real, calls = os.replace, []
def replace(src, dst, *a, **k):
    if str(dst).endswith("best.pt"):
        calls.append(dst)
        if len(calls) == 2:  # while the second epoch's best.pt is renamed into place
            os.kill(os.getpid(), signal.SIGINT)
            signal.getsignal(signal.SIGINT)  # a bytecode boundary: a live handler runs here
    return real(src, dst, *a, **k)
os.replace = replace
from drc.cli import main
sys.exit(main(sys.argv[1:]))
"""
"""`python -c` program: `drc ARGS` with a Ctrl-C landing while best.pt is written."""


def test_ctrl_c_while_best_pt_is_written_leaves_best_and_last_together(
    synthetic, tmp_path, train_cmd
):
    from learning.checkpoint import load_checkpoint

    out = tmp_path / "t"
    args = train_cmd(synthetic, out, "--epochs", "2", "--set", "train.lr=1e-3")
    child = run_program(SIGINT_AT_SECOND_BEST, args)
    assert child.returncode == 130 and "Traceback" not in child.stderr, child.stderr
    best, last = load_checkpoint(out / "best.pt"), load_checkpoint(out / "last.pt")
    history = json.loads((out / "history.json").read_text())
    assert [h["best"] for h in history] == [True, True], history
    assert best["step"] == last["step"] == history[-1]["step"] == last["best_step"]
    # a harder stop (kill -9) between the two renames: the resume rewrites best.pt from last
    shutil.copy(out / "last.pt", tmp_path / "keep.pt")
    code = main(train_cmd(synthetic, tmp_path / "t1", "--epochs", "1"))
    assert code == 0
    shutil.copy(tmp_path / "t1" / "best.pt", out / "best.pt")  # an older best
    assert main([*args, "--resume", str(out / "last.pt")]) == 0
    assert load_checkpoint(out / "best.pt")["step"] == last["step"]


CTRL_C_AT_START = """
import os, signal, sys
import sims.store as store
real = store.Dataset.__init__
def init(self, *a, **k):
    os.kill(os.getpid(), signal.SIGINT)
    return real(self, *a, **k)
store.Dataset.__init__ = init
from drc.cli import main
sys.exit(main(sys.argv[1:]))
"""
"""`python -c` program: `drc ARGS` with a Ctrl-C as train opens its dataset."""


def test_train_start_up_and_reruns_say_what_happened(
    synthetic, trained_run, tmp_path, train_cmd, capsys
):
    child = run_program(CTRL_C_AT_START, train_cmd(synthetic, tmp_path / "t"))
    assert child.returncode == 130 and child.stderr.strip() == "drc train: interrupted"
    run_dir = copy_of(trained_run, tmp_path, "run")
    (run_dir / "last.pt").unlink()  # as a full disk leaves a run: best.pt and history.json
    code, _, err = run(train_cmd(synthetic, run_dir), capsys)
    assert code == 2 and "already holds a training run (best.pt, history.json)" in err, err
    run_dir = copy_of(trained_run, tmp_path, "done")
    code, out, _ = run(
        [*train_cmd(synthetic, run_dir), "--resume", str(run_dir / "last.pt")], capsys
    )
    assert code == 0 and "has finished all 1 epochs" in out and "epoch 2" not in out, out
