"""`drc cqp` on a real (tiny) MuJoCo dataset: the CQP on true labels nearly reproduces the
simulator's ground forces."""

import numpy as np
import pytest

from contactqp.dataset import dataset_floor, format_floor
from drc.cli import main
from sims.generate import generate

pytest.importorskip("mujoco", reason="the dataset is generated with the MuJoCo backend")

from tests.test_store import tiny_config

FLOOR_TOL_MEDIAN = 0.05  # N: a quasi-static step is reproduced closely
FLOOR_TOL = 0.3
"""N, mean: period-mean labels carry m·a of a sliding, jittering block, and in these 6-step
episodes many steps are the tool's first touch (up to ~0.9 N of impulse with the stiffer
trilinear flex)."""


def test_cqp_on_true_labels_is_close_to_the_simulator(tmp_path, capsys):
    cfg = tiny_config(tmp_path / "data", episodes=4)
    cfg = cfg.model_copy(
        update={
            "tool": cfg.tool.model_copy(update={"cells": 3}),
            "policy": cfg.policy.model_copy(update={"max_steps": 6}),
        }
    )
    generate(cfg, progress=False)
    r = dataset_floor(tmp_path / "data")
    o = r["overall"]
    assert o["steps"] > 0 and o["infeasible_fraction"] == 0.0
    assert np.isfinite(o["vertex_error_mean"]) and o["vertex_error_mean"] < FLOOR_TOL
    assert o["vertex_error_median"] < FLOOR_TOL_MEDIAN
    assert {"push", "pivot"} <= set(r["by_group"])
    assert "| all |" in format_floor(r)
    assert main(["cqp", str(tmp_path / "data")]) == 0
    assert "env force error" in capsys.readouterr().out
