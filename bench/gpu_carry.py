"""What the GPU calls carry, prepared here, and what they bring back, merged here
(bench/README.md, "GPU runs").

    python bench/gpu_carry.py prepare        # .carry/a, .carry/b, … (and the calls to make)
    python bench/gpu_carry.py merge FILE     # a returned gpu-all.tar.gz into bench/results

prepare: downloads the pinned wheels for the device machine's Python (3.12, x86-64, no
registry there), unpacks them into one site folder without their tests and examples, packs
it as two tar|xz archives — `site-small.tar.xz` (everything but Warp) and `warp.tar.xz`, cut
into parts — and the project as `drc.tar.gz` (this checkout's tracked and
untracked-not-ignored files). Call 1 carries `.carry/a` (project, small archive, Warp's first
part) and `.carry/state` (the last tarball that came back, if any); each later call the
next folder (`.carry/b`, `.carry/c`, …: Warp's next part), each within the 64 MiB a call may
carry with the checkout it sends. It prints the calls.

merge: the tarball's result files into bench/results (only the sections the device machine
added or changed, from its results/changed.json; runs lists are joined), and the tarball
kept as .carry/state/gpu-all.tar.gz for the next call.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import subprocess
import sys
import tarfile
import tempfile
import zipfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PINS = (
    "warp-lang==1.19.0",
    "newton==1.8.0",
    "mujoco-warp==4.0.0",
    "mujoco==4.0.1",
    "mujoco-core==4.0.1",
    "pydantic==2.14.4",
    "pydantic-core==2.50.5",
    "annotated-types==0.8.0",
    "typing-inspection==0.4.5",
    "typing-extensions==4.16.0",
    "piqp==0.7.0",
)
"""The wheels the device image lacks (its numpy, scipy, h5py, torch, absl-py and etils
serve); mujoco's glfw, pyopengl and mujoco-studio are left out (viewer only)."""
PLATFORM = (
    "--only-binary=:all:",
    "--python-version",
    "3.12",
    "--implementation",
    "cp",
    *(
        a
        for p in ("manylinux_2_28", "manylinux_2_27", "manylinux_2_17", "manylinux2014")
        for a in ("--platform", f"{p}_x86_64")
    ),
)
"""The device machine's interpreter (python3 3.12, x86-64; KINDS.md)."""
STRIP = ("warp/examples", "warp/tests", "newton/examples", "newton/tests", "mujoco_warp/test_data")
"""Folders of the unpacked wheels that nothing here imports."""
SPLIT = ("warp", "warp_lang-")
"""Top-level names (prefixes) of the archive cut into parts: Warp."""
SMALL_ARCHIVE = "site-small.tar.xz"
LABELS_ARCHIVE = "calib-reference.tar.gz"
"""The calibration label cache (`prepare --labels`), unpacked as site/calib-reference."""
SPLIT_ARCHIVE = "warp.tar.xz"
CALL_LIMIT = 64 * 2**20
"""Bytes one call may carry: the checkout it sends and its carried folders together."""
FOLDER_EXTRA = 8192
"""Bytes of a folder's gpu_all.sh and SHA256SUMS."""
MARGIN = 2**20


