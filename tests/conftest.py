"""Shared fixtures: tiny generation configs and one cached backend per config."""

from __future__ import annotations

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


@pytest.fixture(scope="session")
def tiny_config() -> Callable[..., GenerationConfig]:
    """`tiny_config(backend="mujoco", overrides=None)` → a small GenerationConfig;
    `overrides` are dotted fields ({"policy.max_steps": 8}) applied over TINY."""

    def make(backend: str = "mujoco", overrides: dict[str, Any] | None = None) -> GenerationConfig:
        return load_generation_config(None, {**TINY, "sim.backend": backend, **(overrides or {})})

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
