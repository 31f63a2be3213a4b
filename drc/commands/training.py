"""`drc train` and `drc evaluate`. torch is imported only when a command runs."""

from __future__ import annotations

import argparse

from drc.options import INTERRUPTED, add_set_option, add_verify_option, config_from_args


def register(sub: argparse._SubParsersAction) -> None:
    """Add the `train` and `evaluate` subcommands to the drc parser."""
    p = sub.add_parser("train", help="train the model on a dataset (TensorBoard in <out>/tb)")
    p.add_argument("--config", help="TOML config file ([train] section; defaults otherwise)")
    p.add_argument("--dataset", help="override train.dataset")
    p.add_argument("--out", help="override train.out")
    p.add_argument("--epochs", type=int, help="override train.epochs")
    p.add_argument("--batch-size", type=int, help="override train.batch_size")
    p.add_argument("--lr", type=float, help="override train.lr")
    p.add_argument("--device", help="override train.device (auto | cpu | cuda[:k])")
    p.add_argument("--seed", type=int, help="override train.seed")
    p.add_argument("--resume", metavar="CHECKPOINT", help="continue from a checkpoint (last.pt)")
    p.add_argument("--overwrite", action="store_true", help="start afresh in a used train.out")
    add_verify_option(p)
    add_set_option(p)
    p.set_defaults(run=_train)

    p = sub.add_parser("evaluate", help="per-horizon errors of a checkpoint vs the baselines")
    p.add_argument("--config", help="TOML config file ([evaluate] section)")
    p.add_argument("--checkpoint", help="checkpoint (default: <train.out>/best.pt)")
    p.add_argument("--dataset", help="dataset (default: the one the checkpoint trained on)")
    p.add_argument("--out", help="report directory (default: <checkpoint dir>/eval)")
    p.add_argument(
        "--split",
        choices=("auto", "test", "val", "train", "all"),
        help="episodes to use (auto: test split of the training dataset, else all)",
    )
    p.add_argument("--horizon", type=int, help="steps to roll out (default: train.horizon)")
    p.add_argument("--device", help="cpu | cuda[:k]")
    add_verify_option(p)
    add_set_option(p)
    p.set_defaults(run=_evaluate)


def _train(args: argparse.Namespace) -> int:
    from learning.train import train

    cfg = config_from_args(
        args,
        {
            "dataset": "train.dataset",
            "out": "train.out",
            "epochs": "train.epochs",
            "batch_size": "train.batch_size",
            "lr": "train.lr",
            "device": "train.device",
            "seed": "train.seed",
        },
    )
    try:
        path = train(cfg, resume=args.resume, overwrite=args.overwrite, verify=not args.no_verify)
    except KeyboardInterrupt:
        return INTERRUPTED
    print(f"best checkpoint: {path}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from drc.options import check_dir_writable
    from learning.evaluate import evaluate, format_table, resolve_evaluate

    cfg = config_from_args(
        args,
        {
            "checkpoint": "evaluate.checkpoint",
            "dataset": "evaluate.dataset",
            "out": "evaluate.out",
            "split": "evaluate.split",
            "horizon": "evaluate.horizon",
            "device": "evaluate.device",
        },
    )
    ec = resolve_evaluate(cfg.evaluate, cfg.train.out)
    check_dir_writable(ec.out, "--out")
    result = evaluate(ec.checkpoint, ec, verify=not args.no_verify)
    print(format_table(result))
    return 0
