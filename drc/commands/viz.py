"""`drc render` and `drc export`: `add_render_commands(subparsers)` and
`add_export_commands(subparsers)` add them to an argparse parser (`register` adds both).
Nothing heavy is imported until a command runs. A command returns its exit status and
raises ValueError (VizError, ExportError, ConfigError), DatasetError, ImportError (a missing
extra, named) or OSError for a refusal, which the `drc` entry point prints as one
`drc CMD: error: ...` line with exit status 2."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from drc.options import add_set_option, add_verify_option, overrides_from_args


def register(sub: argparse._SubParsersAction) -> None:
    """Add `render` and `export` to the `drc` subcommands."""
    add_render_commands(sub)
    add_export_commands(sub)


def add_render_commands(sub: argparse._SubParsersAction) -> None:
    """Add the `render` subcommand."""
    p = sub.add_parser(
        "render",
        help="animate an episode in the x–z plane (MP4, GIF, PNG) or as a Rerun recording",
        description="Animate a stored episode (DATASET --episode I) or a freshly simulated "
        "one (--backend B or --backends A,B side by side, --seed S): block, table, gripper, "
        "camera cloud, contacts, the tool force and every ground force; with --checkpoint, "
        "the model's one-step predictions and the CQP's ground forces beside the labels.",
    )
    p.add_argument("dataset", nargs="?", help="dataset directory (omit to simulate, --backend)")
    p.add_argument(
        "--episode", type=int, default=0, help="episode number, as `drc inspect` lists them (0)"
    )
    p.add_argument(
        "--out",
        help="video or still: .mp4, .gif or .png (default episode-<I>.mp4 unless --rerun)",
    )
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a Rerun recording")
    p.add_argument("--checkpoint", help="draw this model's predictions beside the labels")
    p.add_argument("--backend", help="simulate the episode on this backend (mujoco | drake | warp)")
    p.add_argument(
        "--backends", help="comma-separated backends, one panel each (e.g. drake,mujoco)"
    )
    p.add_argument("--seed", type=int, help="override seed (simulated episodes)")
    p.add_argument(
        "--config", help="TOML file: its generation sections (simulated episodes) and [render]"
    )
    p.add_argument("--step", type=int, help="the step a .png still shows (default: the middle)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    add_verify_option(p)
    add_set_option(p)
    p.set_defaults(run=run_render)


def add_export_commands(sub: argparse._SubParsersAction) -> None:
    """Add the `export` subcommand."""
    p = sub.add_parser(
        "export",
        help="write a dataset in another tool's format (LeRobot v3)",
        description="Write a drc dataset as a LeRobot v3 dataset (parquet + meta/info.json, "
        "stats, tasks, episodes) that `LeRobotDataset(repo_id, root=OUT)` loads.",
    )
    p.add_argument("dataset", help="dataset directory")
    p.add_argument("--format", default="lerobot", help="output format (lerobot)")
    p.add_argument("--out", required=True, help="output directory (must be new or empty)")
    p.add_argument(
        "--cloud-points",
        type=int,
        help="pad each cloud to N points, a mask marking the real ones (default: the dataset's)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an earlier export in --out")
    add_verify_option(p)
    p.set_defaults(run=run_export)


def _backends(args: argparse.Namespace) -> list[str]:
    from viz.episode import VizError

    if args.backend and args.backends:
        raise VizError("give --backend or --backends, not both")
    names = [args.backend] if args.backend else []
    if args.backends:
        names = [b.strip() for b in args.backends.split(",")]
        if not all(names):
            raise VizError(f"--backends {args.backends!r}: expected names like drake,mujoco")
    return names


def run_render(args: argparse.Namespace) -> int:
    """`drc render`: see `add_render_commands`."""
    from sims.config import read_toml
    from viz.config import render_config
    from viz.episode import VizError
    from viz.render import check_output
    from viz.rerun_log import check_rrd_output

    overrides = overrides_from_args(args, {})
    data = read_toml(args.config) if args.config else {}
    cfg = render_config(data, overrides)
    gen_overrides = {k: v for k, v in overrides.items() if not k.startswith("render.")}
    backends = _backends(args)
    if args.dataset and backends:
        raise VizError("give a DATASET or --backend/--backends (to simulate), not both")
    if not args.dataset and not backends:
        raise VizError("name a DATASET, or --backend B (--backends A,B) to simulate an episode")
    if args.dataset and (args.seed is not None or gen_overrides):
        what = "--seed" if args.seed is not None else f"--set {next(iter(gen_overrides))}"
        raise VizError(
            f"{what} applies to simulated episodes (--backend); a dataset's episodes are "
            "as they were generated"
        )
    if args.episode < 0:
        raise VizError(f"--episode {args.episode}: episode numbers start at 0")
    for flag, value in (("--out", args.out), ("--rerun", args.rerun)):
        if value is not None and not value.strip():
            raise VizError(f"{flag} names no file (an empty path); give a file name")
    out = args.out or (None if args.rerun else f"episode-{args.episode}.mp4")
    if out:
        check_output(out, args.overwrite)
        if args.step is not None and Path(out).suffix.lower() != ".png":
            raise VizError("--step chooses the step of a .png still; --out is not one")
    if args.rerun:
        check_rrd_output(args.rerun, args.overwrite)
        if out and Path(out).resolve() == Path(args.rerun).resolve():
            raise VizError("--out and --rerun name the same file")
    device = _model_device(cfg.device) if args.checkpoint else "cpu"
    model = _load_model(args.checkpoint, device) if args.checkpoint else None
    views = _views(args, backends, gen_overrides)
    if model is not None:
        from viz.predict import predict_episode

        for v in views:
            v.prediction = predict_episode(
                *model, v.metadata, v.steps, cfg.rho, cfg.contact_height, device
            )
    if out:
        from viz.render import render

        r = render(views, out, cfg, step=args.step)
        print(
            f"wrote {r['path']} ({r['frames']} frames, {r['fps']:g} fps, {r['size'][0]}×"
            f"{r['size'][1]} px)"
        )
    if args.rerun:
        from viz.rerun_log import write_rerun

        r = write_rerun(views, args.rerun, cfg)
        print(f"wrote {r['path']} ({r['steps']} steps; open it with `rerun {r['path']}`)")
    return 0


def _model_device(name: str) -> str:
    """`render.device` (auto | cpu | cuda[:k]) as the torch device the overlay's model uses."""
    from learning.config import resolve_device
    from viz.episode import VizError

    try:
        return str(resolve_device(name))
    except ImportError as err:
        raise ImportError(f"--checkpoint needs torch: pip install 'drc[learning]' ({err})") from err
    except ValueError as err:
        raise VizError(f"render.device: {err}") from err