def prepare(
    carry: Path,
    wheels: Path,
    tree: Path,
    split_names: tuple[str, ...] = SPLIT,
    site: Path | None = None,
    part_bytes: int | None = None,
    state_room: int = 0,
    labels: Path | None = None,
) -> dict[str, int]:
    """Fill carry/a, carry/b, … (one folder a call) and carry/state; returns the bytes of
    each folder and of the checkout `tree` the calls send. Call 1 carries the project, the
    small archive, the split archive's first part and room for `state_room` bytes of state;
    each later call the next part. `site`: an unpacked site folder to pack instead of the
    downloaded wheels; `part_bytes`: cut the split archive into parts of this size instead of
    what each call has room for; `labels`: a calibration label cache (`calibrate.cache`)
    carried by the last call as LABELS_ARCHIVE, for the calibrate stage."""
    with tempfile.TemporaryDirectory() as tmp:
        small, split = packed_archives(wheels, site, split_names, Path(tmp))
        for old in carry.glob("[a-z]"):
            shutil.rmtree(old)
        first = carry / "a"
        first.mkdir(parents=True)
        shutil.copy(small, first / SMALL_ARCHIVE)
        project_tarball(REPO, first / "drc.tar.gz")
        whole = split.read_bytes()
    tree_bytes = checkout_bytes(tree)
    fixed = sum(_size(p) for p in first.iterdir()) + 2 * FOLDER_EXTRA
    rooms = [CALL_LIMIT - tree_bytes - fixed - state_room - MARGIN]
    rooms.append(CALL_LIMIT - tree_bytes - FOLDER_EXTRA - MARGIN)
    if min(rooms) <= 0 or (part_bytes or 1) <= 0:
        raise SystemExit(f"gpu_carry: no room for Warp in a call: {rooms} B")
    parts, at = [], 0
    while at < len(whole):
        n = part_bytes or rooms[min(len(parts), 1)]
        parts.append(whole[at : at + n])
        at += n
    names = [f"{SPLIT_ARCHIVE}.part{k + 1}" for k in range(len(parts))]
    sums = [
        f"{_sha(first / SMALL_ARCHIVE)}  {SMALL_ARCHIVE}",
        f"{hashlib.sha256(whole).hexdigest()}  {SPLIT_ARCHIVE}  {' '.join(names)}",
    ]
    folders = [carry / chr(ord("a") + k) for k in range(len(parts))]
    if labels is not None:
        folders[-1].mkdir(exist_ok=True)
        labels_tarball(labels, folders[-1] / LABELS_ARCHIVE)
        sums.append(f"{_sha(folders[-1] / LABELS_ARCHIVE)}  {LABELS_ARCHIVE}")
        if _dir_bytes(folders[-1]) + len(parts[-1]) + tree_bytes + MARGIN > CALL_LIMIT:
            raise SystemExit(f"gpu_carry: {labels} does not fit the last call: carry fewer labels")
    for folder, name, data in zip(folders, names, parts, strict=True):
        folder.mkdir(exist_ok=True)
        (folder / name).write_bytes(data)
        shutil.copy(REPO / "bench" / "gpu_all.sh", folder / "gpu_all.sh")
        (folder / "SHA256SUMS").write_text("\n".join(sums) + "\n")
    (carry / "state").mkdir(exist_ok=True)
    return {"checkout": tree_bytes, **{f.name: _dir_bytes(f) for f in folders}}


def packed_archives(
    wheels: Path, site: Path | None, split_names: tuple[str, ...], scratch: Path
) -> tuple[Path, Path]:
    """(small, split) tar|xz archives of the site: of `site` if given (into `scratch`), else
    of the downloaded wheels, kept in wheels/packed and reused while the wheels and the
    packing rules stay the same (xz -9 of Warp takes many minutes)."""
    if site is not None:
        small, big = _names(site, split_names)
        _tar_xz(site, small, scratch / SMALL_ARCHIVE)
        _tar_xz(site, big, scratch / SPLIT_ARCHIVE)
        return scratch / SMALL_ARCHIVE, scratch / SPLIT_ARCHIVE
    found = download(wheels)
    rules = [[w.name, _size(w)] for w in found] + [list(STRIP), list(split_names)]
    key = hashlib.sha256(json.dumps(rules).encode()).hexdigest()
    out = wheels / "packed"
    small, split = out / SMALL_ARCHIVE, out / SPLIT_ARCHIVE
    if (out / "key").exists() and (out / "key").read_text() == key and split.exists():
        return small, split
    out.mkdir(parents=True, exist_ok=True)
    unpacked = scratch / "site"
    unpack_wheels(found, unpacked)
    small_names, big = _names(unpacked, split_names)
    _tar_xz(unpacked, small_names, small)
    _tar_xz(unpacked, big, split)
    (out / "key").write_text(key)
    return small, split


