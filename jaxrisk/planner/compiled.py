"""The vehicle problem's searches compiled (numba): RAO* and the safest policy over flat arrays.

``VehicleProblem`` hands these kernels its per-step arrays flattened per trial (its ``_flat``:
cond, safe, off, heur, hoff, root_valid, costs, n, A, M, H, eps); each kernel does what the generic
Python code does on the same problem (``rao_star._RaoStar``, ``problem.safest_action`` through
``VehicleProblem.outcomes`` and ``terminal_outcome_sums``), the same IEEE operations in the same
order (numba without fastmath keeps them; the Python sums run left to right from 0,
``problem.sum_left``), so its results are the generic search's bit for bit: tests/test_vehicle.py
checks every field.

Layout. Agent j's survival-conditioned child probability of label k in step d, after ego prefix q
(length d+1) and parent label code g, is ``cond[off[d] + ((j * A^(d+1) + q) * M^d + g) * M + k]``;
``safe`` (1 - step risk) likewise; the heuristic of a node at depth d with ego prefix e is
``heur[hoff[d] + e]``.
"""

from __future__ import annotations

import numba
import numpy as np

_jit = numba.njit(cache=True, error_model="numpy")
"""Compiled once and cached on disk (next to this file). Every division here is by a number the
code has checked to be positive, so numpy's error model (no zero-division checks) changes no
result and spares their branches (about a fifth of the compilation)."""

SOLVED, INFEASIBLE, BUDGET_EXHAUSTED = 0, 1, 2
STATUS = ("solved", "infeasible", "budget_exhausted")


@_jit
def scratch(n, m):
    """The buffers of one enumeration (``_enumerate``): the kept outcomes' probability products,
    no-near-collision products and labels (m^n of each), and the walk's label, product and safety
    per agent. A search allocates them once, not once per call."""
    size = m ** n
    return (np.empty(size), np.empty(size), np.empty((size, n), np.int64), np.empty(n, np.int64),
            np.empty(n + 1), np.empty(n + 1))


@_jit
def _enumerate(cond, safe, base, n_prefixes, n_parents, m, n, q, g, eps, buffers):
    """The joint outcomes of (node, action) that survive the epsilon pruning, in ``outcomes``'
    order: depth first over the agents (agent 0's label most significant), a partial joint outcome
    dropped, with all its continuations, where an agent's label has probability 0 or the product
    falls below eps. Writes each kept outcome's probability product, no-near-collision product and
    labels into ``buffers`` (``scratch``); returns their number. The products run agent by agent
    from 1.0."""
    kept_p, kept_s, kept_lab, label, prob, safety = buffers
    prob[0], safety[0], label[0] = 1.0, 1.0, -1
    count, j = 0, 0
    while j >= 0:
        label[j] += 1
        if label[j] >= m:
            j -= 1
            continue
        at = base + ((j * n_prefixes + q) * n_parents + g[j]) * m + label[j]
        c = cond[at]
        p = prob[j] * c
        if not (c > 0.0 and p >= eps):
            continue
        t = safety[j] * safe[at]
        if j == n - 1:
            kept_p[count], kept_s[count] = p, t
            for i in range(n):   # written out: a slice assignment costs a third of a search
                kept_lab[count, i] = label[i]
            count += 1
        else:
            prob[j + 1], safety[j + 1] = p, t
            j += 1
            label[j] = -1
    return count


@_jit
def _kept_outcomes(cond, safe, base, n_prefixes, n_parents, m, n, q, g, eps, buffers, pruned):
    """``_enumerate``, then the kept mass (summed left to right) and the running pruned mass as
    ``VehicleProblem.outcomes`` updates it (only where something is kept): (count, kept, pruned)."""
    count = _enumerate(cond, safe, base, n_prefixes, n_parents, m, n, q, g, eps, buffers)
    kept_p = buffers[0]
    kept = 0.0
    for i in range(count):
        kept += kept_p[i]
    if kept > 0.0 and 1.0 - kept > pruned:
        pruned = 1.0 - kept
    return count, kept, pruned


