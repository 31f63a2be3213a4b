"""Training batches grouped by episode, each distinct observation encoded once.

Neighbouring horizon-T windows of one episode share T of their T+1 observations, so a batch
of random windows would encode each observation about T+1 times. Here a batch is built from
*groups*: runs of at most `train.group_windows` consecutive windows of one episode (an
episode with more windows is cut into near-equal runs). A batch takes several groups (from
several episodes: a group holds at most half a batch), the encoder runs once over the
batch's distinct steps, and every window's rollout start l_0 and latent targets l*_1..l*_T
are gathered from those latents (`learning.losses.compute_losses`).

Which windows an epoch trains on (`WindowDraw`): the training windows form one endless
stream of *passes*; each pass is every window once, its groups in an order seeded by
(train.seed, pass). Epoch e takes stream positions [e·N, (e+1)·N), N = train.windows_per_epoch
(None: all W windows, so an epoch is a pass). With N < W consecutive epochs walk through a
pass, so every episode is trained on within ⌈W / N⌉ epochs; the draw is a function of
(seed, N, batch size, group size, the windows), so a resumed run continues it exactly.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch

from learning.data import OBSERVATION_KEYS, WindowSet, cqp_arrays

DRAW_SEED_TAG = 0x5EED
"""Mixed into the seed of each pass's group order (numpy SeedSequence [seed, tag, pass])."""
WINDOW_KEYS = ("action", "delta", "tool", "env")
"""Per-step arrays gathered per window (W, T+1, ...): actions and targets."""


def group_size(group_windows: int, batch_size: int) -> int:
    """Windows a group may hold: `train.group_windows`, at most half a batch (so every batch
    mixes several episodes)."""
    return max(1, min(group_windows, batch_size // 2))


def group_bounds(ws: WindowSet, group_windows: int) -> np.ndarray:
    """Row boundaries (G+1,) of the windows' groups: group g is rows bounds[g]:bounds[g+1]
    of `ws` (consecutive windows of one episode; `ws` keeps each episode's windows together,
    in order), at most `group_windows` long, an episode's run split into near-equal parts."""
    if group_windows < 1:
        raise ValueError(f"group_windows = {group_windows} must be ≥ 1")
    episode = ws.arrays["episode"][ws.starts]
    runs = np.concatenate([[0], np.flatnonzero(np.diff(episode)) + 1, [len(ws)]])
    bounds = [np.zeros(1, np.int64)]
    for lo, hi in itertools.pairwise(runs):  # one episode's windows: near-equal parts
        parts = math.ceil((hi - lo) / group_windows)
        bounds.append(lo + (np.arange(1, parts + 1) * (hi - lo)) // parts)
    return np.concatenate(bounds).astype(np.int64)


class WindowDraw:
    """The windows of each epoch, in training order, as rows of the training WindowSet
    (see the module docstring): `epoch_rows(e)` (N,) and `batch_rows(e_rows, b)`."""

    def __init__(
        self,
        bounds: np.ndarray,
        seed: int,
        batch_size: int,
        windows_per_epoch: int | None = None,
    ):
        self.bounds = np.asarray(bounds, np.int64)
        self.windows = int(self.bounds[-1])
        if self.windows < 1:
            raise ValueError("no windows to draw from")
        self.seed, self.batch_size = seed, batch_size
        self.per_epoch = min(windows_per_epoch or self.windows, self.windows)
        """Windows an epoch trains on: windows_per_epoch, at most one pass."""
        self._cached: tuple[int, np.ndarray] | None = None

    @property
    def batches(self) -> int:
        """Optimizer steps per epoch (the last batch may be smaller)."""
        return math.ceil(self.per_epoch / self.batch_size)

    def pass_order(self, p: int) -> np.ndarray:
        """Every window once (W,), its groups in the order seeded by (seed, pass p)."""
        if self._cached is None or self._cached[0] != p:
            rng = np.random.default_rng([self.seed, DRAW_SEED_TAG, p])
            perm = rng.permutation(len(self.bounds) - 1)
            lo, n = self.bounds[:-1][perm], np.diff(self.bounds)[perm]
            first = np.repeat(np.cumsum(n) - n, n)  # each output row's group start in the pass
            self._cached = (p, np.repeat(lo, n) + np.arange(self.windows) - first)
        return self._cached[1]

    def epoch_rows(self, epoch: int) -> np.ndarray:
        """Epoch `epoch`'s windows (per_epoch,): stream positions [e·N, (e+1)·N)."""
        start = epoch * self.per_epoch
        first, last = start // self.windows, (start + self.per_epoch - 1) // self.windows
        stream = np.concatenate([self.pass_order(p) for p in range(first, last + 1)])
        offset = start - first * self.windows
        return stream[offset : offset + self.per_epoch]

    def batch_rows(self, rows: np.ndarray, b: int) -> np.ndarray:
        """Batch b of an epoch's rows `rows`."""
        return rows[b * self.batch_size : (b + 1) * self.batch_size]


class DeviceWindows:
    """A WindowSet's model arrays (and with `cqp` the world arrays the env-force loss
    through the CQP reads, `learning.data.CQP_KEYS`) as tensors on a device; `batch(rows)`
    gathers windows, each distinct step's observation once."""

    def __init__(self, ws: WindowSet, device: torch.device, cqp: bool = False):
        self.ws = ws
        keys = (*OBSERVATION_KEYS, *WINDOW_KEYS)
        self.tensors = {k: torch.as_tensor(ws.arrays[k]).to(device) for k in keys}
        self.window_keys = WINDOW_KEYS
        if cqp:
            extra = cqp_arrays(ws)
            self.tensors.update({k: torch.as_tensor(v).to(device) for k, v in extra.items()})
            self.window_keys = (*WINDOW_KEYS, *extra)
        self.device = device

    def __len__(self) -> int:
        return len(self.ws)

    def batch(
        self, rows: np.ndarray, cloud_points: int = 0, gen: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """The windows `rows` (R,) as one grouped batch: observations of their U distinct
        steps — cloud (U, N', 3), vertices (U, V, 4), vertex_mask (U, V), globals (U, 4) —,
        index (R, T+1) into those U rows for each window's steps, and per-window action,
        delta (R, T+1, 3), tool (R, T+1, 4), env (R, T+1, V, 2). With cloud_points, N' is a
        random subset of the cloud's points (one subset for the batch, drawn from `gen`).
        With `cqp`, also the CQP_KEYS per window (R, T+1, ...). Index arithmetic runs on
        the host (small integer arrays), so no device sync."""
        steps = self.ws.window_steps(np.asarray(rows))
        distinct, index = np.unique(steps.reshape(-1), return_inverse=True)
        to_device = {"distinct": distinct, "steps": steps.reshape(-1), "index": index}
        idx = {k: torch.from_numpy(v).to(self.device) for k, v in to_device.items()}
        out = {k: self.tensors[k][idx["distinct"]] for k in OBSERVATION_KEYS}
        for k in self.window_keys:
            t = self.tensors[k][idx["steps"]]
            out[k] = t.reshape(*steps.shape, *t.shape[1:])
        out["index"] = idx["index"].reshape(steps.shape)
        n = out["cloud"].shape[-2]
        if cloud_points and cloud_points < n:
            pick = torch.randperm(n, generator=gen)[:cloud_points].to(self.device)
            out["cloud"] = out["cloud"][:, pick]
        return out
