"""Motion Model Generator (paper Alg. 1): probabilistic flow tubes learned from demonstrations.

For every maneuver M:

1. Frame. Each demonstration is expressed relative to its own start point (positions minus
   the first position; a translation only, no rotation). Tubes are therefore as
   direction-specific as the demonstrations: the recognizer shifts observation windows the
   same way, so it compares shapes of motion, not absolute places.
2. Alignment. One demonstration is the reference: ``"medoid"`` (default; the one with the
   smallest summed DTW distance to the others, ties to the lowest index), ``"first"`` or
   ``"longest"`` (ties to the lowest index). Every demonstration of M is warped onto the
   reference clock with DTW (:mod:`jaxrisk.intent.dtw`); a reference index paired with
   several points of a demonstration gets their average.
3. Gaussians. Per reference clock i, ``mu[M][i]`` is the mean and ``Sigma[M][i]`` the unbiased
   (N-1) covariance of the N aligned points, plus ``cov_floor * I``. The floor is needed:
   all demonstrations start at the origin, so ``Sigma[M][0]`` is singular, and lateral spread
   on a straight road can be numerically zero.
4. Clock. The tube length is the reference's length, so one tube clock is one control
   period. ``tube_length=L`` resamples every aligned demonstration linearly in time to L
   clocks before the statistics; a clock stays one control period, so this sets the
   maneuver's modelled duration to L control periods (e.g. the median demonstration length
   instead of the medoid's).
5. Displacements. For prediction from an observed position at clock a, the library also
   stores ``disp_cov[M][a, c]``, the covariance across aligned demonstrations of the
   displacement x_c - x_a (plus the same floor); its mean is exactly mu[c] - mu[a].

Cruise frame (optional, ``cruise_axis``; the lane-change default). Drivers cruise at
different speeds, so in the start frame the longitudinal spread of a tube grows with time
(metres after a few seconds) and swamps the lateral shape that tells maneuvers apart. With a
cruise axis u (unit vector; the road direction), every demonstration is expressed as its
deviation from cruising at its initial speed v0 = u . (x_1 - x_0) / dt:
x'_t = x_t - x_0 - u v0 t dt. Observation windows get the same treatment with the window's
own mean speed (:func:`cruise_frame`), and predictions add u v t dt back
(:mod:`jaxrisk.intent.predict`). This assumes agents cruise at a roughly constant speed
along u, which holds on a straight road; the left turn keeps the start frame (its agents
brake to a stop, so their speed is the very thing the tubes must model).

Maneuvers of different lengths are padded to a common L_max by repeating their last valid
entry, with ``mask`` and ``length`` saying which clocks are real.

Medoid cost. The exact medoid needs all N^2 DTW distances of a maneuver's demonstrations.
Above ``medoid_sample`` demonstrations (default 512) the reference is the medoid of a
seeded random subset of that size (``medoid_seed``), so the fit is linear in N: the
alignments and statistics still use every demonstration. At or below it the medoid is exact.

Covariances are symmetrised, (C + C^T) / 2, before they are stored: float32 sums of the
two off-diagonal entries of one matrix are computed in different orders and differ by a
few ulps, which a saved library must not carry (:func:`validate_library` compares with a
tolerance relative to each matrix's scale).

Library metadata (static fields, saved with the arrays): ``travel_axis``, the unit
direction in which the fitting demonstrations travel (their mean initial velocity) in the
library's coordinates, compared with a scenario's layout before the library is used;
``frame``, how those coordinates were obtained (``"road"``: x along the road in the
direction of travel, y to its left; ``"scenario"``: a scenario's world frame; ``""``:
unknown); ``temperature`` and ``switch_prob``, the likelihood temperature and switch
probability of a refinement (1 and None for a fitted library: the config's switch
probability applies); ``source``, a free-text description of the fitting data. A refinement
with an along-road model (``intent.longitudinal`` observed_speed, fitted_linear or traffic)
also carries that model, refined with the tubes (``along``; None for a fitted library: the
model is fitted wherever the recognizer is built).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ..options import Reference, values
from . import dtw
from .speed_model import speed_arrays, speed_from_arrays

REFERENCES = values(Reference)
FORMAT_VERSION = 2
READS_VERSIONS = (1, 2)
_ARRAY_KEYS = ("mean", "cov", "mask", "length", "disp_cov")
START_FRAME = (0.0, 0.0)
MEDOID_SAMPLE = 512
PAIR_CHUNK = 4096
"""DTW pairs per compiled call of :func:`jaxrisk.intent.dtw.pairwise_distances`."""
ALIGN_CHUNK = 1024
"""Demonstrations aligned per compiled call."""
# Symmetry tolerance of a stored covariance, relative to its largest diagonal entry.
SYMMETRY_RTOL = 1e-5


@struct.dataclass
class TubeLibrary:
    """A library of M probabilistic flow tubes padded to a common length L (= L_max).

    Fields:
      mean:      (M, L, 2) float32, mu[M][i], metres, in the maneuver-relative frame
                 (the maneuver's start point is the origin).
      cov:       (M, L, 2, 2) float32, Sigma[M][i] (m^2), symmetric positive definite.
      mask:      (M, L) bool, True for clocks i < length[M].
      length:    (M,) int32, number of valid clocks of each tube (>= 2).
      disp_cov:  (M, L, L, 2, 2) float32, disp_cov[M][a, c] = Cov(x_c - x_a) (m^2) across the
                 aligned demonstrations, floored like ``cov``.
      names:     static tuple of M str, maneuver names (index = maneuver id).
      control_period: static float, seconds per tube clock (= per control period).
      cov_floor: static float, the m^2 added to every covariance's diagonal.
      cruise_axis: static (2,) tuple, the cruise frame's unit axis u, or (0, 0) for the
                 start frame (module docstring).
      travel_axis, frame, temperature, switch_prob, source: static metadata (module
                 docstring); travel_axis (0, 0) when unknown.
      along:     a refinement's along-road model (a
                 :class:`jaxrisk.intent.speed_model.SpeedModel`), or None.
    Padding (clocks >= length) repeats the last valid entry along every clock axis.
    """

    mean: jax.Array
    cov: jax.Array
    mask: jax.Array
    length: jax.Array
    disp_cov: jax.Array
    names: tuple = struct.field(pytree_node=False)
    control_period: float = struct.field(pytree_node=False)
    cov_floor: float = struct.field(pytree_node=False)
    cruise_axis: tuple = struct.field(pytree_node=False, default=START_FRAME)
    travel_axis: tuple = struct.field(pytree_node=False, default=START_FRAME)
    frame: str = struct.field(pytree_node=False, default="")
    temperature: float = struct.field(pytree_node=False, default=1.0)
    switch_prob: float | None = struct.field(pytree_node=False, default=None)
    source: str = struct.field(pytree_node=False, default="")
    along: object = None

    @property
    def num_maneuvers(self) -> int:
        return self.mean.shape[0]

    @property
    def max_length(self) -> int:
        return self.mean.shape[1]


def road_axes(lib: TubeLibrary, dtype, user: str):
    """(u, n) of a cruise-frame library: its road axis u and the left normal n = (-u_y, u_x), the
    direction across the road; ``user`` names what needs them in the error a start-frame library
    raises."""
    if tuple(lib.cruise_axis) == START_FRAME:
        raise ValueError(f"{user} needs a library in the cruise frame (a road axis)")
    u = jnp.asarray(lib.cruise_axis, dtype)
    return u, jnp.stack([-u[1], u[0]])


def cruise_frame(lib: TubeLibrary, window):
    """A window (w, 2), newest last, in the library's frame: (window', speed ()).

    Cruise frame: window'_j = window_j - u v (j - w + 1) dt with v the window's mean speed
    along u (newest point unchanged); start frame: the window itself and speed 0.
    """
    if tuple(lib.cruise_axis) == START_FRAME:
        return window, jnp.zeros((), window.dtype)
    u = jnp.asarray(lib.cruise_axis, window.dtype)
    w = window.shape[0]
    speed = jnp.dot(window[-1] - window[0], u) / ((w - 1) * lib.control_period)
    back = (jnp.arange(w, dtype=window.dtype) - (w - 1)) * lib.control_period
    return window - speed * back[:, None] * u, speed


@jax.jit
def tube_statistics(aligned, cov_floor: float):
    """Per-clock Gaussians of N aligned trajectories.

    Args:
      aligned: (N, L, 2) float32, N >= 2 demonstrations on a common clock.
      cov_floor: m^2 added to every covariance's diagonal.
    Returns:
      mean (L, 2), cov (L, 2, 2), disp_cov (L, L, 2, 2), all float32 (see TubeLibrary).
    """
    aligned = jnp.asarray(aligned, jnp.float32)
    n = aligned.shape[0]
    mean = aligned.mean(0)
    x = aligned - mean
    cross = jnp.einsum("nap,ncq->acpq", x, x) / (n - 1)  # Cov(x_a, x_c)
    auto = jnp.einsum("aapq->apq", cross)
    floor = cov_floor * jnp.eye(2, dtype=jnp.float32)
    sym = lambda c: 0.5 * (c + jnp.swapaxes(c, -1, -2))
    cov = sym(auto) + floor
    disp = sym(auto[:, None] + auto[None, :] - cross - jnp.swapaxes(cross, -1, -2)) + floor
    return mean, cov, disp


@functools.partial(jax.jit, static_argnums=1)
@functools.partial(jax.vmap, in_axes=(0, None))
def _resample(seq, length: int):
    """Linear interpolation of seqs (N, T, 2) onto ``length`` equally spaced clocks."""
    t = jnp.linspace(0.0, seq.shape[0] - 1.0, length)
    src = jnp.arange(seq.shape[0], dtype=jnp.float32)
    return jnp.stack([jnp.interp(t, src, seq[:, k]) for k in range(2)], axis=-1)


_align_all = jax.jit(jax.vmap(dtw.align_to_reference, in_axes=(None, None, 0, 0)))


def _quiet_bar(total: int, desc: str, progress: bool | None):
    """A tqdm bar on stderr: shown on a terminal unless ``progress`` is False, and forced on
    when it is True."""
    import sys

    from tqdm import tqdm

    disable = (not sys.stderr.isatty()) if progress is None else not progress
    return tqdm(total=total, desc=desc, unit="", disable=disable, dynamic_ncols=True, leave=False)


def medoid_subset(count: int, sample: int, seed: int) -> np.ndarray:
    """Indices among ``count`` demonstrations whose medoid is the reference: all of them when
    count <= sample, else ``sample`` of them drawn without replacement (sorted), seeded."""
    if count <= sample:
        return np.arange(count)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(count, sample, replace=False))


def _pairwise_sums(seqs, lengths, bar) -> np.ndarray:
    """Row sums of the DTW distance matrix of seqs (N, T, 2), computed over the N (N - 1) / 2
    pairs in chunks of PAIR_CHUNK (one compilation when there are several chunks), float64."""
    n = len(lengths)
    ia, ib = np.triu_indices(n, k=1)
    sums = np.zeros(n, np.float64)
    seqs = np.asarray(seqs, np.float32)
    lengths = np.asarray(lengths, np.int32)
    total = ia.size
    for start in range(0, total, PAIR_CHUNK):
        a, b = ia[start: start + PAIR_CHUNK], ib[start: start + PAIR_CHUNK]
        k = a.size
        if total > PAIR_CHUNK and k < PAIR_CHUNK:
            a, b = np.pad(a, (0, PAIR_CHUNK - k)), np.pad(b, (0, PAIR_CHUNK - k))
        d = np.asarray(dtw.pair_distances(seqs[a], lengths[a], seqs[b], lengths[b]),
                       np.float64)[:k]
        np.add.at(sums, a[:k], d)
        np.add.at(sums, b[:k], d)
        bar.update(k)
    return sums


def _reference_index(seqs, lengths, reference: str, sample: int = MEDOID_SAMPLE,
                     seed: int = 0, bar=None) -> int:
    if reference == "first":
        return 0
    if reference == "longest":
        return int(np.argmax(lengths))
    subset = medoid_subset(len(lengths), sample, seed)
    if bar is None:
        bar = _quiet_bar(0, "", False)
    sums = _pairwise_sums(np.asarray(seqs)[subset], np.asarray(lengths)[subset], bar)
    return int(subset[int(np.argmin(sums))])


def _align_chunked(ref, ref_len: int, seqs, lens, bar) -> np.ndarray:
    """:func:`dtw.align_to_reference` of every row of seqs, ALIGN_CHUNK rows per call."""
    n = len(lens)
    # Chunks padded to a power of two (at most ALIGN_CHUNK): few distinct shapes to compile.
    size = min(ALIGN_CHUNK, 1 << max(0, int(n - 1).bit_length()))
    parts = []
    for start in range(0, n, size):
        s, l = seqs[start: start + size], lens[start: start + size]
        k = len(l)
        if k < size:
            s = np.concatenate([s, np.repeat(s[-1:], size - k, 0)])
            l = np.concatenate([l, np.repeat(l[-1:], size - k)])
        parts.append(np.asarray(_align_all(ref, ref_len, s, l))[:k])
        bar.update(k)
    return np.concatenate(parts)


def travel_axis_of(positions, lengths) -> tuple[float, float]:
    """Unit direction of the mean first-step displacement of demonstrations (N, T, 2), or
    (0, 0) when they do not move."""
    positions = np.asarray(positions, np.float64)
    step = positions[:, 1] - positions[:, 0]
    total = step[np.asarray(lengths) >= 2].sum(0)
    norm = float(np.linalg.norm(total))
    if not norm > 1e-9:
        return START_FRAME
    return (float(total[0] / norm), float(total[1] / norm))


def _check_demonstrations(positions, lengths, maneuver, names):
    if positions.ndim != 3 or positions.shape[-1] != 2:
        raise ValueError(f"positions must be (N, T_max, 2), got shape {positions.shape}")
    n, t_max, _ = positions.shape
    if lengths.shape != (n,) or maneuver.shape != (n,):
        raise ValueError(f"lengths and maneuver must be ({n},), got {lengths.shape} and "
                         f"{maneuver.shape}")
    if np.any(lengths < 2) or np.any(lengths > t_max):
        bad = int(np.flatnonzero((lengths < 2) | (lengths > t_max))[0])
        raise ValueError(f"demonstration {bad} has length {lengths[bad]}; lengths must be in "
                         f"[2, {t_max}]")
    if np.any((maneuver < 0) | (maneuver >= len(names))):
        bad = int(np.flatnonzero((maneuver < 0) | (maneuver >= len(names)))[0])
        raise ValueError(f"demonstration {bad} has maneuver {maneuver[bad]}, not in "
                         f"0..{len(names) - 1}")
    valid = np.arange(t_max)[None, :] < lengths[:, None]
    bad_rows = np.flatnonzero(~np.all(np.isfinite(positions) | ~valid[..., None], axis=(1, 2)))
    if bad_rows.size:
        raise ValueError(f"demonstration {int(bad_rows[0])} has NaN/inf positions within its "
                         "length")
    for m, name in enumerate(names):
        count = int(np.sum(maneuver == m))
        if count < 2:
            raise ValueError(f"maneuver {name!r} has {count} demonstration(s); a tube needs >= 2")


def build_library(positions, lengths, maneuver, maneuver_names: Sequence[str],
                  control_period: float, *, reference: str = "medoid",
                  cov_floor: float = 0.01, tube_length: int | None = None,
                  cruise_axis=START_FRAME, medoid_sample: int = MEDOID_SAMPLE,
                  medoid_seed: int = 0, frame: str = "", source: str = "",
                  progress: bool | None = None) -> TubeLibrary:
    """Learn one flow tube per maneuver (module docstring gives the method).

    Args:
      positions: (N, T_max, 2) float, world-frame positions (m), padded beyond ``lengths``.
      lengths: (N,) int, valid samples of each demonstration (>= 2).
      maneuver: (N,) int, maneuver index of each demonstration, into ``maneuver_names``.
      maneuver_names: M names; every maneuver needs >= 2 demonstrations.
      control_period: seconds between samples.
      reference: "medoid" | "first" | "longest".
      cov_floor: m^2 added to every covariance's diagonal, > 0.
      tube_length: None (the reference's length) or a number of clocks >= 2.
      cruise_axis: (0, 0) for the start frame, or the unit axis of the cruise frame.
      medoid_sample, medoid_seed: the medoid's subset rule (module docstring), sample >= 2.
      frame, source: metadata stored in the library (module docstring).
      progress: a progress bar on stderr (None: only on a terminal).
    """
    positions = np.asarray(positions, np.float32)
    lengths = np.asarray(lengths, np.int64)
    maneuver = np.asarray(maneuver, np.int64)
    names = tuple(str(s) for s in maneuver_names)
    if reference not in REFERENCES:
        raise ValueError(f"reference must be one of {REFERENCES}, got {reference!r}")
    if not cov_floor > 0:
        raise ValueError(f"cov_floor must be > 0, got {cov_floor}")
    if tube_length is not None and tube_length < 2:
        raise ValueError(f"tube_length must be None or >= 2, got {tube_length}")
    if not control_period > 0:
        raise ValueError(f"control_period must be > 0, got {control_period}")
    if medoid_sample < 2:
        raise ValueError(f"medoid_sample must be >= 2, got {medoid_sample}")
    _check_demonstrations(positions, lengths, maneuver, names)
    t_max = positions.shape[1]
    valid = (np.arange(t_max)[None, :] < lengths[:, None])[..., None]
    relative = positions - positions[:, :1]
    axis = np.asarray(cruise_axis, np.float64)
    if axis.shape != (2,) or not (np.allclose(axis, 0) or np.isclose(np.linalg.norm(axis), 1)):
        raise ValueError(f"cruise_axis must be (0, 0) or a unit 2-vector, got {cruise_axis}")
    speed0 = (relative[:, 1] @ axis) / control_period                       # (N,)
    clock_s = np.arange(t_max) * control_period
    relative = relative - speed0[:, None, None] * clock_s[None, :, None] * axis
    relative = np.where(valid, relative, 0.0).astype(np.float32)

    counts = [int(np.sum(maneuver == m)) for m in range(len(names))]
    pairs = sum(len(medoid_subset(c, medoid_sample, 0)) * (len(medoid_subset(
        c, medoid_sample, 0)) - 1) // 2 for c in counts) if reference == "medoid" else 0
    tubes = []
    with _quiet_bar(pairs + sum(counts), "fit: DTW", progress) as bar:
        for m in range(len(names)):
            rows = np.flatnonzero(maneuver == m)
            seqs, lens = relative[rows], lengths[rows]
            bar.set_description(f"fit {names[m]}: medoid")
            ref = _reference_index(seqs, lens, reference, medoid_sample, medoid_seed, bar)
            ref_len = int(lens[ref])
            bar.set_description(f"fit {names[m]}: align")
            aligned = _align_chunked(seqs[ref], ref_len, seqs, lens, bar)[:, :ref_len]
            if tube_length is not None:
                aligned = _resample(aligned, tube_length)
            tubes.append(tuple(np.asarray(a) for a in tube_statistics(aligned, cov_floor)))

    tube_lengths = np.array([t[0].shape[0] for t in tubes], np.int32)
    l_max = int(tube_lengths.max())
    mean = np.stack([_pad_clock(t[0], l_max, (0,)) for t in tubes])
    cov = np.stack([_pad_clock(t[1], l_max, (0,)) for t in tubes])
    disp = np.stack([_pad_clock(t[2], l_max, (0, 1)) for t in tubes])
    mask = np.arange(l_max)[None, :] < tube_lengths[:, None]
    return TubeLibrary(mean=jnp.asarray(mean), cov=jnp.asarray(cov), mask=jnp.asarray(mask),
                       length=jnp.asarray(tube_lengths), disp_cov=jnp.asarray(disp),
                       names=names, control_period=float(control_period),
                       cov_floor=float(cov_floor), cruise_axis=tuple(float(a) for a in axis),
                       travel_axis=travel_axis_of(positions, lengths), frame=str(frame),
                       source=str(source))


def build_library_from(demos, **kwargs) -> TubeLibrary:
    """:func:`build_library` on an object with the fields of ``jaxrisk.world.demos.Demonstrations``."""
    return build_library(demos.positions, demos.lengths, demos.maneuver, demos.maneuver_names,
                         demos.control_period, **kwargs)


def _pad_clock(x, l_max: int, axes):
    """Pad the clock axes of x to l_max by repeating the last entry."""
    widths = [(0, l_max - x.shape[ax]) if ax in axes else (0, 0) for ax in range(x.ndim)]
    return np.pad(x, widths, mode="edge")


# --- save / load -----------------------------------------------------------------------------
#
# ``.npz`` schema, format_version 2 (all arrays; M maneuvers, L clocks); version 1 files
# (without the last five keys) are read too:
#   format_version ()           int64, 2
#   names          (M,)         unicode str
#   control_period ()           float64, s
#   cov_floor      ()           float64, m^2
#   mean           (M, L, 2)    float32
#   cov            (M, L, 2, 2) float32, symmetric positive definite
#   mask           (M, L)       bool, equals arange(L) < length
#   length         (M,)         int32, in [2, L]
#   disp_cov       (M, L, L, 2, 2) float32, symmetric positive definite
#   cruise_axis    (2,)         float64, optional (absent: (0, 0), the start frame)
#   travel_axis    (2,)         float64, unit direction of travel, (0, 0) unknown; version 1:
#                               the cruise axis, else the tubes' mean first step
#   frame          ()           unicode str, "road" | "scenario" | "" (unknown)
#   temperature    ()           float64, > 0, likelihood temperature (1: fitted)
#   switch_prob    ()           float64, refined switch probability, NaN: the config's
#   source         ()           unicode str, what the library was fitted on
#   along_*                     optional: the refined along-road model
#                               (:func:`jaxrisk.intent.speed_model.speed_arrays`)


def _symmetric(a) -> np.ndarray:
    a = np.asarray(a)
    return (0.5 * (a + np.swapaxes(a, -1, -2))).astype(a.dtype)


def save_library(path: str | Path, lib: TubeLibrary) -> None:
    """Write ``lib`` to ``path`` (.npz, schema above), covariances symmetrised; the result
    always loads (:func:`load_library`): a library that does not validate is refused here,
    naming ``path``."""
    lib = lib.replace(cov=jnp.asarray(_symmetric(lib.cov)),
                      disp_cov=jnp.asarray(_symmetric(lib.disp_cov)))
    try:
        validate_library(lib)
    except ValueError as err:
        raise ValueError(f"{path}: refusing to write an invalid library: {err}") from None
    np.savez(path, format_version=np.int64(FORMAT_VERSION), names=np.array(lib.names, dtype=str),
             control_period=np.float64(lib.control_period), cov_floor=np.float64(lib.cov_floor),
             cruise_axis=np.asarray(lib.cruise_axis, np.float64),
             travel_axis=np.asarray(lib.travel_axis, np.float64), frame=np.array(lib.frame),
             temperature=np.float64(lib.temperature),
             switch_prob=np.float64(np.nan if lib.switch_prob is None else lib.switch_prob),
             source=np.array(lib.source),
             **{k: np.asarray(getattr(lib, k)) for k in _ARRAY_KEYS}, **_along_arrays(lib))


def _along_arrays(lib: TubeLibrary) -> dict:
    return {} if lib.along is None else speed_arrays(lib.along)


def _check_spd(name: str, a: np.ndarray):
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    # Relative to each matrix's scale: float32 entries of a matrix with a diagonal of 1e2 m^2
    # carry rounding of ~1e-5 m^2 on an off-diagonal entry that is itself ~0.
    scale = np.maximum(np.abs(a[..., 0, 0]), np.abs(a[..., 1, 1]))
    asym = np.abs(a[..., 0, 1] - a[..., 1, 0])
    bad_sym = asym > SYMMETRY_RTOL * scale + 1e-12
    if np.any(bad_sym):
        where = tuple(int(i) for i in np.argwhere(bad_sym)[0])
        raise ValueError(f"{name}{list(where)} is not symmetric (|C01 - C10| = "
                         f"{float(asym[where]):.3g} against a scale of {float(scale[where]):.3g})")
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    bad = ~((a[..., 0, 0] > 0) & (det > 0))
    if np.any(bad):
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{name}{list(where)} is not positive definite")


def validate_library(lib: TubeLibrary) -> None:
    """Raise ValueError naming the first inconsistent field of ``lib`` (host-side)."""
    mean, cov, mask = np.asarray(lib.mean), np.asarray(lib.cov), np.asarray(lib.mask)
    length, disp = np.asarray(lib.length), np.asarray(lib.disp_cov)
    if mean.ndim != 3 or mean.shape[-1] != 2:
        raise ValueError(f"mean must be (M, L, 2), got {mean.shape}")
    m, l, _ = mean.shape
    expected = {"cov": (cov, (m, l, 2, 2)), "mask": (mask, (m, l)), "length": (length, (m,)),
                "disp_cov": (disp, (m, l, l, 2, 2))}
    for key, (arr, shape) in expected.items():
        if arr.shape != shape:
            raise ValueError(f"{key} must have shape {shape} for mean {mean.shape}, got "
                             f"{arr.shape}")
    if len(lib.names) != m:
        raise ValueError(f"names has {len(lib.names)} entries for {m} maneuvers")
    if not np.all(np.isfinite(mean)):
        raise ValueError("mean contains NaN or inf")
    if np.any((length < 2) | (length > l)):
        raise ValueError(f"length must be in [2, {l}], got {length.tolist()}")
    if not np.array_equal(mask, np.arange(l)[None, :] < length[:, None]):
        raise ValueError("mask does not equal arange(L) < length")
    _check_spd("cov", cov)
    _check_spd("disp_cov", disp)
    if not lib.control_period > 0 or not lib.cov_floor > 0:
        raise ValueError("control_period and cov_floor must be > 0")
    if not lib.temperature > 0:
        raise ValueError(f"temperature must be > 0, got {lib.temperature}")
    if lib.switch_prob is not None and not 0.0 <= lib.switch_prob <= 1.0:
        raise ValueError(f"switch_prob must be in [0, 1], got {lib.switch_prob}")
    if lib.along is not None:
        var = np.asarray(lib.along.along_var)
        if var.ndim != 2 or var.shape[0] != m:
            raise ValueError(f"along.along_var must be (M = {m}, h), got {var.shape}")
        if not (np.all(np.isfinite(var)) and np.all(var > 0)):
            raise ValueError("along.along_var must be finite and > 0")


def load_library(path: str | Path) -> TubeLibrary:
    """Read and validate a library written by :func:`save_library`."""
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files}
    required = ("format_version", "names", "control_period", "cov_floor") + _ARRAY_KEYS
    missing = [k for k in required if k not in data]
    if missing:
        raise ValueError(f"{path}: missing keys {missing}")
    version = int(data["format_version"])
    if version not in READS_VERSIONS:
        raise ValueError(f"{path}: format_version {version}, this code reads {READS_VERSIONS}")
    cruise = tuple(float(a) for a in data.get("cruise_axis", START_FRAME))
    if "travel_axis" in data:
        travel = tuple(float(a) for a in data["travel_axis"])
    elif cruise != START_FRAME:
        travel = cruise
    else:
        mean, length = np.asarray(data["mean"], np.float64), np.asarray(data["length"])
        travel = travel_axis_of(mean, length)
    switch = float(data["switch_prob"]) if "switch_prob" in data else math.nan
    lib = TubeLibrary(mean=jnp.asarray(data["mean"], jnp.float32),
                      cov=jnp.asarray(data["cov"], jnp.float32),
                      mask=jnp.asarray(data["mask"], bool),
                      length=jnp.asarray(data["length"], jnp.int32),
                      disp_cov=jnp.asarray(data["disp_cov"], jnp.float32),
                      names=tuple(str(s) for s in data["names"].reshape(-1)),
                      control_period=float(data["control_period"]),
                      cov_floor=float(data["cov_floor"]),
                      cruise_axis=cruise, travel_axis=travel,
                      frame=str(data.get("frame", "")),
                      temperature=float(data.get("temperature", 1.0)),
                      switch_prob=None if math.isnan(switch) else switch,
                      source=str(data.get("source", "")))
    if any(k.startswith("along_") for k in data):
        lib = lib.replace(along=speed_from_arrays(data))
    try:
        validate_library(lib)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None
    return lib


SYNTHETIC_MANEUVERS = ("straight", "decelerate", "lateral")


@functools.partial(jax.jit, static_argnames=("per_maneuver", "t_max"))
def synthetic_demonstrations(key, per_maneuver: int, t_max: int = 64, distance: float = 100.0,
                             control_period: float = 0.2, noise_std: float = 0.05):
    """Toy demonstrations of three maneuvers along +x, for tests, benchmarks and examples.

    "straight": constant speed 8-12 m/s until x = ``distance``. "decelerate": the same
    cruise, braking at 2-4 m/s^2 from a time 0.5-2 s to a stop, then 1-3 s at rest.
    "lateral": the straight motion plus a 3.5 m minimum-jerk shift to +y lasting 3-5 s,
    starting at 0.5-2 s. So lengths differ with the driver's speed and timing, as human
    demonstrations do. Each starts at a random world point within 50 m of the origin and has
    i.i.d. N(0, noise_std^2) position noise. Lengths are clipped to ``t_max``.

    Returns (positions (N, t_max, 2) float32 padded with the last valid point,
    lengths (N,) int32, maneuver (N,) int32), N = 3 * per_maneuver, maneuver-major order.
    """
    n = 3 * per_maneuver
    keys = jax.random.split(key, 7)
    maneuver = jnp.repeat(jnp.arange(3, dtype=jnp.int32), per_maneuver)
    speed = jax.random.uniform(keys[0], (n, 1), minval=8.0, maxval=12.0)
    onset = jax.random.uniform(keys[1], (n, 1), minval=0.5, maxval=2.0)
    decel = jax.random.uniform(keys[2], (n, 1), minval=2.0, maxval=4.0)
    shift_s = jax.random.uniform(keys[3], (n, 1), minval=3.0, maxval=5.0)
    rest_s = jax.random.uniform(keys[4], (n, 1), minval=1.0, maxval=3.0)
    origin = jax.random.uniform(keys[5], (n, 1, 2), minval=-50.0, maxval=50.0)
    t = jnp.arange(t_max, dtype=jnp.float32)[None, :] * control_period
    # Decelerate: cruise until onset, then constant braking until the stop, then rest.
    brake_t = jnp.clip(t - onset, 0.0, speed / decel)
    x_dec = speed * jnp.minimum(t, onset) + speed * brake_t - 0.5 * decel * brake_t**2
    tau = jnp.clip((t - onset) / shift_s, 0.0, 1.0)
    y_lat = 3.5 * tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    x = jnp.where(maneuver[:, None] == 1, x_dec, speed * t)
    y = jnp.where(maneuver[:, None] == 2, y_lat, 0.0)
    duration = jnp.where(maneuver == 1, (onset + speed / decel + rest_s)[:, 0],
                         distance / speed[:, 0])
    lengths = jnp.clip(jnp.ceil(duration / control_period).astype(jnp.int32) + 1, 2, t_max)
    pos = origin + jnp.stack([x, y], -1)
    pos = pos + noise_std * jax.random.normal(keys[6], pos.shape)
    last = jnp.take_along_axis(pos, (lengths - 1)[:, None, None], axis=1)
    valid = (jnp.arange(t_max)[None, :] < lengths[:, None])[..., None]
    return jnp.where(valid, pos, last).astype(jnp.float32), lengths, maneuver


@functools.partial(jax.jit, static_argnums=3)
def sample_tube_trajectories(key, lib: TubeLibrary, maneuver, count: int):
    """Trajectories drawn from one tube, independently per clock: x_i ~ N(mu[M][i], Sigma[M][i]).

    The paper's test set for its intent-recognition figures. maneuver: () int (may be
    traced); returns (count, L, 2) float32 in the tube's frame, valid up to length[maneuver]
    (padded clocks repeat the last valid Gaussian, like the library).
    """
    chol = jnp.linalg.cholesky(lib.cov[maneuver])
    z = jax.random.normal(key, (count,) + lib.mean.shape[1:], lib.mean.dtype)
    return lib.mean[maneuver] + jnp.einsum("lab,nlb->nla", chol, z)