@_jit
def _leaf_sums(cond, safe, base, n_prefixes, n_parents, m, n, q, g, eps, h, buffers, pruned):
    count, kept, pruned = _kept_outcomes(cond, safe, base, n_prefixes, n_parents, m, n, q, g, eps, buffers, pruned)
    if not kept > 0.0:
        return 0, 1.0, 0.0, 0.0, pruned
    kept_p, kept_s = buffers[0], buffers[1]
    positive, total, weighted, value = 0, 0.0, 0.0, 0.0
    for i in range(count):
        p = kept_p[i] / kept
        if p > 0.0:
            positive += 1
            total += p
            weighted += p * (1.0 - kept_s[i])
            value += p * h
    missing = 1.0 - total
    return positive, (missing if missing > 0.0 else 0.0), weighted, value, pruned


@_jit
def leaf_sums(cond, safe, base, n_prefixes, n_parents, m, n, q, g, eps, h, pruned):
    """``VehicleProblem.terminal_outcome_sums`` of the node with label codes ``g`` (n ints) after ego
    prefix ``q`` at depth H - 1 (the step's block of the flat arrays starts at ``base``), h the
    children's heuristic. Returns (count, missing, sum p r, sum p h, pruned mass (the running
    maximum, from ``pruned``)), (0, 1, 0, 0, pruned) where no joint outcome is kept: ``outcomes``'
    enumeration and renormalisation, ``checked_outcomes``' dropping of zero probabilities, and the
    children's risks 1 - prod safe summed as ``risk`` would give them."""
    return _leaf_sums(cond, safe, base, n_prefixes, n_parents, m, n, q, g, eps, h, scratch(n, m), pruned)


def order_fits(n: int, num_actions: int, num_maneuvers: int, horizon: int) -> bool:
    """Whether the compiled RAO*'s node order code (``rao_star``) fits in an int64."""
    return (num_actions * num_maneuvers ** n + 1) ** max(horizon - 1, 0) < 2 ** 62


@_jit
def _combine(r, missing, weighted):
    x = r + (1.0 - r) * (missing + weighted)
    return x if x < 1.0 else 1.0


@_jit
def _grow(a, size):
    """``a`` (1-D) copied into a larger array (loops, not slices: a slice assignment costs numba
    about a second of compilation)."""
    out = np.empty(size, a.dtype)
    for i in range(len(a)):
        out[i] = a[i]
    return out


@_jit
def _grow_rows(a, size):
    """``a`` (2-D) copied into one with more rows."""
    out = np.empty((size, a.shape[1]), a.dtype)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            out[i, j] = a[i, j]
    return out


@_jit
def _heap_less(hr, ho, hc, a, b):
    if hr[a] != hr[b]:
        return hr[a] < hr[b]
    if ho[a] != ho[b]:
        return ho[a] < ho[b]
    return hc[a] < hc[b]


@_jit
def _heap_swap(hr, ho, hc, hn, a, b):
    hr[a], hr[b] = hr[b], hr[a]
    ho[a], ho[b] = ho[b], ho[a]
    hc[a], hc[b] = hc[b], hc[a]
    hn[a], hn[b] = hn[b], hn[a]


