"""Demonstrations: agent trajectories per maneuver, rolled out from the driver models.

File format (``.npz``, written by ``save_demonstrations``):

- ``format``: () str, ``"jaxrisk-demos-1"``
- ``positions``: (N, T_max, 2) float32, world-frame positions (m) at each control period,
  starting at the demonstration's first point; padded after ``lengths[n]`` by repeating
  the last valid point.
- ``lengths``: (N,) int32, valid points per demonstration.
- ``maneuver``: (N,) int32, index into ``maneuver_names`` (-1: unlabelled).
- ``seeds``: (N,) int64, per-demonstration seed (recordings: the track id).
- ``maneuver_names``: (M,) str; ``control_period``: () float64 (s); ``frame``: () str,
  ``"world"`` (x, y in metres) or ``"road"`` (x along the road, y lateral offset).

A demonstration ends where its maneuver is complete: ``forward`` and ``slow_down`` (which
yields at its stop line, then drives on) once past the far stop line, lane maneuvers one
second after the lateral
move (``keep_lane``: the same time budget drawn from the same style distributions).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..config import ScenarioConfig
from . import drivers
from .scenario import Scenario

FORMAT = "jaxrisk-demos-1"


class Demonstrations(NamedTuple):
    """A set of N demonstrations (host-side numpy arrays); shapes in the module docstring."""

    positions: np.ndarray
    lengths: np.ndarray
    maneuver: np.ndarray
    seeds: np.ndarray
    maneuver_names: tuple[str, ...]
    control_period: float
    frame: str = "world"

    def of(self, m: int) -> list[np.ndarray]:
        """The valid (T_n, 2) trajectories of maneuver index m."""
        return [self.positions[i, : self.lengths[i]] for i in np.flatnonzero(self.maneuver == m)]

    def subset(self, idx) -> "Demonstrations":
        idx = np.asarray(idx)
        return self._replace(positions=self.positions[idx], lengths=self.lengths[idx],
                             maneuver=self.maneuver[idx], seeds=self.seeds[idx])


def _demo_slots(cfg: ScenarioConfig, maneuver: int) -> tuple[int, ...]:
    """Agent slots whose lane admits ``maneuver``: demonstration n of it is driven by slot
    ``slots[n % len(slots)]``, so a maneuver's tubes see every traffic context the scenario
    puts it in (a lane-change agent behind the ego cruises differently from one ahead of it),
    not one slot's. The left turn has one agent."""
    if cfg.kind == "left_turn":
        return (0,)
    g = cfg.lane_change
    slots = tuple(k for k, lane in enumerate(g.agent_lanes[: cfg.agents.count])
                  if 0 <= lane + {drivers.KEEP_LANE: 0, drivers.CHANGE_LEFT: 1, drivers.CHANGE_RIGHT: -1}[maneuver]
                  < g.num_lanes)
    if not slots:
        raise ValueError(f"no agent lane in {cfg.name} admits maneuver {cfg.agents.maneuvers[maneuver]}")
    return slots


ROLLOUTS_PER_MANEUVER = 100
"""A compiled rollout call drives this many rollouts per agent maneuver (the configs' default
demonstration and calibration counts, so those draws are one call). A draw of any size runs in
such calls, the last one padded. XLA's code, and with it the float32 rounding, depends on the
batch size, so this keeps a rollout's numbers independent of how many are drawn with it; it also
lets one program per config and length serve demonstrations, held-out drivers and the mismatch
calibration whatever their counts."""


