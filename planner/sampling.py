"""Seeded random feasible plans of a 2D problem (issue 5: global exploration).

The simulated peak wall force is rugged in the bends: ``jsnake bench plan-study``
(bench/plan_study.md) measured on S-Sharp that 17 % of random *feasible* plans beat the
0.5 x naive target which the NLP's trust-region refinement from the search path and the
centre line did not reach (its plan: 0.65 x); the best random plans lie in a basin the
local refinement does not see (another cycle partition and a counter-bend at the first
joint).  :func:`sample_feasible_plans` draws such plans cheaply so that the discrete
choice by simulation (:func:`planner.optimize.choose_by_simulation`) can weigh a few of
them against the NLP's candidates.

A plan is a cycle partition (parts of at most ``max_len`` slots) with one signed bend per
cycle (the joints a cycle steers share one tendon command), built cycle by cycle, many
chains in lockstep (numpy batches): the bends on a grid within the bend limit that pass
a coarse clearance screen (signed distance at both ends and the middle of each new
segment's axis) are the candidates; one is drawn uniformly and jittered within half a
grid step, and kept when the exact capsule clearance of the new segments (the one
:func:`planner.optimize.verify_plan` computes, ``geometry.segment_clearance``) keeps the
margin and, for the last cycle, the tip lies within the NLP's bound (``TIP_FRACTION`` x
the goal tolerance); a chain with no candidate left is dropped.  Every returned plan
passes :func:`planner.optimize.verify_plan`.  Deterministic for a given seed.  The
distribution is the one ``jsnake bench plan-study`` measured (uniform among the feasible
bends per cycle, partitions by :func:`random_partition`), with a 1 deg grid instead of
0.5 deg.
"""

from __future__ import annotations

import math

import numpy as np


def _composition_counts(n: int, max_len: int) -> list:
    """c[m] = number of compositions of m into parts 1..max_len (Python ints), m = 0..n."""
    c = [1] + [0] * n
    for m in range(1, n + 1):
        c[m] = sum(c[m - k] for k in range(1, min(max_len, m) + 1))
    return c


def _unrank_composition(idx: int, n: int, max_len: int, c: list) -> tuple:
    """The composition of rank ``idx`` in :func:`planner.optimize.all_partitions`'
    order (lexicographic, parts ascending first), without enumerating them."""
    parts, rem = [], n
    while rem:
        for k in range(1, min(max_len, rem) + 1):
            if idx < c[rem - k]:
                parts.append(k)
                rem -= k
                break
            idx -= c[rem - k]
    return tuple(parts)


def random_partition(rng, n: int, max_len: int) -> tuple:
    """A composition of ``n`` with parts <= ``max_len``: half the draws uniform over all
    such compositions (unranked from a uniform index: the same draw as indexing
    ``all_partitions``, whose count grows exponentially with n), half with a new cycle
    at each slot with probability 0.6 (more short cycles) -- the mixture ``jsnake bench
    plan-study`` measured."""
    if rng.random() < 0.5:
        c = _composition_counts(n, max_len)
        total = c[n]
        idx = (int(rng.integers(total)) if total < 2 ** 62
               else min(int(rng.random() * total), total - 1))
        return _unrank_composition(idx, n, max_len, c)
    parts, k = [], 1
    for _ in range(n - 1):
        if k < max_len and rng.random() >= 0.6:
            k += 1
        else:
            parts.append(k)
            k = 1
    parts.append(k)
    return tuple(parts)


def _windows(problem, rows, starts, lens, coarse: bool):
    """Min clearance (m) of segments starts[r]..starts[r]+lens[r]-1 of each row r of
    ``rows`` (R, n) signed bends (rad); ``coarse``: 3 signed-distance samples per axis
    (an overestimate: a screen, never the acceptance test), else geometry's exact
    ``segment_clearance``.  Segment i depends on bends 0..i only.  Returns ((R,)
    clearance m, (R, 3) tip m)."""
    from . import geometry
    from .optimize import chain_fk
    R, n = rows.shape
    W = int(max(lens)) if len(lens) else 1
    fk = chain_fk(problem, rows)
    seg = np.minimum(starts[:, None] + np.arange(W)[None, :], n - 1)          # (R, W)
    use = np.arange(W)[None, :] < lens[:, None]
    prox = fk.poles[np.arange(R)[:, None], seg, 0, :].reshape(-1, 3)
    dist = fk.poles[np.arange(R)[:, None], seg, 1, :].reshape(-1, 3)
    u = use.ravel()
    clr = np.full(R * W, np.inf)
    if coarse:
        t = np.linspace(0.0, 1.0, 3)
        pts = prox[u, None, :] + t[None, :, None] * (dist[u] - prox[u])[:, None, :]
        sd = np.asarray(geometry.prepare(problem).signed_distance(pts.reshape(-1, 3)))
        clr[u] = sd.reshape(-1, len(t)).min(axis=1) - problem.robot.radius
    else:
        clr[u] = np.asarray(geometry.segment_clearance(problem, prox[u], dist[u],
                                                       problem.robot.radius))
    return clr.reshape(R, W).min(axis=1), fk.tip