@_jit
def rao_star(cond, safe, off, heur, hoff, root_valid, costs, n, A, M, H, eps, delta, max_expansions, pruned):
    """RAO* (``rao_star._RaoStar``) on the vehicle problem's flat arrays.

    Returns (status, root action (-1: none), value, exec risk, expansions, evaluations, pruned mass
    (the running maximum, from ``pruned``), policy nodes (k, 2 + n) as (d, e, g...) and actions (k,)
    in ``_RaoStar.policy``'s order).

    The tree is held in arrays. Nodes (index i; the root is 0): depth, ego code e, label codes g
    (n,), parent edge (-1 at the root), prob (from the parent AND node), reach (product from the
    root), order (the ``(action index, outcome slot)`` path as one integer, each level a digit
    1 + index * S + slot in base B = A * S + 1, S = M^n, the first level most significant and absent
    levels 0, so that integer order is the tuples' lexicographic order; ``order_fits`` says when it
    fits in an int64), risk r(b), value, er, flags terminal / expanded / dead, the first and number
    of its surviving edges (contiguous), best edge (-1: none). Edges: parent node, index in the
    node's actions, action, cost, missing mass, first child and number of children (contiguous; 0
    with ``leaf``: every outcome terminal and summed at expansion), the leaf sums. The heap holds
    (-reach, order, push counter, node) as ``_RaoStar``'s does; a discarded action's children are
    counted as evaluated and their slots reused."""
    S = M ** n
    B = A * S + 1
    place = np.empty(H + 1, np.int64)   # B^(H-2-l): the weight of order level l (levels 0..H-2)
    for level in range(H + 1):
        place[level] = B ** max(H - 2 - level, 0)
    cap = 64
    nd = np.zeros(cap, np.int64)
    ne = np.zeros(cap, np.int64)
    ng = np.zeros((cap, n), np.int64)
    npar = np.zeros(cap, np.int64)
    nprob = np.zeros(cap)
    nreach = np.zeros(cap)
    norder = np.zeros(cap, np.int64)
    nrisk = np.zeros(cap)
    nvalue = np.zeros(cap)
    ner = np.zeros(cap)
    nterm = np.zeros(cap, np.bool_)
    nexp = np.zeros(cap, np.bool_)
    ndead = np.zeros(cap, np.bool_)
    nedge0 = np.zeros(cap, np.int64)
    nedges = np.zeros(cap, np.int64)
    nbest = np.full(cap, -1, np.int64)
    ecap = 64
    epar = np.zeros(ecap, np.int64)
    eindex = np.zeros(ecap, np.int64)
    eaction = np.zeros(ecap, np.int64)
    ecost = np.zeros(ecap)
    emiss = np.zeros(ecap)
    echild0 = np.zeros(ecap, np.int64)
    enchild = np.zeros(ecap, np.int64)
    eleaf = np.zeros(ecap, np.bool_)
    elw = np.zeros(ecap)
    elv = np.zeros(ecap)
    hcap = 64
    hr = np.zeros(hcap)
    ho = np.zeros(hcap, np.int64)
    hc = np.zeros(hcap, np.int64)
    hn = np.zeros(hcap, np.int64)
    hsize = 0
    pushes = 0
    buffers = scratch(n, M)
    kept_p, kept_s, kept_lab = buffers[0], buffers[1], buffers[2]
    actions = np.empty(A, np.int64)
    path = np.empty(H + 1, np.int64)
    bounds = np.empty(H + 1)
    stack = np.empty(16, np.int64)

    # the root
    nd[0], ne[0], npar[0], nprob[0], nreach[0], norder[0] = 0, 0, -1, 1.0, 1.0, 0
    nrisk[0], nvalue[0], ner[0], nterm[0] = 0.0, heur[hoff[0]], 0.0, H <= 0
    count, ecount = 1, 0
    expansions, evaluations = 0, 1
    status = -1
    # push the root
    pushes += 1
    hr[0], ho[0], hc[0], hn[0] = -1.0, 0, pushes, 0
    hsize = 1

    while hsize > 0:
        # pop the least entry
        node = hn[0]
        hsize -= 1
        if hsize > 0:
            _heap_swap(hr, ho, hc, hn, 0, hsize)
            i = 0
            while True:
                left, right, least = 2 * i + 1, 2 * i + 2, i
                if left < hsize and _heap_less(hr, ho, hc, left, least):
                    least = left
                if right < hsize and _heap_less(hr, ho, hc, right, least):
                    least = right
                if least == i:
                    break
                _heap_swap(hr, ho, hc, hn, i, least)
                i = least
        if nexp[node] or nterm[node]:
            continue
        on_policy, x = True, node
        while npar[x] >= 0:
            ed = npar[x]
            if nbest[epar[ed]] != ed:
                on_policy = False
                break
            x = epar[ed]
        if not on_policy:
            continue
        if expansions >= max_expansions:
            status = BUDGET_EXHAUSTED
            break

        # the path from the root and its risk bounds (_RaoStar._path_bounds)
        length, x = 1, node
        path[0] = node
        while npar[x] >= 0:
            x = epar[npar[x]]
            path[length] = x
            length += 1
        for k in range(length // 2):
            path[k], path[length - 1 - k] = path[length - 1 - k], path[k]
        bounds[0] = delta
        for k in range(1, length):
            bound, child = bounds[k - 1], path[k]
            ed = npar[child]
            if bound >= 1.0:
                bounds[k] = 1.0
                continue
            parent_risk = nrisk[epar[ed]]
            if parent_risk >= 1.0:
                bounds[k] = -np.inf
                continue
            available = (bound - parent_risk) / (1.0 - parent_risk)
            s = 0.0
            for c in range(echild0[ed], echild0[ed] + enchild[ed]):
                if c != child:
                    s += nprob[c] * ner[c]
            siblings = emiss[ed] + s
            b = (available - siblings) / nprob[child]
            bounds[k] = b if b < 1.0 else 1.0
        bound = bounds[length - 1]

        # expand (_RaoStar._expand)
        expansions += 1
        d, e = nd[node], ne[node]
        num_actions = 0
        for a in range(A):
            if d > 0 or root_valid[a]:
                actions[num_actions] = a
                num_actions += 1
        if num_actions == 0:
            nterm[node] = True
            continue
        nexp[node] = True
        if ecount + num_actions > ecap:
            ecap = 2 * (ecount + num_actions)
            epar, eindex, eaction = _grow(epar, ecap), _grow(eindex, ecap), _grow(eaction, ecap)
            ecost, emiss, echild0 = _grow(ecost, ecap), _grow(emiss, ecap), _grow(echild0, ecap)
            enchild, eleaf, elw, elv = _grow(enchild, ecap), _grow(eleaf, ecap), _grow(elw, ecap), _grow(elv, ecap)
        nedge0[node], nedges[node] = ecount, 0
        n_prefixes, n_parents = A ** (d + 1), M ** d
        for index in range(num_actions):
            action = actions[index]
            q = e * A + action
            ed = ecount
            epar[ed], eindex[ed], eaction[ed], ecost[ed] = node, index, action, costs[action]
            if d + 1 >= H:
                got, missing, weighted, value, pruned = _leaf_sums(
                    cond, safe, off[d], n_prefixes, n_parents, M, n, q, ng[node], eps, heur[hoff[d + 1] + q], buffers,
                    pruned)
                evaluations += got
                eleaf[ed], elw[ed], elv[ed], echild0[ed], enchild[ed] = True, weighted, value, count, 0
            else:
                got, kept, pruned = _kept_outcomes(cond, safe, off[d], n_prefixes, n_parents, M, n, q, ng[node], eps,
                                                   buffers, pruned)
                if count + got > cap:
                    cap = 2 * (count + got)
                    nd, ne, ng, npar = _grow(nd, cap), _grow(ne, cap), _grow_rows(ng, cap), _grow(npar, cap)
                    nprob, nreach, norder = _grow(nprob, cap), _grow(nreach, cap), _grow(norder, cap)
                    nrisk, nvalue, ner = _grow(nrisk, cap), _grow(nvalue, cap), _grow(ner, cap)
                    nterm, nexp, ndead = _grow(nterm, cap), _grow(nexp, cap), _grow(ndead, cap)
                    nedge0, nedges, nbest = _grow(nedge0, cap), _grow(nedges, cap), _grow(nbest, cap)
                first, total, weighted = count, 0.0, 0.0
                if kept > 0.0:
                    h = heur[hoff[d + 1] + q]
                    slot = 0
                    for i in range(got):
                        p = kept_p[i] / kept
                        if not p > 0.0:
                            continue
                        c = count
                        count += 1
                        nd[c], ne[c], npar[c], nprob[c] = d + 1, q, ed, p
                        nreach[c] = nreach[node] * p
                        norder[c] = norder[node] + (1 + index * S + slot) * place[d]
                        for j in range(n):
                            ng[c, j] = ng[node, j] * M + kept_lab[i, j]
                        nrisk[c] = 1.0 - kept_s[i]
                        nvalue[c], ner[c] = h, nrisk[c]
                        nterm[c], nexp[c], ndead[c] = d + 1 >= H, False, False
                        nedges[c], nbest[c] = 0, -1
                        total += p
                        slot += 1
                    for c in range(first, count):
                        weighted += nprob[c] * ner[c]
                missing = 1.0 - total
                if not missing > 0.0:
                    missing = 0.0
                evaluations += count - first
                eleaf[ed], echild0[ed], enchild[ed] = False, first, count - first
            emiss[ed] = missing
            if _combine(nrisk[node], missing, weighted) <= bound:
                nedges[node] += 1
                ecount += 1
            elif not eleaf[ed]:
                count = echild0[ed]   # a discarded action's children are never reached

        # back up the node and its ancestors, bottom up (_RaoStar._backup)
        for k in range(length - 1, -1, -1):
            x, bound = path[k], bounds[k]
            best, key0, key1, key2 = -1, 0.0, 0.0, 0
            for ed in range(nedge0[x], nedge0[x] + nedges[x]):
                if eleaf[ed]:
                    weighted, value = elw[ed], elv[ed]
                else:
                    weighted = value = 0.0
                    dead = False
                    for c in range(echild0[ed], echild0[ed] + enchild[ed]):
                        if ndead[c]:
                            dead = True
                            break
                        weighted += nprob[c] * ner[c]
                        value += nprob[c] * nvalue[c]
                    if dead:
                        continue
                er = _combine(nrisk[x], emiss[ed], weighted)
                if er > bound:
                    continue
                k0 = ecost[ed] + value
                if best < 0 or k0 < key0 or (k0 == key0 and (er < key1 or (er == key1 and eindex[ed] < key2))):
                    best, key0, key1, key2 = ed, k0, er, eindex[ed]
            if best < 0:
                ndead[x], nvalue[x], ner[x], nbest[x] = True, np.inf, 1.0, -1
                continue
            nvalue[x], ner[x] = key0, key1
            if best == nbest[x]:
                continue
            nbest[x] = best
            # push the new best partial policy's fringe (_RaoStar._push_fringe)
            top = 1
            stack[0] = best
            while top > 0:
                top -= 1
                ed = stack[top]
                for c in range(echild0[ed], echild0[ed] + enchild[ed]):
                    if nterm[c]:
                        continue
                    if not nexp[c]:
                        if hsize == hcap:
                            hcap *= 2
                            hr, ho, hc, hn = _grow(hr, hcap), _grow(ho, hcap), _grow(hc, hcap), _grow(hn, hcap)
                        pushes += 1
                        i = hsize
                        hr[i], ho[i], hc[i], hn[i] = -nreach[c], norder[c], pushes, c
                        hsize += 1
                        while i > 0 and _heap_less(hr, ho, hc, i, (i - 1) // 2):
                            _heap_swap(hr, ho, hc, hn, i, (i - 1) // 2)
                            i = (i - 1) // 2
                    elif nbest[c] >= 0:
                        if top == len(stack):
                            stack = _grow(stack, 2 * top)
                        stack[top] = nbest[c]
                        top += 1
        if ndead[0]:
            status = INFEASIBLE
            break

    if status < 0:
        status = INFEASIBLE if ndead[0] or ner[0] > delta else SOLVED
    k = 0
    pol_nodes = np.empty((0, 2 + n), np.int64)
    pol_actions = np.empty(0, np.int64)
    root_action = -1
    if status == SOLVED:
        root_action = eaction[nbest[0]] if nbest[0] >= 0 else -1
        pol_nodes = np.empty((count, 2 + n), np.int64)
        pol_actions = np.empty(count, np.int64)
        todo = np.empty(count, np.int64)
        todo[0], top = 0, 1
        while top > 0:
            top -= 1
            x = todo[top]
            ed = nbest[x]
            if ed < 0:
                continue
            pol_nodes[k, 0], pol_nodes[k, 1] = nd[x], ne[x]
            for j in range(n):
                pol_nodes[k, 2 + j] = ng[x, j]
            pol_actions[k] = eaction[ed]
            k += 1
            for c in range(echild0[ed] + enchild[ed] - 1, echild0[ed] - 1, -1):
                todo[top] = c
                top += 1
    return (status, root_action, nvalue[0], ner[0], expansions, evaluations, pruned,
            pol_nodes[:k], pol_actions[:k])


@_jit
def safest(cond, safe, off, heur, hoff, root_valid, costs, n, A, M, H, eps, pruned):
    """``problem.safest_action`` on the vehicle problem's flat arrays: (action (-1: none), execution
    risk, expected cost, pruned mass (the running maximum, from ``pruned``)).

    Its walk, depth first, with one frame per depth (a stack rather than recursion: numba's cache
    cannot hold recursive functions): frame k is the node being walked at depth k, its ego code,
    labels and risk, the action it is at, that action's kept outcomes and the next one to walk, the
    sums over the outcomes walked so far, and its safest and cheapest (cost, action) so far."""
    S = M ** n
    fe = np.zeros(H, np.int64)
    fg = np.zeros((H, n), np.int64)
    fr = np.zeros(H)
    fa = np.zeros(H, np.int64)
    fq = np.zeros(H, np.int64)
    fgot = np.zeros(H, np.int64)
    fi = np.zeros(H, np.int64)
    fkept = np.zeros(H)
    fp = np.zeros((H, S))
    fs = np.zeros((H, S))
    flab = np.zeros((H, S, n), np.int64)
    fw, fv, fvc, ftot, fmiss = np.zeros(H), np.zeros(H), np.zeros(H), np.zeros(H), np.zeros(H)
    s_er, s_cost, s_act = np.zeros(H), np.zeros(H), np.zeros(H, np.int64)
    c_cost, c_act = np.zeros(H), np.zeros(H, np.int64)
    fany = np.zeros(H, np.bool_)
    buffers = scratch(n, M)   # depth H - 1's outcomes; the frames keep those above it
    # a walked child's result, handed to its parent frame
    r_er, r_cost, r_cheapest = 0.0, 0.0, 0.0
    k = 0
    fa[0], fany[0] = -1, False
    s_er[0], s_cost[0], s_act[0], c_cost[0], c_act[0] = np.inf, np.inf, -1, np.inf, -1
    returned = False
    while True:
        if returned:
            # the child just walked was outcome fi[k] of frame k's current action
            p = fp[k, fi[k]] / fkept[k]
            fw[k] += p * r_er
            fv[k] += p * r_cost
            fvc[k] += p * r_cheapest
            fi[k] += 1
            returned = False
        d = k
        if fa[k] >= 0 and fi[k] < fgot[k]:
            # the next kept outcome of the current action: walk it
            i = fi[k]
            p = fp[k, i] / fkept[k]
            if not p > 0.0:
                fi[k] += 1
                continue
            ftot[k] += p
            c = k + 1
            fe[c], fr[c] = fq[k], 1.0 - fs[k, i]
            for j in range(n):
                fg[c, j] = fg[k, j] * M + flab[k, i, j]
            fa[c], fany[c] = -1, False
            s_er[c], s_cost[c], s_act[c], c_cost[c], c_act[c] = np.inf, np.inf, -1, np.inf, -1
            k = c
            continue
        if fa[k] >= 0:
            # the current action's outcomes are all walked (or it was summed): compare it
            missing = fmiss[k]  # summed at depth H - 1 (fgot < 0)
            if fgot[k] >= 0:
                missing = 1.0 - ftot[k]
                if not missing > 0.0:
                    missing = 0.0
            cost = costs[fa[k]]
            er = _combine(fr[k], missing, fw[k])
            if er < s_er[k] or (er == s_er[k] and cost + fv[k] < s_cost[k]):
                s_er[k], s_cost[k], s_act[k] = er, cost + fv[k], fa[k]
            if cost + fvc[k] < c_cost[k]:
                c_cost[k], c_act[k] = cost + fvc[k], fa[k]
        # the next action
        fa[k] += 1
        while fa[k] < A and d == 0 and not root_valid[fa[k]]:
            fa[k] += 1
        if fa[k] < A:
            fany[k] = True
            q = fe[k] * A + fa[k]
            fq[k] = q
            fw[k] = fv[k] = fvc[k] = ftot[k] = 0.0
            fi[k] = 0
            if d + 1 >= H:
                _, missing, weighted, value, pruned = _leaf_sums(
                    cond, safe, off[d], A ** (d + 1), M ** d, M, n, q, fg[k], eps, heur[hoff[d + 1] + q], buffers,
                    pruned)
                fw[k], fv[k], fvc[k] = weighted, value, value
                fgot[k], fmiss[k] = -1, missing
            else:
                got, kept, pruned = _kept_outcomes(cond, safe, off[d], A ** (d + 1), M ** d, M, n, q, fg[k], eps,
                                                   (fp[k], fs[k], flab[k], buffers[3], buffers[4], buffers[5]), pruned)
                if kept > 0.0:
                    fgot[k], fkept[k] = got, kept
                else:
                    fgot[k], fkept[k] = 0, 1.0
            continue
        # every action done: this node's result
        if not fany[k]:
            h = heur[hoff[d] + fe[k]]
            r_er, r_cost, r_cheapest, action = fr[k], h, h, -1
        else:
            if s_er[k] >= 1.0:
                s_er[k], s_cost[k], s_act[k] = 1.0, c_cost[k], c_act[k]
            r_er, r_cost, r_cheapest, action = s_er[k], s_cost[k], c_cost[k], s_act[k]
        if k == 0:
            return action, r_er, r_cost, pruned
        k -= 1
        returned = True