def download(wheels: Path) -> list[Path]:
    """The pinned wheels in `wheels` (downloaded where missing)."""
    wheels.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "pip", "download", "--no-deps", *PLATFORM, "-d", str(wheels)]
    subprocess.run([*cmd, *PINS], check=True)
    names = {p.split("==")[0].replace("-", "_").lower() for p in PINS}
    found = [w for w in sorted(wheels.glob("*.whl")) if w.name.split("-")[0].lower() in names]
    if len(found) != len(PINS):
        raise SystemExit(f"gpu_carry: {len(found)} wheels in {wheels} for {len(PINS)} pins")
    return found


def unpack_wheels(wheels: list[Path], site: Path) -> None:
    """Each wheel unzipped into `site` (a wheel is its site-packages layout), less STRIP."""
    for w in wheels:
        with zipfile.ZipFile(w) as z:
            z.extractall(site)
    for rel in STRIP:
        shutil.rmtree(site / rel, ignore_errors=True)


def project_tarball(repo: Path, out: Path) -> None:
    """drc.tar.gz of the checkout's tracked and untracked-not-ignored files, under `repo`."""
    files = _listed(repo)
    with tarfile.open(out, "w:gz") as tar:
        for rel in files:
            if (repo / rel).is_file():
                tar.add(repo / rel, arcname=rel)


def labels_tarball(labels: Path, out: Path) -> None:
    """`out` (tar.gz) of the label cache `labels` (<digest>/<episode>.npz, config.json) under
    the folder name the calibrate stage reads (bench/gpu_all.py's LABELS)."""
    if not labels.is_dir() or not any(labels.glob("*/config.json")):
        raise SystemExit(f"gpu_carry: --labels {labels}: not a label cache (<digest>/config.json)")
    with tarfile.open(out, "w:gz") as tar:
        tar.add(labels, arcname="calib-reference")  # = bench/gpu_all.py LABELS


