"""Quasi-static wall-force model of FJM-assisted and tendon-only FTL operation.

Public API (SI units; see docs/mechanics.md for every term and its source)
-------------------------------------------------------------------------
``MechanicsParams``, ``load_params(path=None)``
    Frozen parameter set, loaded from the versioned package file
    ``planner/data/mechanics_params.json`` (``jsnake calibrate`` writes it).

``simulate(problem, bends, directions, cycles=None, mode="fjm", strategy="ES1",
params=None, env=None, record_rects=True) -> Prediction``
    Every state of an FTL execution (release, advance sub-steps, steer, jam, slack,
    release/extend/jam of the other FJMs; tendon-only: advance + steer).
    ``bends`` (n,) rad >= 0 and ``directions`` (n,) rad per path slot (2D: 0 = left,
    pi = right, docs/conventions.md); ``cycles``: list of ``planner.schedule.Cycle``
    (segments, bend, direction, fjm_order); ``None`` = one segment per cycle steered to
    the path bend with the FJM order of ``strategy`` (``strategy_order``); given cycles,
    each cycle's (bend, direction) is the tendon command for its new joints and the path
    bends are the plan the metrics compare against.  ``mode`` "fjm" | "tdcr".
    ``problem`` may be None if ``env`` (an :class:`Env`) and the robot spec are given via
    ``spec=``.  3D problems raise BadInputError (the model is planar).

``Prediction`` (frozen): ``status`` ("ok" | "unconverged"), ``mode``, ``strategy``,
    ``forces`` {checkpoint: {"phase1".."phase3": N | 0.0 | None}} (Table II shape),
    ``steps`` (tuple of per-state records: kind, cycle, tip arc length, phase, duration,
    joint angles, points, per-ring per-segment forces), ``metrics`` {"lambda_ftl",
    "shape_deviation_pct", "tip_error_m", "peak_wall_force_n", "mean_wall_force_n"},
    ``diagnostics`` dict; ``to_json()`` gives the DESIGN.md shape (``forces_mN``, ``mode``,
    ``strategy``, ``metrics``, ``status``).

``strategy_order(strategy, n_fjm=4) -> tuple``: ES1 = (1, 2, 3, 4), ES2 = (2, 3, 4, 1), ...
    (the first FJM goes forward, the rest follow in increasing azimuth = clockwise seen
    from the actuator, Sec. V-B).

``cycles_from_path(bends, directions, strategy="ES1", segments=1) -> list[Cycle]``.

CasADi-facing (for the optimiser; exact derivatives, no callbacks) -- see
:mod:`planner.mechanics.surrogate`:

``casadi_force_terms(problem, signed_bends, mode="fjm", params=None, stages=None,
env=None, spec=None) -> ForceTerms``
    ``signed_bends``: CasADi MX/SX column (n,) of per-slot signed bends (rad).  For each
    stage (deployed length m = 1..n by default) the equilibrium of the chain whose FJMs
    were jammed at the (steer-error-scaled) planned bends, against the walls, is solved by
    a CasADi Newton rootfinder (implicit-function derivatives), plus the offset/bend
    friction of extending an FJM through the bent joints.  ``ForceTerms`` has MX
    expressions ``stage_peak`` (n_stages,) N (smooth max of contact forces per stage),
    ``peak`` N (smooth max over stages), ``mean`` N (mean contact force),
    ``friction`` N (total FJM extension friction); the wall/ring assignment is an MX
    parameter ``parameters`` with numeric value ``parameter_values`` (pass it as the
    NLP's ``p``), renewed by ``assign(bends_value)`` between NLP solves; ``function()``
    returns ``Function(b, p) -> [peak, stage_peak, mean, friction]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import metrics as _metrics
from ..errors import BadInputError
from .env import Env, Ring
from .ftl import FtlSimulator, get_model
from .params import FITTED, MechanicsParams, load_params

STRATEGIES = ("ES1", "ES2", "ES3", "ES4")


def strategy_order(strategy: str, n_fjm: int = 4) -> tuple:
    """FJM order of extension strategy ``ES<k>``: k first, then k+1, ... (mod n_fjm)."""
    if not (isinstance(strategy, str) and strategy.upper().startswith("ES")
            and strategy[2:].isdigit() and 1 <= int(strategy[2:]) <= n_fjm):
        raise BadInputError(f"strategy must be one of ES1..ES{n_fjm}, not {strategy!r}.")
    k = int(strategy[2:])
    return tuple(((k - 1 + i) % n_fjm) + 1 for i in range(n_fjm))


def signed_from(bends, directions) -> np.ndarray:
    """2D signed bends (rad) from magnitudes and directions (0 left, pi right)."""
    b = np.asarray(bends, float)
    d = np.asarray(directions, float) if directions is not None else np.zeros_like(b)
    return b * np.cos(d)


def cycles_from_path(bends, directions=None, strategy: str = "ES1", segments: int = 1,
                     n_fjm: int = 4):
    """One cycle per ``segments`` slots, each steered to the mean signed bend of its slots."""
    from ..schedule import Cycle
    sb = signed_from(bends, directions)
    order = strategy_order(strategy, n_fjm)
    out = []
    for i in range(0, len(sb), segments):
        seg = sb[i: i + segments]
        t = float(np.mean(seg))
        out.append(Cycle(segments=len(seg), bend=abs(t), direction=0.0 if t >= 0 else math.pi,
                         fjm_order=order))
    return out


@dataclass(frozen=True, eq=False)
class Prediction:
    """Result of :func:`simulate` (see module docstring)."""

    status: str
    mode: str
    strategy: str | None
    forces: dict
    steps: tuple
    metrics: dict
    diagnostics: dict = field(default_factory=dict)

    def forces_mn(self) -> dict:
        return _metrics.table_to_mn(self.forces)

    def to_json(self) -> dict:
        m = {k: (None if (isinstance(v, float) and not math.isfinite(v)) else v)
             for k, v in self.metrics.items()}
        return {"status": self.status, "mode": self.mode, "strategy": self.strategy,
                "forces_mN": self.forces_mn(), "metrics": m,
                "diagnostics": {k: v for k, v in self.diagnostics.items()
                                if isinstance(v, (int, float, str, bool, list, type(None)))}}


def reference_env(spec, signed_bends, radius: float = 0.010, ring_s=None, gravity=None,
                  ring_names=("bottom", "middle", "top")) -> Env:
    """In-memory planar tube around the chain traced by ``signed_bends`` (the paper's
    channels: the centre line is the body at the designed bends); rings at route arc
    lengths ``ring_s`` (default: the middle of the first, middle and last slots)."""
    n = len(signed_bends)
    model = get_model(spec, n, 0, MechanicsParams())
    p = model.empty_params()
    sl = model.sl
    p[sl["seg_on"]] = 1.0
    z = np.concatenate([np.asarray(signed_bends, float), np.zeros(model.nz - n)])
    ev = model.evaluate(z, p)
    pts = [np.zeros(2)]
    for i in range(n):
        pts += [ev["pm"][i], ev["pp"][i]]
    pts = np.asarray(pts)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-12])
    L = spec.segment_length
    if ring_s is None:
        ring_s = (0.5 * L, 0.5 * n * L, (n - 0.5) * L)
    rings = [(nm, s, radius) for nm, s in zip(ring_names, ring_s, strict=False)]
    return Env.from_centreline(pts[keep], radius, rings=rings, entry=(0.0, 0.0, 0.0),
                               gravity=gravity)


def simulate(problem, bends, directions=None, cycles=None, mode: str = "fjm",
             strategy: str | None = "ES1", params: MechanicsParams | None = None, *,
             env: Env | None = None, spec=None, record_rects: bool = True,
             lambda_window: int = 4, simulator=None) -> Prediction:
    """Simulate an FTL execution and aggregate its forces (see module docstring).

    ``simulator``: optional factory with FtlSimulator's signature (default
    ``FtlSimulator``), e.g. a subclass that keeps per-cycle checkpoints
    (``planner.optimize.CheckpointedSimulation``); it must not change the physics.

    ``lambda_window``: lambda_FTL is measured over the last ``lambda_window`` segments
    of extension (the paper quotes it "after 4 segments extension", Sec. V-A).
    """
    if mode not in ("fjm", "tdcr"):
        raise BadInputError(f"mode must be 'fjm' or 'tdcr', not {mode!r}.")
    params = params or load_params()
    spec = spec or problem.robot
    if env is None:
        env = Env.from_problem(problem)
    sb = signed_from(bends, directions)
    if len(sb) < 1:
        raise BadInputError("the path has no slots: give at least one joint bend.")
    if cycles is None:
        cycles = cycles_from_path(sb, None, strategy or "ES1", 1, spec.fjm_count)
    total = sum(int(c.segments) for c in cycles)
    limit = min(len(sb), spec.segment_count)
    if total > limit or any(int(c.segments) < 1 for c in cycles):
        raise BadInputError(
            f"the cycles advance {total} segments in all; this path and robot allow 1.."
            f"{limit} (path slots {len(sb)}, robot segments {spec.segment_count}), each "
            "cycle at least 1. Fix the plan's cycles.")
    if mode == "fjm":
        for c in cycles:
            if sorted(c.fjm_order) != list(range(1, spec.fjm_count + 1)):
                raise BadInputError(
                    f"a cycle's fjm_order {tuple(c.fjm_order)} must be a permutation of "
                    f"1..{spec.fjm_count} in fjm mode.")
    if strategy is None and mode == "fjm":
        first = cycles[0].fjm_order[0]
        strategy = f"ES{first}"
    sim = (simulator or FtlSimulator)(spec, env, sb, cycles, mode, params,
                                      record_rects=record_rects)
    if getattr(problem, "paper", None):
        sim.tube_extra = params.paper_rig_clearance
    recs = sim.run()
    names = [r.name for r in env.rings]
    table = _metrics.force_table(names, recs, params.nt_threshold, n_phases=max(3, len(names)))
    # planned body for the metrics
    n_dep = int(round(sim.ell))
    model = sim.model
    p = sim.base_p.copy()
    p[model.sl["seg_on"]] = (np.arange(model.n) < n_dep).astype(float)
    zp = np.zeros(model.nz)
    zp[:n_dep] = sb[:n_dep]
    evp = model.evaluate(zp, p)
    planned = np.vstack([[env.entry[0], env.entry[1]], evp["pp"][:n_dep]])
    final = recs[-1]
    mets = {
        "shape_deviation_pct": _metrics.shape_deviation_pct(final.points, planned,
                                                            spec.length),
        "tip_error_m": _metrics.tip_error(final.points[-1], planned[-1]),
        "peak_wall_force_n": float(max(r.peak_force for r in recs)),
        "mean_wall_force_n": float(np.average([r.wall_force for r in recs],
                                              weights=[max(r.duration, 1e-6) for r in recs])),
    }
    lam = float("nan")
    if record_rects:
        start_ell = max(final.ell - lambda_window, 0.0)
        seq = [r.body_rects for r in recs if r.ell >= start_ell - 1e-9]
        lam = _metrics.lambda_ftl(seq, spec.diameter)
    mets["lambda_ftl"] = lam
    status = "ok" if sim.unconverged == 0 else "unconverged"
    diag = {"states": len(recs), "max_residual": sim.max_residual,
            "unconverged_states": sim.unconverged,
            "servo_unconverged": sim.servo_unconverged,
            "assignment_unsettled": sim.unsettled, "params_version": params.version,
            "segments_deployed": n_dep,
            "jam_history": [[(c, d, [float(x) for x in r]) for c, d, r in f.history]
                            for f in sim.fjms]}
    return Prediction(status, mode, strategy if mode == "fjm" else None, table, tuple(recs),
                      mets, diag)


def _lazy_surrogate(name):
    def f(*a, **k):
        from . import surrogate
        return getattr(surrogate, name)(*a, **k)
    f.__name__ = name
    f.__doc__ = f"See :func:`planner.mechanics.surrogate.{name}`."
    return f


casadi_force_terms = _lazy_surrogate("casadi_force_terms")

__all__ = ["MechanicsParams", "load_params", "FITTED", "Prediction", "simulate",
           "strategy_order", "cycles_from_path", "signed_from", "reference_env", "Env", "Ring",
           "casadi_force_terms", "STRATEGIES"]
