"""Dynamic time warping (DTW) of 2-D trajectories, as jitted JAX dynamic programs.

Definition (the classic "symmetric1" step pattern): for sequences a (length la) and b
(length lb), a warping path is a sequence of index pairs from (0, 0) to (la-1, lb-1) whose
steps are (1, 0), (0, 1) or (1, 1); its cost is the sum of the Euclidean distances
|a_i - b_j| over its pairs, and the DTW distance is the minimum cost over all paths:

    D[i, j] = |a_i - b_j| + min(D[i-1, j-1], D[i-1, j], D[i, j-1]),   D[0, 0] = |a_0 - b_0|.

Why our own DP rather than dtw-python / tslearn: the Motion Model Generator needs all N^2
pairwise distances of a maneuver's demonstrations (to pick the medoid) and then N
alignments; as a jitted kernel this is one vmapped call on padded arrays instead of N^2
host-side calls, and it keeps the whole generator inside the project's "everything numeric
is jittable" rule. The recurrence is evaluated by ``lax.scan`` over anti-diagonals
d = i + j: every cell of diagonal d depends only on diagonals d-1 and d-2, so each scan step
is one vectorised update of length ``T_a``. Distances are computed inside the step (no
T_a x T_b cost matrix), so the pairwise call's memory stays O(pairs * T).

Inputs are padded: ``a (T_a, 2)`` with valid length ``la`` and ``b (T_b, 2)`` with ``lb``
(1 <= la <= T_a, 1 <= lb <= T_b). Monotone paths ending at (la-1, lb-1) never visit padding,
so padded entries never influence the result.

Ties in the backtracking are broken in the order diagonal, then (i-1, j), then (i, j-1).
"""

import jax
import jax.numpy as jnp
from flax import struct

_INF = jnp.inf


def _shift_down(x):
    """y[i] = x[i-1], y[0] = inf: the value of the cell with one less ``i`` on a diagonal."""
    return jnp.concatenate([jnp.full((1,), _INF, x.dtype), x[:-1]])


def _diagonal_step(a, b, prev1, prev2, d):
    """Anti-diagonal d of the accumulated costs from diagonals d-1 (prev1) and d-2 (prev2):
    (T_a,) float32 holding D[i, d - i] for i = 0..T_a-1, inf where d - i is outside 0..T_b-1.
    a (T_a, 2), b (T_b, 2) float32; before diagonal 0 both previous diagonals are all inf."""
    ta, tb = a.shape[0], b.shape[0]
    rows = jnp.arange(ta)
    cols = d - rows
    inside = (cols >= 0) & (cols < tb)
    cost = jnp.linalg.norm(a - b[jnp.clip(cols, 0, tb - 1)], axis=-1)
    best = jnp.minimum(jnp.minimum(_shift_down(prev1), prev1), _shift_down(prev2))
    best = jnp.where((d == 0) & (rows == 0), 0.0, best)
    return jnp.where(inside, cost + best, _INF)


def _diagonals(a, b):
    """Accumulated costs along every anti-diagonal.

    Returns (T_a + T_b - 1, T_a) float32: row d holds D[i, d - i] for i = 0..T_a-1 (inf
    where d - i is outside 0..T_b-1).
    """
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    ta, tb = a.shape[0], b.shape[0]

    def step(carry, d):
        prev1, prev2 = carry  # diagonals d-1 and d-2
        cur = _diagonal_step(a, b, prev1, prev2, d)
        return (cur, prev1), cur

    init = (jnp.full((ta,), _INF, jnp.float32), jnp.full((ta,), _INF, jnp.float32))
    _, diags = jax.lax.scan(step, init, jnp.arange(ta + tb - 1))
    return diags


def dtw_distance(a, la, b, lb):
    """DTW distance between a[:la] and b[:lb] (float32 scalar). a (T_a, 2), b (T_b, 2)."""
    diags = _diagonals(a, b)
    return diags[la + lb - 2, la - 1]


def accumulated_cost(a, b):
    """The full accumulated-cost matrix D (T_a, T_b) float32 of the module docstring."""
    diags = _diagonals(a, b)
    i = jnp.arange(a.shape[0])[:, None]
    j = jnp.arange(b.shape[0])[None, :]
    return diags[i + j, i]


@struct.dataclass
class WarpingPath:
    """An optimal warping path, stored backwards from (la-1, lb-1) to (0, 0).

    Fields (K = T_a + T_b - 1, the longest possible path):
      i:     (K,) int32, index into a.
      j:     (K,) int32, index into b.
      valid: (K,) bool, True for the path's la+lb-1 or fewer entries, then False (padding).
    """

    i: jax.Array
    j: jax.Array
    valid: jax.Array


