"""`drc cqp`: the CQP on a dataset's true labels (the env-force error floor)."""

from __future__ import annotations

import argparse

from drc.options import add_verify_option, check_writable


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("cqp", help="relaxed CQP on a dataset's true tool force and contacts")
    p.add_argument("dataset")
    p.add_argument("--rho", type=float, default=1e-3)
    p.add_argument("--json", help="also write the result to this JSON file")
    add_verify_option(p)
    p.set_defaults(run=_cqp)


def _cqp(args: argparse.Namespace) -> int:
    from contactqp.dataset import dataset_floor, format_floor
    from sims.jsonio import write_json

    if args.json:
        check_writable(args.json, "--json")
    result = dataset_floor(args.dataset, rho=args.rho, verify=not args.no_verify)
    print(format_floor(result))
    if args.json:
        write_json(args.json, result)
    return 0
