"""Shared fixtures: tiny generation configs and one cached backend per config."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from sims.config import GenerationConfig, load_generation_config

TINY = {
    "tool.cells": 2,  # 27 nodes / 48 tetrahedra: the coarsest tool that still bends
    "policy.max_steps": 4,
    "policy.settle_time": 0.1,
    "camera.points": 32,
    "camera.width": 48,
    "camera.height": 36,
}
"""Overrides that make an episode cheap on every backend (fields: see sims/config.py)."""


def variant(name: str) -> dict[str, Any]:
    """Config overrides of a backend variant name: "mujoco", or "mujoco:trilinear" (a backend
    and its `sim.mujoco.tool_dof`)."""
    backend, _, dof = name.partition(":")
    return {"sim.backend": backend, **({"sim.mujoco.tool_dof": dof} if dof else {})}


@pytest.fixture(scope="session")
def tiny_config() -> Callable[..., GenerationConfig]:
    """`tiny_config(backend="mujoco", overrides=None)` → a small GenerationConfig;
    `overrides` are dotted fields ({"policy.max_steps": 8}) applied over TINY."""

    def make(backend: str = "mujoco", overrides: dict[str, Any] | None = None) -> GenerationConfig:
        return load_generation_config(None, {**TINY, **variant(backend), **(overrides or {})})

    return make


@pytest.fixture(scope="session")
def backend_for() -> Iterator[Callable[[GenerationConfig], Any]]:
    """`backend_for(cfg)` → a backend built once per distinct config (some backends compile
    kernels or meshes when built); all are closed at the end of the session."""
    from sims.backends.base import make_backend

    cache: dict[str, Any] = {}

    def get(cfg: GenerationConfig):
        key = cfg.model_dump_json()
        if key not in cache:
            cache[key] = make_backend(cfg)
        return cache[key]

    yield get
    for backend in cache.values():
        backend.close()


# -- CI runs every backend -----------------------------------------------------------------
_SKIPPED: list[str] = []


def pytest_runtest_logreport(report) -> None:
    if report.skipped:
        _SKIPPED.append(f"{report.nodeid}: {report.longrepr}")


def pytest_collectreport(report) -> None:
    if report.skipped:
        _SKIPPED.append(f"{report.nodeid}: {report.longrepr}")


def pytest_sessionfinish(session, exitstatus) -> None:
    """Under CI (CI=true) every simulator and torch are installed, so a skipped test means a
    missing install step: fail the run instead of passing silently."""
    if os.environ.get("CI", "").lower() in ("1", "true", "yes") and _SKIPPED:
        print("\nCI installs every backend, but these tests were skipped:", file=sys.stderr)
        for line in _SKIPPED:
            print(f"  {line}", file=sys.stderr)
        session.exitstatus = pytest.ExitCode.TESTS_FAILED
