"""Training and evaluation windows cut from labelled demonstrations or tracks.

A window is a triple (observed window o_{e-w+1..e} of w positions, true maneuver label, true
future x_{e+1..e+h}), one per newest index e = w-1, w-1+stride, ... of each demonstration.
Where the demonstration ends before e + h the future is padded and masked.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np
from flax import struct


@struct.dataclass
class Windows:
    """N (observed window, label, future) triples cut from demonstrations.

    Fields:
      obs:         (N, w, 2) float32, observed positions, newest last (the demos' frame).
      label:       (N,) int32, true maneuver index.
      future:      (N, h, 2) float32, true positions 1..h steps after the newest observed
                   one; past the demonstration's end, its last point (masked).
      future_mask: (N, h) bool, True where ``future`` is a real observation.
      demo:        (N,) int32, index of the source demonstration.
      end:         (N,) int32, index in it of the newest observed point.
      traffic:     the other vehicles at each window's newest point, a
                   :class:`jaxrisk.intent.longitudinal.Traffic` with (N, K) fields (read by the
                   ``traffic`` along-road model), or None: not recorded.
    """

    obs: np.ndarray
    label: np.ndarray
    future: np.ndarray
    future_mask: np.ndarray
    demo: np.ndarray
    end: np.ndarray
    traffic: object = None

    @property
    def window(self) -> int:
        return self.obs.shape[1]

    @property
    def horizon(self) -> int:
        return self.future.shape[1]

    def take(self, idx) -> "Windows":
        idx = np.asarray(idx)
        return jax.tree.map(lambda x: np.asarray(x)[idx], self)

    def of_demos(self, demos) -> "Windows":
        """The windows cut from the demonstrations ``demos`` (indices, as ``demo``)."""
        return self.take(np.flatnonzero(np.isin(self.demo, demos)))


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




class TrackSplit(NamedTuple):
    """A train/test split of tracks (``--split``): by track, stratified by label, seeded.

    Either ``test_fraction`` in (0, 1) (about that share of each label's tracks is test), or
    ``fold`` of ``folds`` (1-based; each label's tracks are dealt round-robin into ``folds``
    folds and fold ``fold`` is test, so the folds 1..folds cover every track once).
    """

    test_fraction: float | None = None
    fold: int | None = None
    folds: int | None = None
    seed: int = 0

    @classmethod
    def parse(cls, text: str, seed: int = 0) -> "TrackSplit":
        """``"0.3"`` (test fraction) or ``"2/5"`` (fold 2 of 5); ValueError otherwise."""
        text = text.strip()
        if "/" in text:
            a, _, b = text.partition("/")
            try:
                fold, folds = int(a), int(b)
            except ValueError:
                fold = folds = 0
            if not (folds >= 2 and 1 <= fold <= folds):
                raise ValueError(f"split {text!r}: expected FOLD/FOLDS with 1 <= FOLD <= FOLDS "
                                 "and FOLDS >= 2, e.g. 2/5")
            return cls(fold=fold, folds=folds, seed=seed)
        try:
            frac = float(text)
        except ValueError:
            frac = float("nan")
        if not 0.0 < frac < 1.0:
            raise ValueError(f"split {text!r}: expected a test fraction in (0, 1), e.g. 0.3, "
                             "or FOLD/FOLDS, e.g. 2/5")
        return cls(test_fraction=frac, seed=seed)

    def describe(self) -> str:
        part = (f"test fraction {self.test_fraction:g}" if self.test_fraction is not None
                else f"fold {self.fold}/{self.folds}")
        return f"{part}, stratified by label, by track, seed {self.seed}"

    def as_dict(self) -> dict:
        return {"test_fraction": self.test_fraction, "fold": self.fold, "folds": self.folds,
                "seed": self.seed, "rule": self.describe()}


def split_tracks(track_ids, labels, split: TrackSplit):
    """(train_idx, test_idx) into N tracks for ``split`` (:class:`TrackSplit`).

    Deterministic in (track ids, labels, split): tracks are ordered by id within each label
    (unlabelled tracks, -1, form their own stratum) before the seeded permutation, so the
    order of the file does not matter and ``fit --split`` and ``evaluate --split`` with the
    same file and split see complementary parts. Raises ValueError when a side is empty.
    """
    ids = np.asarray(track_ids, np.int64)
    labels = np.asarray(labels, np.int64)
    is_test = np.zeros(len(ids), bool)
    for stratum in np.unique(labels):
        rows = np.flatnonzero(labels == stratum)
        rows = rows[np.argsort(ids[rows], kind="stable")]
        rng = np.random.default_rng([split.seed, int(stratum) + 1])
        rows = rows[rng.permutation(len(rows))]
        if split.test_fraction is not None:
            is_test[rows[: int(round(split.test_fraction * len(rows)))]] = True
        else:
            is_test[rows[np.arange(len(rows)) % split.folds == split.fold - 1]] = True
    train, test = np.flatnonzero(~is_test), np.flatnonzero(is_test)
    if train.size == 0 or test.size == 0:
        raise ValueError(f"split ({split.describe()}) of {len(ids)} track(s) leaves "
                         f"{train.size} for training and {test.size} for testing; both need one")
    return train, test
