"""What every `drc` subcommand shares: the `--set` and `--no-verify` options, config loading
from flags, checks that an output can be written before any work is done, exit statuses."""

from __future__ import annotations

import argparse
import os
import re
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sims.config import MAX_TOML_DEPTH, ConfigError
from sims.diskio import json_depth

if TYPE_CHECKING:
    from drc.config import Config

REFUSED = 2
"""Exit status of a refusal: bad config, dataset, checkpoint or unwritable path."""
INTERRUPTED = 130
"""Exit status after Ctrl-C (128 + SIGINT)."""
BROKEN_PIPE = 141
"""Exit status when the reader of stdout went away, e.g. `drc inspect D | head` (128 + SIGPIPE)."""
FIELD_PART = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
"""One part of a dotted config field name."""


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


def comma_list(text: str) -> list[str]:
    """The names of a comma-separated list (`drake, mujoco` → ["drake", "mujoco"])."""
    return [name.strip() for name in text.split(",") if name.strip()]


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
        except RecursionError:
            out[key] = None
        if out[key] is None or json_depth(out[key]) > MAX_TOML_DEPTH:
            raise ConfigError(
                f"--set {key}=...: the value nests arrays or tables more than {MAX_TOML_DEPTH} "
                "deep; no drc config field nests more than 4"
            )
    return out


def add_override(
    parser: argparse.ArgumentParser,
    flag: str,
    field: str,
    note: str = "",
    help: str = "",
    **kwargs: Any,
) -> None:
    """A flag that sets config field `field` (dotted, e.g. --epochs → train.epochs) when
    given; `config_from_args` applies it. Help: `help`, else "override FIELD (NOTE)"."""
    action = parser.add_argument(
        flag, help=help or f"override {field}" + (f" ({note})" if note else ""), **kwargs
    )
    fields = {**(parser.get_default("config_fields") or {}), action.dest: field}
    parser.set_defaults(config_fields=fields)


def config_from_args(args: argparse.Namespace, extra: dict[str, Any] | None = None) -> Config:
    """The config of `args.config` (none: the defaults) with the flags of `add_override` that
    were given, then the --set pairs, then `extra` (dotted field → value)."""
    from drc.config import load_config

    overrides = overrides_from_args(args, getattr(args, "config_fields", {}))
    overrides.update(extra or {})
    return load_config(getattr(args, "config", None), overrides)