def _rollouts(cfg: ScenarioConfig, keys, maneuvers, index, steps: int):
    """(history, positions, length, scene history, scene positions, scene valid) numpy arrays of
    :func:`_rollout_fn` for every key: key n
    drives maneuver ``maneuvers[n]`` from slot ``slots[index[n] % len(slots)]`` of that
    maneuver's slots (:func:`_demo_slots`), ``index[n]`` its number among the maneuver's
    demonstrations."""
    slots = [_demo_slots(cfg, m) for m in range(len(cfg.agents.maneuvers))]
    slot = np.array([slots[m][i % len(slots[m])] for m, i in zip(np.asarray(maneuvers), np.asarray(index))],
                    np.int32)
    n, batch = len(slot), ROLLOUTS_PER_MANEUVER * len(cfg.agents.maneuvers)
    rows = np.arange(-(-n // batch) * batch) % n  # pad by repeating from the start
    args = (np.asarray(keys)[rows], np.asarray(maneuvers, np.int32)[rows], slot[rows])  # host-side: no per-size op
    fn = _cached_rollout_fn(cfg, steps)
    calls = [fn(*(a[i:i + batch] for a in args)) for i in range(0, len(rows), batch)]
    return tuple(np.concatenate([np.asarray(c[j]) for c in calls])[:n] for j in range(len(calls[0])))


def _rollout_fn(sc: Scenario, steps: int):
    """Jitted: (keys (N,), maneuver (N,), slot (N,)) -> (history (N, W, 2): agent ``slot``'s
    observation window at t = 0, newest point its start; positions (N, steps, 2) from t = 0, not
    truncated; length (N,): the points until its ``maneuver`` is complete; the same of every
    other vehicle, the ego first (the scene the agent drives in): scene history (N, V - 1, W, 2),
    scene positions (N, steps, V - 1, 2), scene valid (N, V - 1) bool). Key n draws the other
    agents' maneuvers and the reset from ``split(keys[n])``. Maneuver and slot are traced, so
    every demonstration of a config is one compiled call."""
    n = sc.n_agents
    vehicles = jnp.arange(sc.num_vehicles)

    def run(key, maneuver, slot):
        k_reset, k_man = jax.random.split(key)
        others = jax.random.choice(k_man, len(sc.maneuvers), (n,), p=jnp.asarray(sc.cfg.agents.maneuver_probs))
        state = sc.reset(k_reset, maneuver=others.at[slot].set(maneuver))
        # The ego keeps still (stop / keep lane) so it never shapes the agents' motion.
        ego_action = 0

        # The other vehicles in index order, the agent's own slot left out.
        others = vehicles[:-1] + (vehicles[:-1] >= 1 + slot)

        def body(st, _):
            st = sc.advance(st, ego_action)
            return st, (sc.positions(st), st.kin.s[1 + slot])

        state0 = state
        final, (every, s) = jax.lax.scan(body, state, None, length=steps - 1)
        every = jnp.concatenate([sc.positions(state0)[None], every])
        pos = every[:, 1 + slot]
        s = jnp.concatenate([state0.kin.s[1 + slot][None], s])
        style = jax.tree.map(lambda x: x[1 + slot], state0.style)
        if sc.kind == "left_turn":
            g = sc.cfg.left_turn
            # Both maneuvers end once the agent is past the far stop line.
            start_dist = state0.route[1 + slot, 1]
            end = jnp.argmax(s >= start_dist + g.stop_line_m)
        else:
            # The move starts when the driver's gap acceptance fires (latest_s at the latest).
            start = jnp.minimum(final.lc_start_s[1 + slot], style.latest_s)
            end = jnp.round((start + style.lc_duration_s + 1.0) / sc.dt).astype(jnp.int32)
        length = jnp.clip(end + 1, 2, sc.max_steps)
        return (state0.history[1 + slot], pos, length, state0.history[others], every[:, others],
                state0.mask[others])

    return jax.jit(jax.vmap(run))


@functools.lru_cache(maxsize=16)
def _cached_rollout_fn(cfg: ScenarioConfig, steps: int):
    """:func:`_rollout_fn` compiled once per config (demonstrations, held-out drivers and the
    mismatch calibration roll out the same world)."""
    return _rollout_fn(Scenario(cfg), steps)


def _keys(seed: int, m: int, per_maneuver: int) -> np.ndarray:
    """(per_maneuver, 2) uint32: key n is ``fold_in(fold_in(PRNGKey(seed), m), n)`` (integer
    arithmetic, computed for whole batches of ``ROLLOUTS_PER_MANEUVER`` so that every count
    runs the same operations)."""
    base = jax.random.PRNGKey(seed)
    padded = -(-per_maneuver // ROLLOUTS_PER_MANEUVER) * ROLLOUTS_PER_MANEUVER
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.fold_in(base, m), i))(jnp.arange(padded))
    return np.asarray(keys)[:per_maneuver]


def generate_demonstrations(cfg: ScenarioConfig, seed: int, per_maneuver: int) -> Demonstrations:
    """``per_maneuver`` demonstrations of each agent maneuver, new driver styles each.

    Demonstration n of maneuver m uses ``fold_in(fold_in(PRNGKey(seed), m), n)`` and is driven
    by the n-th admissible agent slot in turn (:func:`_demo_slots`).
    """
    return demonstration_rollouts(cfg, seed, per_maneuver, 0)[0]


class SceneTracks(NamedTuple):
    """The other vehicles beside each rollout of :func:`demonstration_rollouts` (host-side numpy).

    positions: (N, W - 1 + T_max + extra_steps, V - 1, 2) float32, laid out like the rollouts'
      tracks (the W - 1 history points, then the rollout), the ego first, then the other agents
      in slot order; valid: (N, V - 1) bool, the vehicle is active in that trial."""

    positions: np.ndarray
    valid: np.ndarray


def demonstration_rollouts(cfg: ScenarioConfig, seed: int, per_maneuver: int, extra_steps: int,
                           scene: bool = False):
    """The demonstrations of :func:`generate_demonstrations` and the same rollouts continued.

    Returns (demos, tracks), with ``scene`` (demos, tracks, SceneTracks): tracks
    (N, W - 1 + T_max + extra_steps, 2) float32 are the W - 1 history points before t = 0 (the
    world's constant-velocity history), then each rollout not truncated at its demonstration's
    end, ``extra_steps`` past the longest one; the scene holds the other vehicles' tracks, step for
    step (what a traffic-aware predictor sees).
    """
    sc = Scenario(cfg)
    m_count = len(cfg.agents.maneuvers)
    keys = np.concatenate([_keys(seed, m, per_maneuver) for m in range(m_count)])
    maneuver = np.repeat(np.arange(m_count, dtype=np.int32), per_maneuver)
    index = np.tile(np.arange(per_maneuver), m_count)
    hist, pos, lengths, scene_hist, scene_pos, scene_valid = _rollouts(cfg, keys, maneuver, index, sc.max_steps)
    pos, lengths = pos.astype(np.float32), lengths.astype(np.int32)
    t_max = int(lengths.max())
    valid = np.arange(pos.shape[1])[None, :] < lengths[:, None]
    padded = np.where(valid[..., None], pos, pos[np.arange(len(pos)), lengths - 1][:, None])
    demos = Demonstrations(positions=padded[:, :t_max], lengths=lengths, maneuver=maneuver,
                           seeds=seed * 1_000_000 + maneuver.astype(np.int64) * 100_000 + index,
                           maneuver_names=tuple(cfg.agents.maneuvers), control_period=cfg.world.control_period_s)
    if extra_steps == 0 and not scene:
        return demos, None
    steps = t_max + extra_steps
    if steps > sc.max_steps:
        # Continue past the world's time limit: roll out again, as long as any draw of this
        # config can need (a longer scan's first steps are the same numbers), so the length of
        # the compiled program does not depend on this draw's longest demonstration.
        _, pos, _, _, scene_pos, _ = _rollouts(cfg, keys, maneuver, index, sc.max_steps + extra_steps)
        pos = np.asarray(pos, np.float32)
    tracks = np.concatenate([np.asarray(hist, np.float32)[:, :-1], pos[:, :steps]], axis=1)
    if not scene:
        return demos, tracks
    scene_tracks = np.concatenate([np.swapaxes(np.asarray(scene_hist, np.float32), 1, 2)[:, :-1],
                                   np.asarray(scene_pos, np.float32)[:, :steps]], axis=1)
    return demos, tracks, SceneTracks(positions=scene_tracks, valid=np.asarray(scene_valid, bool))


def scene_demonstrations(cfg: ScenarioConfig, seed: int, per_maneuver: int, extra_steps: int):
    """The rollouts of :func:`demonstration_rollouts` (with ``scene``) as recorded tracks on one clock:
    (Demonstrations, scene (N,) str). Rollout k gives track ``k * V`` (its driver, labelled with its
    maneuver, from the W - 1 history points to ``extra_steps`` past its demonstration's end, so the
    windows with a whole future recorded are those of the held-out protocol) and tracks
    ``k * V + 1 + j`` (the active other vehicles, the ego first, unlabelled, the whole rollout), all of scene
    ``"<seed>-<k>"``, point i at time i control periods: what a recording of several vehicles on one
    road holds (``jaxrisk convert lane-change-scenes``)."""
    demos, tracks, scene = demonstration_rollouts(cfg, seed, per_maneuver, extra_steps, scene=True)
    n, steps, others = scene.positions.shape[:3]
    history = steps - demos.positions.shape[1] - extra_steps                # W - 1
    stride = others + 1
    rows = [(k * stride, tracks[k], int(demos.maneuver[k]), k, history + int(demos.lengths[k]) + extra_steps)
            for k in range(n)]
    rows += [(k * stride + 1 + j, scene.positions[k, :, j], -1, k, steps)
             for k in range(n) for j in range(others) if scene.valid[k, j]]
    rows.sort(key=lambda r: r[0])
    lengths = np.array([r[4] for r in rows], np.int32)
    positions = np.stack([np.where((np.arange(steps) < r[4])[:, None], r[1], r[1][r[4] - 1]) for r in rows])
    out = Demonstrations(positions=positions.astype(np.float32), lengths=lengths,
                         maneuver=np.array([r[2] for r in rows], np.int32),
                         seeds=np.array([r[0] for r in rows], np.int64), maneuver_names=demos.maneuver_names,
                         control_period=demos.control_period)
    return out, np.array([f"{seed}-{r[3]}" for r in rows])


def save_demonstrations(path: str | Path, demos: Demonstrations) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, format=np.array(FORMAT), positions=demos.positions, lengths=demos.lengths,
                        maneuver=demos.maneuver, seeds=demos.seeds,
                        maneuver_names=np.array(demos.maneuver_names), control_period=np.float64(demos.control_period),
                        frame=np.array(demos.frame))


def load_demonstrations(path: str | Path) -> Demonstrations:
    """Read a demonstrations file, checking its format and shapes."""
    with np.load(path, allow_pickle=False) as f:
        if "format" not in f or str(f["format"]) != FORMAT:
            raise ValueError(f"{path}: not a {FORMAT} file")
        demos = Demonstrations(positions=f["positions"].astype(np.float32), lengths=f["lengths"].astype(np.int32),
                               maneuver=f["maneuver"].astype(np.int32), seeds=f["seeds"].astype(np.int64),
                               maneuver_names=tuple(str(x) for x in f["maneuver_names"]),
                               control_period=float(f["control_period"]), frame=str(f["frame"]))
    n = demos.positions.shape[0]
    if demos.positions.ndim != 3 or demos.positions.shape[2] != 2:
        raise ValueError(f"{path}: positions must be (N, T, 2), got {demos.positions.shape}")
    for name in ("lengths", "maneuver", "seeds"):
        if getattr(demos, name).shape != (n,):
            raise ValueError(f"{path}: {name} must have shape ({n},)")
    if not np.all(np.isfinite(demos.positions)):
        raise ValueError(f"{path}: positions contain NaN or inf")
    return demos