def _sample_batch(problem, parts, rng, grid, step, tries: int = 3, work=None) -> list:
    """Random feasible bends for each partition of ``parts`` (B chains in lockstep,
    cycle by cycle): per chain and cycle the grid bends passing the coarse screen are
    candidates; one is drawn uniformly, jittered within half a grid step and kept when
    the exact clearance (and for the last cycle the NLP's tip bound) holds, else the
    un-jittered value, else another draw (``tries`` in all); a chain with none left
    dies.  ``work``: a one-element list that accumulates the slot-rows screened (rows x
    path slots, the cost measure of :func:`sample_feasible_plans`).  Returns a list
    (B,) of (n,) bends or None."""
    from .optimize import TIP_FRACTION
    lim = problem.bend_limit
    n = sum(parts[0])
    B, G = len(parts), len(grid)
    goal = np.asarray(problem.goal.position, float)
    tip_max = TIP_FRACTION * problem.goal.tolerance
    starts = [np.cumsum((0,) + tuple(p)) for p in parts]
    bends = np.zeros((B, n))
    lvl = np.zeros(B, int)
    alive = np.ones(B, bool)
    done = np.zeros(B, bool)
    while True:
        A = np.flatnonzero(alive & ~done)
        if A.size == 0:
            break
        j = np.array([starts[a][lvl[a]] for a in A])
        k = np.array([parts[a][lvl[a]] for a in A])
        last = j + k == n
        rows = np.repeat(bends[A], G, axis=0)
        if work is not None:
            work[0] += rows.shape[0] * n          # slot-rows screened (cost measure)
        cols = np.arange(n)[None, :]
        blk = ((cols >= np.repeat(j, G)[:, None]) & (cols < np.repeat(j + k, G)[:, None]))
        rows = np.where(blk, np.tile(grid, A.size)[:, None], rows)
        clr, tip = _windows(problem, rows, np.repeat(j, G), np.repeat(k, G), coarse=True)
        good = (clr >= problem.margin).reshape(A.size, G)
        tip_ok = (np.linalg.norm(tip - goal, axis=-1) <= tip_max).reshape(A.size, G)
        good &= tip_ok | ~last[:, None]
        pending = np.ones(A.size, bool)
        for t in range(tries):
            idx = np.flatnonzero(pending & good.any(axis=1))
            if idx.size == 0:
                break
            pick = np.array([rng.choice(np.flatnonzero(good[i])) for i in idx])
            good[idx, pick] = False           # not drawn again
            for jit in ((True, False) if t == 0 else (False,)):
                sub = idx[pending[idx]]
                if sub.size == 0:
                    break
                v = grid[pick[np.searchsorted(idx, sub)]]
                if jit:
                    v = np.clip(v + rng.uniform(-0.5, 0.5, v.size) * step, -lim, lim)
                test = bends[A[sub]].copy()
                m = (cols >= j[sub, None]) & (cols < (j + k)[sub, None])
                test = np.where(m, v[:, None], test)
                c2, tip2 = _windows(problem, test, j[sub], k[sub], coarse=False)
                ok = c2 >= problem.margin
                ok &= ~last[sub] | (np.linalg.norm(tip2 - goal, axis=-1) <= tip_max)
                bends[A[sub[ok]]] = test[ok]
                pending[sub[ok]] = False
        alive[A[pending]] = False
        moved = A[~pending]
        lvl[moved] += 1
        done[moved] |= last[~pending]
    return [bends[b].copy() if (alive[b] and done[b]) else None for b in range(B)]


def sample_feasible_plans(problem, count: int, *, seed: int = 0, max_len: int = 4,
                          grid_deg: float = 1.0, max_chains: int | None = None,
                          n: int | None = None, batch: int = 32,
                          max_cost: float = 6e6, give_up: int = 256) -> list:
    """``count`` seeded random feasible plans of a 2D problem: list of (partition,
    per-slot signed bends (n,) rad), each passing :func:`planner.optimize.verify_plan`
    and the NLP's tip bound (module docstring).  Chains are drawn ``batch`` at a time
    (partitions by :func:`random_partition`); fewer plans when ``max_chains`` (default
    100 x count + 200) chains were drawn, when the screening cost (slot-rows screened x
    channel pieces; the signed distance costs one evaluation per piece) reached
    ``max_cost`` (default 6e6: 1.6 x what 16 plans cost on the most expensive paper
    channel, S-Sharp 3.8e6; a 25-slot serpentine polyline channel stops after ~100
    chains, ~2 s), or when the first ``give_up`` chains gave none (deterministic
    budgets: a wall-clock limit would make plans depend on the machine).  ``n``: path
    slots (default: the robot's segment count)."""
    from .optimize import verify_plan
    if problem.dim != 2 or count <= 0:
        return []
    n = int(n or problem.robot.segment_count)
    rng = np.random.default_rng(seed)
    lim = problem.bend_limit
    step = math.radians(grid_deg)
    grid = np.arange(-lim, lim + 1e-12, step)
    out: list = []
    drawn = 0
    cap = int(max_chains or 100 * count + 200)
    from . import geometry
    pieces = max(len(geometry.prepare(problem).pieces), 1)
    work = [0]
    while len(out) < count and drawn < cap and work[0] * pieces < max_cost:
        if drawn >= give_up and not out:
            break
        parts = [random_partition(rng, n, max_len) for _ in range(min(batch, cap - drawn))]
        drawn += len(parts)
        for part, b in zip(parts, _sample_batch(problem, parts, rng, grid, step, work=work),
                           strict=True):
            if b is not None and len(out) < count and not verify_plan(problem, b)["violations"]:
                out.append((part, b))
    STATS.update(work=work[0], cost=work[0] * pieces, chains=drawn, plans=len(out))
    return out


#: the last :func:`sample_feasible_plans` call: slot-rows screened, chains, plans
STATS: dict = {}
