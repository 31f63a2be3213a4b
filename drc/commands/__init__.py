"""The `drc` subcommands, one module per group. Each module's `register(sub)` adds its
subcommands to the parser, each with `run` set to a function `(args) -> exit status`;
simulators, torch and solvers are imported only when a subcommand runs."""

MODULES = (
    "data",
    "cqp",
    "training",
    "agree",
    "calibrate",
    "track",
    "crossval",
    "viz",
    "quickstart",
)
"""Modules of `drc.commands`, in the order `drc --help` lists their subcommands."""