def dtw_path(a, la, b, lb) -> WarpingPath:
    """An optimal warping path between a[:la] and b[:lb] (ties: see module docstring)."""
    big = accumulated_cost(a, b)
    ta, tb = big.shape

    def at(i, j):
        ok = (i >= 0) & (j >= 0)
        return jnp.where(ok, big[jnp.clip(i, 0, ta - 1), jnp.clip(j, 0, tb - 1)], _INF)

    def step(carry, _):
        i, j, alive = carry
        cand = jnp.stack([at(i - 1, j - 1), at(i - 1, j), at(i, j - 1)])
        move = jnp.argmin(cand)
        di = jnp.array([1, 1, 0])[move]
        dj = jnp.array([1, 0, 1])[move]
        at_start = (i == 0) & (j == 0)
        ni = jnp.where(at_start, i, i - di)
        nj = jnp.where(at_start, j, j - dj)
        return (ni, nj, alive & ~at_start), (i, j, alive)

    init = (jnp.asarray(la - 1, jnp.int32), jnp.asarray(lb - 1, jnp.int32), jnp.asarray(True))
    _, (pi, pj, pv) = jax.lax.scan(step, init, None, length=ta + tb - 1)
    return WarpingPath(i=pi, j=pj, valid=pv)


def path_cost(a, b, path: WarpingPath):
    """Sum of |a_i - b_j| over the valid pairs of ``path`` (float32 scalar)."""
    d = jnp.linalg.norm(jnp.asarray(a, jnp.float32)[path.i] - jnp.asarray(b, jnp.float32)[path.j],
                        axis=-1)
    return jnp.sum(jnp.where(path.valid, d, 0.0))


def align_to_reference(ref, ref_len, seq, seq_len):
    """Warp ``seq`` onto the clock of ``ref``: (T_ref, 2) float32.

    Entry r is the average of the points of seq[:seq_len] that the optimal path pairs with
    reference index r (every r < ref_len is paired with at least one point, since warping
    paths cover every index of both sequences). Entries r >= ref_len are zero.
    """
    path = dtw_path(ref, ref_len, seq, seq_len)
    seq = jnp.asarray(seq, jnp.float32)
    weight = path.valid.astype(jnp.float32)
    sums = jnp.zeros((ref.shape[0], 2), jnp.float32).at[path.i].add(seq[path.j] * weight[:, None])
    counts = jnp.zeros((ref.shape[0],), jnp.float32).at[path.i].add(weight)
    return sums / jnp.maximum(counts, 1.0)[:, None]


@jax.jit
def pairwise_distances(seqs, lengths):
    """All DTW distances among padded sequences: seqs (N, T, 2), lengths (N,) -> (N, N)."""
    lengths = jnp.asarray(lengths, jnp.int32)

    def row(a, la):
        return jax.vmap(lambda b, lb: dtw_distance(a, la, b, lb))(seqs, lengths)

    # lax.map over rows bounds the working set to one row of N pairs at a time.
    return jax.lax.map(lambda x: row(*x), (seqs, lengths))


def _distance_scan(a, la, b, lb):
    """dtw_distance without storing the diagonals: the answer is picked up in the carry at
    diagonal la + lb - 2 (the same :func:`_diagonal_step`, so the same float32 result)."""
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    ta, tb = a.shape[0], b.shape[0]
    target = la + lb - 2

    def step(carry, d):
        prev1, prev2, found = carry
        cur = _diagonal_step(a, b, prev1, prev2, d)
        found = jnp.where(d == target, cur[la - 1], found)
        return (cur, prev1, found), None

    init = (jnp.full((ta,), _INF, jnp.float32), jnp.full((ta,), _INF, jnp.float32),
            jnp.asarray(_INF, jnp.float32))
    (_, _, found), _ = jax.lax.scan(step, init, jnp.arange(ta + tb - 1))
    return found


@jax.jit
def pair_distances(a, la, b, lb):
    """DTW distances of K pairs: a, b (K, T, 2), la, lb (K,) int -> (K,) float32, all K pairs
    in one vectorised scan (equal to :func:`dtw_distance` pair by pair)."""
    return jax.vmap(_distance_scan)(a, jnp.asarray(la, jnp.int32), b, jnp.asarray(lb, jnp.int32))
