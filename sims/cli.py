"""`drc generate` and `drc inspect`."""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="simulate scripted episodes into a dataset")
    p.add_argument("--config", required=True, help="TOML config file")
    p.add_argument("--backend", help="override sim.backend (mujoco | drake | warp)")
    p.add_argument("--episodes", type=int, help="override generate.episodes")
    p.add_argument("--workers", type=int, help="override generate.workers")
    p.add_argument("--out", help="override generate.out (dataset directory)")
    p.add_argument("--device", help="override sim.device (cpu | cuda[:k])")
    add_set_option(p)
    p.set_defaults(run=_generate)

    p = sub.add_parser("inspect", help="summarize a dataset")
    p.add_argument("dataset")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument("--no-verify", action="store_true", help="skip checksum verification")
    p.set_defaults(run=_inspect)


def add_set_option(parser: argparse.ArgumentParser) -> None:
    """The `--set FIELD=VALUE` option every config-driven command takes."""
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override any config field, value in TOML syntax (repeatable)",
    )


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
            raise ConfigError(f"--set {item!r}: expected FIELD=VALUE")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            out[key.strip()] = value
    return out


def _generate(args: argparse.Namespace) -> int:
    from drc.config import load_config
    from sims.generate import generate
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
    info = generate(cfg)
    print(format_inspection(inspect_dataset(cfg.generate.out, verify=False)))
    print(f"wrote {cfg.generate.out} ({info['counts']['steps']} steps)")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from sims.inspect import format_inspection, inspect_dataset

    summary = inspect_dataset(args.dataset, verify=not args.no_verify)
    print(json.dumps(summary, indent=1) if args.json else format_inspection(summary))
    return 0
