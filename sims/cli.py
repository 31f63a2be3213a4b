"""`drc generate` and `drc inspect`."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

INTERRUPTED = 130
"""Exit status of a command stopped by Ctrl-C (128 + SIGINT)."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="simulate scripted episodes into a dataset")
    p.add_argument("--config", required=True, help="TOML config file")
    p.add_argument("--backend", help="override sim.backend (mujoco | drake | warp)")
    p.add_argument("--episodes", type=int, help="override generate.episodes")
    p.add_argument("--workers", type=int, help="override generate.workers")
    p.add_argument("--out", help="override generate.out (dataset directory)")
    p.add_argument("--device", help="override sim.device (cpu | cuda[:k])")
    p.add_argument(
        "--truncate",
        action="store_true",
        help="allow fewer --episodes than the directory holds: drop the episodes beyond",
    )
    add_set_option(p)
    p.set_defaults(run=_generate)

    p = sub.add_parser("inspect", help="summarize a dataset")
    p.add_argument("dataset")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    add_verify_option(p)
    p.set_defaults(run=_inspect)


def add_verify_option(parser: argparse.ArgumentParser) -> None:
    """The `--no-verify` option of every command that reads a dataset."""
    parser.add_argument(
        "--no-verify",
        action="store_true",
        help="read the dataset as it is: skip the writer-lock, shard-set, checksum and "
        "finite-label checks",
    )


def add_set_option(parser: argparse.ArgumentParser) -> None:
    """The `--set FIELD=VALUE` option every config-driven command takes."""
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override any config field, value in TOML syntax (repeatable)",
    )


def check_writable(path: str | Path, flag: str) -> None:
    """Refuse an output file that cannot be written before any work is done (OSError names
    the path; `flag` is the option that named it)."""
    path = Path(path)
    parent = path.parent
    if path.is_dir():
        raise IsADirectoryError(21, f"{flag} names a directory, not a file", str(path))
    if not parent.is_dir():
        raise NotADirectoryError(20, f"{flag}: {parent} is not an existing directory", str(path))
    if not os.access(parent, os.W_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise PermissionError(13, f"{flag}: no permission to write it", str(path))


def check_dir_writable(path: str | Path, flag: str) -> None:
    """Refuse an output directory that cannot be created or written, before any work is
    done: it must be a writable directory, or its nearest existing parent must be."""
    path = Path(path).absolute()
    probe = path
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise NotADirectoryError(20, f"{flag}: {probe} is not a directory", str(path))
    if not os.access(probe, os.W_OK | os.X_OK):
        raise PermissionError(13, f"{flag}: no permission to write in {probe}", str(path))


def overrides_from_args(args: argparse.Namespace, mapping: dict[str, str]) -> dict:
    """Dotted config overrides from CLI flags (`mapping`: attribute → dotted field) and
    from --set FIELD=VALUE pairs (VALUE parsed as TOML)."""
    import tomllib

    from sims.config import ConfigError

    out = {
        field: getattr(args, a)
        for a, field in mapping.items()
        if getattr(args, a, None) is not None
    }
    for item in getattr(args, "set", []) or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected FIELD=VALUE (e.g. --set train.epochs=3)")
        key, value = item.split("=", 1)
        key = key.strip()
        if not all(FIELD_PART.fullmatch(part) for part in key.split(".")):
            raise ConfigError(
                f"--set {item!r}: FIELD {key!r} is not a dotted config field name; expected "
                "FIELD=VALUE with FIELD like section.name (e.g. --set train.epochs=3)"
            )
        try:
            out[key] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key] = value
    return out


FIELD_PART = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
"""One part of a dotted config field name."""


def _generate(args: argparse.Namespace) -> int:
    from drc.config import load_config
    from sims.generate import GenerationInterrupted, generate
    from sims.inspect import format_inspection, inspect_dataset

    cfg = load_config(
        args.config,
        overrides_from_args(
            args,
            {
                "backend": "sim.backend",
                "episodes": "generate.episodes",
                "workers": "generate.workers",
                "out": "generate.out",
                "device": "sim.device",
            },
        ),
    )
    try:
        info = generate(cfg, truncate=args.truncate)
    except GenerationInterrupted as err:
        print(f"drc generate: {err}", file=sys.stderr)
        return INTERRUPTED
    print(format_inspection(inspect_dataset(cfg.generate.out, verify=False)))
    print(f"wrote {cfg.generate.out} ({info['counts']['steps']} steps)")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from sims.inspect import format_inspection, inspect_dataset

    summary = inspect_dataset(args.dataset, verify=not args.no_verify)
    print(json.dumps(summary, indent=1) if args.json else format_inspection(summary))
    return 0
