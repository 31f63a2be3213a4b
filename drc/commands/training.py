"""`drc train` and `drc evaluate`. torch is imported only when a command runs."""

from __future__ import annotations

import argparse

from drc.options import add_override, add_set_option, add_verify_option, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `train` and `evaluate` subcommands to the drc parser."""
    p = sub.add_parser("train", help="train the model on a dataset (TensorBoard in <out>/tb)")
    p.add_argument("--config", help="TOML config file ([train] section; defaults otherwise)")
    add_override(p, "--dataset", "train.dataset")
    add_override(p, "--out", "train.out")
    add_override(p, "--epochs", "train.epochs", type=int)
    add_override(p, "--batch-size", "train.batch_size", type=int)
    add_override(p, "--lr", "train.lr", type=float)
    add_override(p, "--device", "train.device", "auto | cpu | cuda[:k]")
    add_override(p, "--seed", "train.seed", type=int)
    p.add_argument("--resume", metavar="CHECKPOINT", help="continue from a checkpoint (last.pt)")
    add_override(
        p,
        "--init-from",
        "train.init_from",
        help="start from a checkpoint's weights and normalizer, with a fresh optimizer "
        "(fine-tuning; train.init_from)",
    )
    p.add_argument("--overwrite", action="store_true", help="start afresh in a used train.out")
    add_verify_option(p)
    add_set_option(p)
    p.set_defaults(run=_train)

    p = sub.add_parser("evaluate", help="per-horizon errors of a checkpoint vs the baselines")
    p.add_argument("--config", help="TOML config file ([evaluate] section)")
    add_override(
        p, "--checkpoint", "evaluate.checkpoint", help="checkpoint (default: <train.out>/best.pt)"
    )
    add_override(
        p,
        "--dataset",
        "evaluate.dataset",
        help="dataset (default: the one the checkpoint trained on)",
    )
    add_override(
        p, "--out", "evaluate.out", help="report directory (default: <checkpoint dir>/eval)"
    )
    add_override(
        p,
        "--split",
        "evaluate.split",
        help="episodes to use (auto: test split of the training dataset, else all)",
        choices=("auto", "test", "val", "train", "all"),
    )
    add_override(
        p,
        "--horizon",
        "evaluate.horizon",
        help="steps to roll out (default: train.horizon)",
        type=int,
    )
    add_override(p, "--device", "evaluate.device", help="cpu | cuda[:k]")
    add_verify_option(p)
    add_set_option(p)
    p.set_defaults(run=_evaluate)


def _train(args: argparse.Namespace) -> int:
    from learning.train import train

    cfg = config_from_args(args)
    try:  # Ctrl-C, SIGTERM: in the loop train says where to resume from, `drc.cli.main` the rest
        path = train(cfg, resume=args.resume, overwrite=args.overwrite, verify=not args.no_verify)
    except OSError as err:
        if err.filename:
            raise
        from sims.diskio import write_failed

        # unnamed: TensorBoard's event writer (every other file names itself)
        raise write_failed(f"{cfg.train.out}/tb", None, err) from None
    print(f"best checkpoint: {path}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from drc.options import check_dir_writable
    from learning.evaluate import evaluate, format_table, resolve_evaluate

    cfg = config_from_args(args)
    ec = resolve_evaluate(cfg.evaluate, cfg.train.out)
    check_dir_writable(ec.out, "--out")
    result = evaluate(ec.checkpoint, ec, verify=not args.no_verify)
    print(format_table(result))
    return 0
