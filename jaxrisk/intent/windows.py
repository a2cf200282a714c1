"""Training and evaluation windows cut from labelled demonstrations or tracks.

A window is a triple (observed window o_{e-w+1..e} of w positions, true maneuver label, true
future x_{e+1..e+h}), one per newest index e = w-1, w-1+stride, ... of each demonstration.
Where the demonstration ends before e + h the future is padded and masked.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np


class Windows(NamedTuple):
    """N (observed window, label, future) triples cut from demonstrations.

    Fields:
      obs:         (N, w, 2) float32, observed positions, newest last (the demos' frame).
      label:       (N,) int32, true maneuver index.
      future:      (N, h, 2) float32, true positions 1..h steps after the newest observed
                   one; past the demonstration's end, its last point (masked).
      future_mask: (N, h) bool, True where ``future`` is a real observation.
      demo:        (N,) int32, index of the source demonstration.
      end:         (N,) int32, index in it of the newest observed point.
    """

    obs: np.ndarray
    label: np.ndarray
    future: np.ndarray
    future_mask: np.ndarray
    demo: np.ndarray
    end: np.ndarray

    @property
    def window(self) -> int:
        return self.obs.shape[1]

    @property
    def horizon(self) -> int:
        return self.future.shape[1]

    def take(self, idx) -> "Windows":
        idx = np.asarray(idx)
        return Windows(*(np.asarray(x)[idx] for x in self))


def make_windows(demos, window: int, horizon: int, stride: int = 1) -> Windows:
    """Cut every (window, label, future) triple of ``demos`` (module docstring); host-side.

    demos: an object with ``positions`` (N, T, 2), ``lengths`` (N,), ``maneuver`` (N,) (a
    ``Demonstrations``). Newest indices e run over w-1, w-1+stride, ... < length; demos
    shorter than w give none. Raises ValueError for unlabelled (-1) demonstrations, NaN/inf
    positions, or when no window fits.
    """
    if window < 2 or horizon < 1 or stride < 1:
        raise ValueError(f"need window >= 2, horizon >= 1, stride >= 1; got {window}, "
                         f"{horizon}, {stride}")
    pos = np.asarray(demos.positions, np.float32)
    lengths = np.asarray(demos.lengths, np.int64)
    label = np.asarray(demos.maneuver, np.int64)
    if np.any(label < 0):
        raise ValueError(f"demonstration {int(np.flatnonzero(label < 0)[0])} is unlabelled; "
                         "refinement needs the true maneuver of every window")
    t_max = pos.shape[1]
    inside = np.arange(t_max)[None, :] < lengths[:, None]
    bad = np.flatnonzero(~np.all(np.isfinite(pos) | ~inside[..., None], axis=(1, 2)))
    if bad.size:
        raise ValueError(f"demonstration {int(bad[0])} has NaN/inf positions within its length")
    ends = np.arange(window - 1, t_max, stride)
    demo, which = np.nonzero(ends[None, :] < lengths[:, None])
    if demo.size == 0:
        raise ValueError(f"no demonstration has the {window} points a window needs")
    end = ends[which]
    obs = pos[demo[:, None], end[:, None] - window + 1 + np.arange(window)[None, :]]
    t_future = end[:, None] + 1 + np.arange(horizon)[None, :]
    mask = t_future < lengths[demo][:, None]
    future = pos[demo[:, None], np.minimum(t_future, lengths[demo][:, None] - 1)]
    return Windows(obs=obs, label=label[demo].astype(np.int32), future=future,
                   future_mask=mask, demo=demo.astype(np.int32), end=end.astype(np.int32))


def split_groups(groups, val_fraction: float, seed: int):
    """Split items by group into (train_idx, val_idx): every group lands wholly on one side.

    groups (N,) hashable-by-value ints; about ``val_fraction`` of the groups (at least one,
    and at least one left for training) go to validation, chosen by
    ``jax.random.permutation(PRNGKey(seed))``.
    """
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction!r}")
    groups = np.asarray(groups)
    unique, inverse = np.unique(groups, return_inverse=True)
    if unique.size < 2:
        raise ValueError("a train/validation split needs at least two groups")
    n_val = int(np.clip(round(val_fraction * unique.size), 1, unique.size - 1))
    order = np.asarray(jax.random.permutation(jax.random.PRNGKey(seed), unique.size))
    is_val = np.zeros(unique.size, bool)
    is_val[order[:n_val]] = True
    return np.flatnonzero(~is_val[inverse]), np.flatnonzero(is_val[inverse])