def ignore_in(tree: Path, carry: Path) -> None:
    """Make git in `tree` ignore the carry folder (its .git/info/exclude), so that it travels
    only where a call names it."""
    rel = carry.resolve().relative_to(tree.resolve()).as_posix()
    ignored = subprocess.run(["git", "-C", str(tree), "check-ignore", "-q", rel + "/"])
    if ignored.returncode != 0:
        exclude = subprocess.run(
            ["git", "-C", str(tree), "rev-parse", "--git-path", "info/exclude"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
        path = Path(exclude) if Path(exclude).is_absolute() else tree / exclude
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("a") as f:
            f.write(f"/{rel}/\n")


def checkout_bytes(tree: Path) -> int:
    """Bytes a call sends of the checkout `tree` besides what it carries."""
    return sum((tree / rel).stat().st_size for rel in _listed(tree) if (tree / rel).is_file())


def _listed(repo: Path) -> list[str]:
    out = subprocess.run(
        ["git", "-C", str(repo), "ls-files", "-co", "--exclude-standard", "-z"],
        check=True,
        capture_output=True,
    ).stdout
    return [p for p in out.decode().split("\0") if p]


def _names(site: Path, split_names: tuple[str, ...]) -> tuple[list[str], list[str]]:
    names = sorted(p.name for p in site.iterdir())
    big = [n for n in names if n == split_names[0] or n.startswith(split_names[1:])]
    return [n for n in names if n not in big], big


def _tar_xz(site: Path, names: list[str], out: Path) -> None:
    """tar | xz of `names` in `site` into `out`."""
    with out.open("wb") as f:
        tar = subprocess.Popen(["tar", "-C", str(site), "-cf", "-", *names], stdout=subprocess.PIPE)
        subprocess.run(["xz", "-9", "-T0", "-c"], stdin=tar.stdout, stdout=f, check=True)
        if tar.wait() != 0:
            raise SystemExit(f"gpu_carry: tar of {names} failed")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _size(p: Path) -> int:
    return p.stat().st_size


def _dir_bytes(d: Path) -> int:
    return sum(_size(p) for p in d.rglob("*") if p.is_file())


def merge(tarball: Path, results: Path, state: Path) -> dict[str, list[str]]:
    """The sections a device machine added or changed (its results/changed.json) into
    `results`; the tarball kept in `state` for the next call. A list (training.json's runs)
    becomes the device's list plus what was added here since the device's seed copy; any
    other value is the device's. Returns file → merged keys."""
    state.mkdir(parents=True, exist_ok=True)
    if tarball.resolve() != (state / "gpu-all.tar.gz").resolve():
        shutil.copy(tarball, state / "gpu-all.tar.gz")
    with tempfile.TemporaryDirectory() as tmp, tarfile.open(tarball, "r:gz") as tar:
        tar.extractall(tmp, filter="data")
        got = Path(tmp) / "results"
        changed = json.loads((got / "changed.json").read_text()) if got.exists() else {}
        for name, keys in changed.items():
            device = json.loads((got / name).read_text())
            seed_path = got / "seed" / name
            seed = json.loads(seed_path.read_text()) if seed_path.exists() else {}
            path = results / name
            local = json.loads(path.read_text()) if path.exists() else {}
            for k in keys:
                here, there = local.get(k), device[k]
                if isinstance(here, list) and isinstance(there, list):
                    was = seed.get(k) or []
                    local[k] = there + [x for x in here if x not in was and x not in there]
                else:
                    local[k] = there
            path.write_text(json.dumps(local, indent=1))
    return changed


def calls(rel: Path, folders: list[str]) -> list[str]:
    """The device calls that carry `folders` (a, b, …) in order, call 1 with the state."""
    out = []
    for k, f in enumerate(folders):
        carried = [f"{rel}/{f}", *([f"{rel}/state"] if k == 0 else [])]
        cmd = f"bash {rel}/{f}/gpu_all.sh {' '.join(carried)}"
        out.append(f"call {k + 1}: run(command={cmd!r}, carry={carried}, timeout_s=600)")
    later = f"bash {rel}/a/gpu_all.sh {rel}/a"
    out.append(f"later calls (warm machine): run(command={later!r}, carry=[], timeout_s=600)")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    pp = sub.add_parser("prepare", help="fill .carry/a and .carry/b")
    pp.add_argument("--carry", type=Path, help="default: the checkout's .carry")
    pp.add_argument("--wheels", type=Path, default=REPO / "runs" / "gpu-wheels")
    pp.add_argument("--tree", type=Path, default=REPO, help="the checkout the calls send")
    pp.add_argument(
        "--state-mib", type=float, help="room in call 1 (default: .carry/state's tarball, if any)"
    )
    pp.add_argument(
        "--labels",
        type=Path,
        help="a calibration label cache (calibrate.cache) for the calibrate_warp stage",
    )
    pm = sub.add_parser("merge", help="a returned gpu-all.tar.gz into bench/results")
    pm.add_argument("tarball", type=Path)
    pm.add_argument("--results", type=Path, default=REPO / "bench" / "results")
    pm.add_argument("--state", type=Path, default=REPO / ".carry" / "state")
    args = p.parse_args(argv)
    if args.cmd == "merge":
        print(json.dumps(merge(args.tarball, args.results, args.state), indent=1))
        return 0
    carry = args.carry or args.tree / ".carry"
    ignore_in(args.tree, carry)
    state = carry / "state" / "gpu-all.tar.gz"
    room = state.stat().st_size + 2**16 if state.exists() else 0
    if args.state_mib is not None:
        room = int(args.state_mib * 2**20)
    sizes = prepare(carry, args.wheels, args.tree, state_room=room, labels=args.labels)
    print(json.dumps({k: f"{v / 2**20:.1f} MiB" for k, v in sizes.items()}))
    folders = [k for k in sizes if k != "checkout"]
    for line in calls(carry.resolve().relative_to(args.tree.resolve()), folders):
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
