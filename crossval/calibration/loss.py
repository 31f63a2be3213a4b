"""The calibration loss: how far a candidate's episodes are from the reference's, as one
number (the search's objective) and as the agreement summary a report shows."""

from __future__ import annotations

from typing import Any

import numpy as np

from crossval.agreement import episode_differences, summarize

Steps = dict[str, np.ndarray]
"""One episode's step arrays (schema fields), or None where the backend rejected it."""

LOSS_TERMS: dict[str, tuple[float, float]] = {
    "position_mm": (1.0, 1.0),
    "rotation_deg": (1.0, 0.5),
    "tool_force_n": (1.0, 0.1),
    "env_force_n": (1.0, 0.1),
    "tool_point_mm": (0.5, 2.0),
}
"""Metric → (weight, scale): the loss adds weight · mean / scale over the pooled per-step
differences (`crossval.agreement.episode_differences`; tool point over the steps where both
backends' tool touches the block)."""
REJECTION_PENALTY = 20.0
"""Added to the loss times the fraction of episodes the candidate rejects (the reference kept
them): a candidate that blows up scores worse than any that runs."""
LENGTH_PENALTY = 2.0
"""Added times the mean |T_candidate − T_reference| / T_reference: an episode that ends
early (tool contact lost) is compared on fewer steps, which must not pay."""


def episode_terms(ref: Steps, cand: Steps) -> dict[str, Any]:
    """`episode_differences(ref, cand)` plus `tool_point_mm` (per step where both touch)."""
    d = episode_differences(ref, cand)
    n = d["common_steps"]
    both = ref["tool_in_contact"][:n] & cand["tool_in_contact"][:n]
    d["tool_point_mm"] = 1e3 * np.linalg.norm(
        ref["tool_point"][:n][both] - cand["tool_point"][:n][both], axis=-1
    )
    return d


def loss(ref: dict[int, Steps | None], cand: dict[int, Steps | None]) -> tuple[float, dict]:
    """Loss of a candidate's episodes against the reference's (None: rejected), with its
    terms: Σ weight · mean / scale over LOSS_TERMS, plus REJECTION_PENALTY × the rejected
    fraction and LENGTH_PENALTY × the mean relative length difference. Episodes the
    reference rejected do not count."""
    kept = [i for i in ref if ref[i] is not None]
    if not kept:
        raise ValueError("the reference rejected every episode of the set")
    diffs = [episode_terms(ref[i], cand[i]) for i in kept if cand.get(i) is not None]
    rejected = sum(1 for i in kept if cand.get(i) is None) / len(kept)
    terms: dict[str, float] = {}
    total = REJECTION_PENALTY * rejected
    for key, (weight, scale) in LOSS_TERMS.items():
        pooled = np.concatenate([d[key] for d in diffs]) if diffs else np.zeros(0)
        mean = float(pooled.mean()) if len(pooled) else 0.0
        terms[key] = mean
        total += weight * mean / scale
    length = (
        float(np.mean([abs(d["steps_b"] - d["steps_a"]) / d["steps_a"] for d in diffs]))
        if diffs
        else 0.0
    )
    total += LENGTH_PENALTY * length
    terms.update(rejected_fraction=rejected, length_difference=length)
    return float(total), terms


def agreement(
    ref: dict[int, Steps | None], cand: dict[int, Steps | None], kinds: dict[int, str]
) -> dict[str, Any]:
    """`crossval.agreement.summarize` of the episodes both kept, with the loss, the tool
    point's mean difference, the rejected episodes and the same per primitive (`kinds`:
    episode → "primitive/shape")."""
    both = [i for i in ref if ref[i] is not None and cand.get(i) is not None]
    diffs = {i: episode_terms(ref[i], cand[i]) for i in both}
    s = summarize(list(diffs.values()))
    value, terms = loss(ref, cand)
    s["tool_point_mm"] = {"mean": terms["tool_point_mm"]}
    s["loss"] = value
    s["rejected"] = sorted(i for i in ref if ref[i] is not None and cand.get(i) is None)
    by: dict[str, Any] = {}
    for primitive in sorted({k.split("/")[0] for k in kinds.values()}):
        group = [diffs[i] for i in both if kinds[i].split("/")[0] == primitive]
        by[primitive] = summarize(group)
    s["by_primitive"] = by
    return s