def _load_model(checkpoint: str, device: str) -> tuple[Any, Any, dict[str, Any]]:
    from viz.predict import load_model

    return load_model(checkpoint, device)


def _views(args: argparse.Namespace, backends: list[str], overrides: dict[str, Any]) -> list:
    from viz.episode import load_episode, simulate_episode

    if args.dataset:
        return [load_episode(args.dataset, args.episode, verify=not args.no_verify)]
    from sims.config import load_generation_config

    extra = {} if args.seed is None else {"seed": args.seed}
    cfgs = [
        load_generation_config(args.config, {**overrides, **extra, "sim.backend": b})
        for b in backends
    ]  # every config is checked before the first simulation
    return [simulate_episode(c, args.episode) for c in cfgs]


def run_export(args: argparse.Namespace) -> int:
    """`drc export`: see `add_export_commands`."""
    from sims.export import FORMATS, ExportError, export_lerobot

    if args.format not in FORMATS:
        raise ExportError(f"--format {args.format!r} is not known; allowed: {', '.join(FORMATS)}")
    info = export_lerobot(
        args.dataset,
        args.out,
        cloud_points=args.cloud_points,
        overwrite=args.overwrite,
        verify=not args.no_verify,
    )
    print(
        f"wrote {args.out}: LeRobot {info['codebase_version']}, {info['total_episodes']} "
        f"episodes, {info['total_frames']} frames at {info['fps']} fps"
    )
    return 0
