"""``jsnake bench plan-study``: how low can the S-Sharp peak wall force go under the
current mechanics model?  An optimiser-independent study (issue 5's force target).

The optimised S-Sharp plan reaches about 0.65 x the naive plan's peak; the target is
0.5 x.  This benchmark measures what is *achievable* under the current mechanics model,
independently of the NLP:

1. **Where the peak comes from**: the state (cycle, step kind), the contact (body
   segment and ring or wall sample) and the joint angles at the peak of the naive plan,
   of the optimised plan (``planner.optimize.optimize`` + ``choose_by_simulation``, as
   ``jsnake plan`` runs it) and of the best sampled plan (:func:`peak_location`).
2. **A seeded random sampler of feasible plans** (:func:`sample_plan`): a cycle
   partition (parts of at most ``max_cycle_segments`` slots), one signed bend per cycle
   (the joints a cycle steers share one tendon command, issue 5) within the bend limit,
   built cycle by cycle so that the new segments stay inside the channel by the margin,
   and accepted only if the whole chain passes :func:`feasible` -- the repo's own
   acceptance check :func:`planner.optimize.verify_plan` plus the NLP's own tip bound
   (``TIP_FRACTION`` x the goal tolerance), never a looser one -- with an FJM strategy
   ES1..ES4 drawn uniformly.  Every accepted plan is judged by the full simulation
   (``planner.mechanics.simulate``, the same call ``planner.optimize.predict`` makes).
3. **A local search** (:func:`local_search`) from the best samples: coordinate descent
   over the per-cycle bends (steps of 2, 1, 0.5, 0.25 deg, a move kept only if the plan
   stays feasible and the simulated peak falls), then merge/split moves on the
   partition and the four strategies.

Nothing here is tuned on C-Sharp or S-Gentle (their Table II rows are withheld): the
study runs on ``problems/s_sharp.toml``; ``--study-problem`` may name another problem
for evaluation only.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SUMMARY = "S-Sharp achievable peak force: feasible-plan sampler + local search (issue 5)"
ROOT = Path(__file__).resolve().parents[2]
_LAST: dict = {}

STRATEGIES = ("ES1", "ES2", "ES3", "ES4")
#: sampled competitors of the second optimiser row when planner.optimize.EXPLORE_SAMPLES
#: is 0 (off)
STUDY_EXPLORE = 16


# ----------------------------------------------------------------------------- plans
@dataclass(frozen=True)
class StudyPlan:
    """One candidate plan: ``partition`` (slots per cycle, sums to n), ``cycle_bends``
    (one signed bend per cycle, rad, > 0 = left) and ``strategy`` (ES1..ES4)."""

    partition: tuple
    cycle_bends: tuple
    strategy: str

    def slot_bends(self) -> np.ndarray:
        """(n,) signed per-slot bends (rad): each cycle's bend repeated over its slots."""
        return np.repeat(np.asarray(self.cycle_bends, float), self.partition)

    def key(self) -> tuple:
        return (self.partition, tuple(round(float(b), 12) for b in self.cycle_bends),
                self.strategy)


@dataclass(frozen=True)
class Evaluation:
    """A plan and its simulation: ``peak_n`` / ``mean_n`` (N, ``inf`` when the
    simulation could not run), ``status`` ("ok" | "unconverged" | "error: ..."),
    ``feasible`` (bool) and the feasibility ``check`` (dict of :func:`feasible`)."""

    plan: StudyPlan
    peak_n: float
    mean_n: float
    status: str
    check: dict = field(default_factory=dict)


def feasible(problem, signed_bends) -> dict:
    """The acceptance check of a 2D plan's per-slot signed bends (n,) rad.

    :func:`planner.optimize.verify_plan` (bend limit, every segment inside the free
    space by the margin, tip within the goal tolerance; the check the NLP's results must
    pass) plus the NLP's own tip bound, ``TIP_FRACTION`` x the tolerance.  Returns the
    verify_plan dict (``min_clearance_m``, ``tip_error_m``, ``max_bend_rad``,
    ``violations``) with ``ok`` (bool)."""
    from .. import optimize as opt
    v = opt.verify_plan(problem, np.asarray(signed_bends, float))
    v = {k: val for k, val in v.items() if k != "points"}
    tip_max = opt.TIP_FRACTION * problem.goal.tolerance
    if v["tip_error_m"] > tip_max + 1e-9:
        v["violations"] = list(v["violations"]) + [
            f"tip {v['tip_error_m'] * 1e3:.3f} mm beyond the NLP's bound "
            f"{tip_max * 1e3:.3f} mm"]
    v["ok"] = not v["violations"]
    return v


def _prefix_clearance(problem, signed_batch, upto: int, start: int = 0) -> np.ndarray:
    """Min clearance (m) of segments ``start``..``upto``-1 for a batch (B, n) of signed
    bends: the same capsule clearance :func:`planner.optimize.verify_plan` computes
    (geometry's ``segment_clearance`` of the FK poles; segment i depends on bends 0..i
    only).  Returns (B,)."""
    from .. import geometry
    from .. import optimize as opt
    b = np.asarray(signed_batch, float)
    B = b.shape[0]
    fk = opt.chain_fk(problem, b)                  # batched planar FK: poles (B, n, 2, 3)
    prox = fk.poles[:, start:upto, 0, :].reshape(-1, 3)
    dist = fk.poles[:, start:upto, 1, :].reshape(-1, 3)
    clr = np.asarray(geometry.segment_clearance(problem, prox, dist, problem.robot.radius))
    return clr.reshape(B, upto - start).min(axis=1)


def sample_plan(problem, rng, *, max_len: int = 4, grid_deg: float = 0.5,
                tries: int = 200) -> tuple:
    """A seeded random feasible plan (see the module docstring, item 2).

    Cycle by cycle: the signed bends on a ``grid_deg`` grid within the bend limit whose
    new segments keep the margin (the prefix clearance) are found, one is drawn
    uniformly and jittered within half a grid step (re-checked); a cycle with no
    feasible bend restarts the draw.  The whole chain must then pass :func:`feasible`.
    The last cycle's bends are also restricted to those that put the tip within the
    NLP's bound.  Returns ``(StudyPlan, draws)`` (draws = chains built until one was
    accepted), or ``(None, tries)`` when no draw was accepted."""
    from .. import optimize as opt
    from .. import sampling
    n = problem.robot.segment_count
    lim = problem.bend_limit
    grid = np.radians(np.arange(-math.degrees(lim), math.degrees(lim) + 1e-9, grid_deg))
    grid = grid[np.abs(grid) <= lim + 1e-12]
    margin = problem.margin
    goal = np.asarray(problem.goal.position, float)
    tip_max = opt.TIP_FRACTION * problem.goal.tolerance
    for t in range(1, tries + 1):
        part = sampling.random_partition(rng, n, max_len)
        bends = np.zeros(n)
        cyc = []
        j = 0
        ok = True
        for k in part:
            batch = np.repeat(bends[None, :], len(grid), axis=0)
            batch[:, j:j + k] = grid[:, None]
            good = _prefix_clearance(problem, batch, j + k, j) >= margin
            if j + k == n:      # the last cycle also places the tip: keep the NLP's bound
                tip = opt.chain_fk(problem, batch).tip
                good &= np.linalg.norm(tip - goal, axis=-1) <= tip_max
            if not good.any():
                ok = False
                break
            choice = grid[rng.choice(np.flatnonzero(good))]
            jit = float(np.clip(choice + rng.uniform(-0.5, 0.5) * math.radians(grid_deg),
                                -lim, lim))
            test = bends.copy()
            test[j:j + k] = jit
            if (_prefix_clearance(problem, test[None, :], j + k, j)[0] < margin
                    or (j + k == n and not feasible(problem, test)["ok"])):
                jit = float(choice)
            bends[j:j + k] = jit
            cyc.append(jit)
            j += k
        if not ok:
            continue
        if feasible(problem, bends)["ok"]:
            strat = STRATEGIES[int(rng.integers(4))]
            return StudyPlan(tuple(part), tuple(cyc), strat), t
    return None, tries


# ----------------------------------------------------------------------------- judge
class Judge:
    """The simulation as the judge: memoised ``planner.mechanics.simulate`` of
    :class:`StudyPlan` s (FJM mode, ``record_rects=False``), counting simulations and
    their CPU time (``time.process_time``)."""

    def __init__(self, problem, mode: str = "fjm"):
        self.problem = problem
        self.mode = mode
        self.memo: dict = {}
        self.simulations = 0
        self.cpu_s = 0.0

    def __call__(self, plan: StudyPlan, check: dict | None = None) -> Evaluation:
        key = plan.key()
        hit = self.memo.get(key)
        if hit is not None:
            return hit
        from .. import mechanics
        from .. import optimize as opt
        check = check if check is not None else feasible(self.problem, plan.slot_bends())
        if not check["ok"]:
            ev = Evaluation(plan, math.inf, math.inf, "infeasible", check)
            self.memo[key] = ev
            return ev
        sb = plan.slot_bends()
        th, g = opt.split_bends(sb, 2)
        order = (mechanics.strategy_order(plan.strategy, self.problem.robot.fjm_count)
                 if self.mode == "fjm" else ())
        cycles = opt.cycles_from_bends(sb, plan.partition, 2, order)
        t0 = time.process_time()
        try:
            pred = mechanics.simulate(self.problem, th, g, cycles, mode=self.mode,
                                      strategy=plan.strategy, record_rects=False)
            peak = float(pred.metrics["peak_wall_force_n"])
            mean = float(pred.metrics["mean_wall_force_n"])
            status = pred.status
        except Exception as exc:  # noqa: BLE001 - a failed simulation is a result
            peak = mean = math.inf
            status = f"error: {type(exc).__name__}: {exc}"
        self.cpu_s += time.process_time() - t0
        self.simulations += 1
        ev = Evaluation(plan, peak, mean, status, check)
        self.memo[key] = ev
        return ev


def local_search(judge: Judge, start: StudyPlan, *, steps_deg=(2.0, 1.0, 0.5, 0.25),
                 max_len: int = 4, max_sims: int = 400) -> tuple:
    """Coordinate descent from ``start`` with the simulation as the judge.

    For each step size: every cycle bend +- step (kept if :func:`feasible` and the
    simulated peak falls), repeated until no move improves; then the partition's
    merge/split neighbours (bends kept per slot, averaged over merged cycles) and the
    other strategies.  Stops after ``max_sims`` new simulations.  Returns (best
    Evaluation, trace: list of (simulations, peak N))."""
    from .. import optimize as opt
    problem = judge.problem
    lim = problem.bend_limit
    best = judge(start)
    trace = [(judge.simulations, best.peak_n)]
    sims0 = judge.simulations

    def budget():
        return judge.simulations - sims0 < max_sims

    def try_plan(p):
        nonlocal best
        ev = judge(p)
        if ev.peak_n < best.peak_n - 1e-9:
            best = ev
            trace.append((judge.simulations, best.peak_n))
            return True
        return False

    improved_any = True
    while improved_any and budget():
        improved_any = False
        for step in np.radians(steps_deg):
            improved = True
            while improved and budget():
                improved = False
                for c in range(len(best.plan.cycle_bends)):
                    for sgn in (+1, -1):
                        cb = list(best.plan.cycle_bends)
                        nb = float(np.clip(cb[c] + sgn * step, -lim, lim))
                        if abs(nb - cb[c]) < 1e-12:
                            continue
                        cb[c] = nb
                        if try_plan(StudyPlan(best.plan.partition, tuple(cb),
                                              best.plan.strategy)):
                            improved = improved_any = True
                            break
                    if not budget():
                        break
        # partition neighbours and strategies
        sb = best.plan.slot_bends()
        for part in opt.partition_neighbours(best.plan.partition, max_len):
            if not budget():
                break
            proj = opt.ChainNLP.project_bends(sb, part, lim, 2)
            idx = np.cumsum((0,) + tuple(part))[:-1]
            if try_plan(StudyPlan(tuple(part), tuple(float(proj[i]) for i in idx),
                                  best.plan.strategy)):
                improved_any = True
        for s in STRATEGIES:
            if budget() and s != best.plan.strategy and try_plan(
                    StudyPlan(best.plan.partition, best.plan.cycle_bends, s)):
                improved_any = True
    return best, trace


# ----------------------------------------------------------------------------- diagnosis
def peak_location(problem, plan_bends, cycles, mode: str = "fjm", strategy: str = "ES1"):
    """Where the peak wall force of a plan occurs: dict(peak_n, state, states, kind,
    cycle, ell (deployed slots), tip_s_m, contact ("ring NAME" | "wall" | "none"),
    segment (deployed body segment, proximal first = world slot), q_deg (joint angles at
    the peak, proximal first)).  ``plan_bends`` (n,) signed rad; ``cycles`` Cycle list.

    Runs the simulator once more (``FtlSimulator``, the same set-up as
    ``planner.mechanics.simulate``) and records, per state, which sample or ring
    contact carries the largest force."""
    from ..mechanics import Env, load_params
    from ..mechanics.chain import SAMPLE_T
    from ..mechanics.ftl import FtlSimulator

    S = len(SAMPLE_T)

    class _Where(FtlSimulator):
        def _record(self, kind, duration, P, z, mj, res):
            ev = self.model.evaluate(z, P, reference=self.reference)
            super()._record(kind, duration, P, z, mj, res)
            where = ("none", -1, 0.0)
            if mj:
                sf = ev["samp_f"].ravel()[: mj * S].reshape(mj, S)
                rf = np.asarray(ev["ring_f"]).ravel()[:mj]
                i, _ = np.unravel_index(int(np.argmax(sf)), sf.shape)
                r = int(np.argmax(rf))
                if rf[r] >= sf.max() and rf[r] > 0:
                    ri = int(self._ring_of[r])
                    nm = self.env.rings[ri].name if ri >= 0 else "?"
                    where = (f"ring {nm}", r, float(rf[r]))
                elif sf.max() > 0:
                    where = ("wall", int(i), float(sf.max()))
            self.records[-1].where = where

    params = load_params()
    env = Env.from_problem(problem)
    sim = _Where(problem.robot, env, np.asarray(plan_bends, float), cycles, mode, params)
    if getattr(problem, "paper", None):
        sim.tube_extra = params.paper_rig_clearance
    recs = sim.run()
    k = int(np.argmax([r.peak_force for r in recs]))
    r = recs[k]
    return {"peak_n": float(r.peak_force), "state": k, "states": len(recs), "kind": r.kind,
            "cycle": int(r.cycle), "ell": float(r.ell), "tip_s_m": float(r.tip_s),
            "contact": r.where[0], "segment": int(r.where[1]),
            "q_deg": [round(math.degrees(x), 2) for x in r.q]}


# ----------------------------------------------------------------------------- helpers
def mechanics_diag(problem, plan: StudyPlan) -> dict:
    """status and convergence diagnostics of a plan's simulation (dict)."""
    from .. import mechanics
    from .. import optimize as opt
    sb = plan.slot_bends()
    th, g = opt.split_bends(sb, 2)
    pred = mechanics.simulate(problem, th, g, plan_cycles(problem, plan), mode="fjm",
                              strategy=plan.strategy, record_rects=False)
    d = pred.diagnostics
    return {"status": pred.status, "unconverged_states": d.get("unconverged_states"),
            "servo_unconverged": d.get("servo_unconverged")}



def plan_from_file(path) -> tuple:
    """(StudyPlan, signed slot bends (n,) rad, cycles) of a ``jsnake plan`` file (2D)."""
    import json

    from ..schedule import Cycle
    d = json.loads(Path(path).read_text())
    cycles = [Cycle(segments=int(c["segments"]), bend=math.radians(c["bend_deg"]),
                    direction=math.radians(c["direction_deg"]),
                    fjm_order=tuple(c["fjm_order"])) for c in d["cycles"]]
    sb = np.array([math.radians(j["bend_deg"]) * math.cos(math.radians(j["twist_deg"]))
                   for j in d["path"]["joints"]])
    cb = tuple(c.bend * math.cos(c.direction) for c in cycles)
    return StudyPlan(tuple(c.segments for c in cycles), cb, str(d["strategy"])), sb, cycles


def plan_cycles(problem, plan: StudyPlan):
    """Cycle list (planner.schedule.Cycle) of a StudyPlan (its strategy's FJM order)."""
    from .. import mechanics
    from .. import optimize as opt
    order = mechanics.strategy_order(plan.strategy, problem.robot.fjm_count)
    return opt.cycles_from_bends(plan.slot_bends(), plan.partition, 2, order)


def _deg(xs, nd=1):
    return "[" + ", ".join(f"{math.degrees(x):.{nd}f}" for x in xs) + "]"


def _fmt_where(w):
    return (f"{w['peak_n'] * 1e3:.1f} mN, state {w['state']}/{w['states']} ({w['kind']}, "
            f"cycle {w['cycle']}, {w['ell']:.2f} slots deployed, tip at "
            f"{w['tip_s_m'] * 1e3:.1f} mm), {w['contact']} on segment {w['segment']}, "
            f"joint angles {w['q_deg']} deg")


def add_arguments(parser) -> None:
    g = parser.add_argument_group("plan-study")
    g.add_argument("--study-samples", type=int, default=None,
                   help="plan-study: accepted random plans to simulate (default 300; "
                        "--quick 30)")
    g.add_argument("--study-seed", type=int, default=0,
                   help="plan-study: seed of the sampler (default 0)")
    g.add_argument("--study-problem", default="problems/s_sharp.toml",
                   help="plan-study: the 2D problem (default problems/s_sharp.toml)")


def run(args, progress) -> str:
    import subprocess
    import sys
    import tempfile

    from .. import optimize as opt
    from ..mechanics import load_params
    from ..problem import load_problem

    quick = bool(getattr(args, "quick", False))
    n_samples = getattr(args, "study_samples", None) or (30 if quick else 300)
    seed = int(getattr(args, "study_seed", 0) or 0)
    pfile = getattr(args, "study_problem", None) or "problems/s_sharp.toml"
    ppath = Path(pfile) if Path(pfile).is_absolute() else ROOT / pfile
    problem = load_problem(ppath)
    n_starts = 2 if quick else 3
    ls_budget = 40 if quick else 150
    T0 = time.perf_counter()
    C0 = time.process_time()
    judge = Judge(problem)

    # 1. naive and optimised plans
    _, _, naive_cycles, ref = opt.naive_plan(problem)
    naive_plan = StudyPlan(tuple([1] * len(ref)), tuple(float(x) for x in ref), "ES1")
    naive = judge(naive_plan)
    progress(f"plan-study: naive peak {naive.peak_n * 1e3:.1f} mN")
    def run_plan(explore: int):
        """``jsnake plan`` in a fresh process with optimize.EXPLORE_SAMPLES = explore:
        (Evaluation | None, signed bends, cycles, wall s)."""
        code = ("import sys, planner.optimize as O; O.EXPLORE_SAMPLES = int(sys.argv[1]); "
                "from planner.cli import main; sys.argv = ['jsnake'] + sys.argv[2:]; "
                "sys.exit(main())")
        with tempfile.TemporaryDirectory() as td:
            out = Path(td) / "plan.json"
            t0 = time.perf_counter()
            cp = subprocess.run([sys.executable, "-c", code, str(explore), "plan", str(ppath),
                                 "-o", str(out)], capture_output=True, text=True, cwd=ROOT)
            wall_s = time.perf_counter() - t0
            if cp.returncode != 0 or not out.exists():
                progress(f"plan-study: jsnake plan FAILED (exit {cp.returncode})")
                return None, None, None, wall_s
            sp, sb, cyc = plan_from_file(out)
        return judge(sp), sb, cyc, wall_s

    nlp_only, nlp_sb, nlp_cycles, _ = run_plan(0)
    n_explore = opt.EXPLORE_SAMPLES or STUDY_EXPLORE
    chosen, chosen_sb, chosen_cycles, plan_wall = run_plan(n_explore)
    for lab, e in (("NLP only (EXPLORE_SAMPLES = 0)", nlp_only),
                   (f"with {n_explore} sampled competitors", chosen)):
        if e is not None:
            progress(f"plan-study: optimised plan, {lab}: {e.peak_n * 1e3:.1f} mN")

    # 2. seeded random sampling
    rng = np.random.default_rng(seed)
    samples, draws = [], []
    t0 = time.process_time()
    for i in range(n_samples):
        p, d = sample_plan(problem, rng)
        draws.append(d)
        if p is not None:
            samples.append(judge(p))
        if (i + 1) % 50 == 0:
            progress(f"plan-study: {i + 1}/{n_samples} samples")
    sample_cpu = time.process_time() - t0
    peaks = np.array([e.peak_n for e in samples]) * 1e3
    fin = peaks[np.isfinite(peaks)]

    # 3. local search from the best samples, the optimised and the naive plan
    ranked = sorted(samples, key=lambda e: e.peak_n)
    starts = [(f"sample #{samples.index(e) + 1}", e.plan) for e in ranked[:n_starts]]
    if nlp_only is not None:
        starts.append(("optimised plan, NLP only", nlp_only.plan))
    starts.append(("naive plan", naive_plan))
    searched = []
    for label, sp in starts:
        s0 = judge.simulations
        best, trace = local_search(judge, sp, max_sims=ls_budget)
        searched.append((label, judge(sp), best, judge.simulations - s0, trace))
        progress(f"plan-study: local search from {label}: {judge(sp).peak_n * 1e3:.1f} -> "
                 f"{best.peak_n * 1e3:.1f} mN ({judge.simulations - s0} simulations)")
    overall = min([e for e in judge.memo.values() if e.status in ("ok", "unconverged")],
                  key=lambda e: e.peak_n)

    # robustness of the best plan: random perturbations of its cycle bends
    prng = np.random.default_rng(seed + 1)
    robust = {}
    for amp in (0.25, 0.5, 1.0):
        vals, tried = [], 0
        while len(vals) < (5 if quick else 15) and tried < 200:
            tried += 1
            cb = np.asarray(overall.plan.cycle_bends) + np.radians(
                prng.uniform(-amp, amp, len(overall.plan.cycle_bends)))
            cb = np.clip(cb, -problem.bend_limit, problem.bend_limit)
            e = judge(StudyPlan(overall.plan.partition, tuple(float(x) for x in cb),
                                overall.plan.strategy))
            if e.check.get("ok"):
                vals.append(e.peak_n * 1e3)
        robust[amp] = vals
    perturbed_best = overall
    # the perturbations may have found a lower peak: the best of everything simulated
    overall = min([e for e in judge.memo.values() if e.status in ("ok", "unconverged")],
                  key=lambda e: e.peak_n)
    best_diag = mechanics_diag(problem, overall.plan)

    # where the peaks are
    where_naive = peak_location(problem, ref, naive_cycles)
    where_nlp = (peak_location(problem, nlp_sb, nlp_cycles, strategy=nlp_only.plan.strategy)
                 if nlp_only else None)
    where_chosen = (peak_location(problem, chosen_sb, chosen_cycles,
                                  strategy=chosen.plan.strategy) if chosen else None)
    where_best = peak_location(problem, overall.plan.slot_bends(),
                               plan_cycles(problem, overall.plan),
                               strategy=overall.plan.strategy)
    wall = time.perf_counter() - T0
    cpu = time.process_time() - C0
    _LAST.update(naive=naive, chosen=chosen, nlp_only=nlp_only, best=overall, peaks=fin)

    # ------------------------------------------------------------------ markdown
    nv = naive.peak_n * 1e3
    L = ["# Plan study (`jsnake bench plan-study`)", "",
         "Generated by `jsnake bench plan-study` on "
         f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
         f"{' (--quick: numbers not for quoting)' if quick else ''}; problem "
         f"`{ppath.relative_to(ROOT) if ppath.is_relative_to(ROOT) else ppath}`, "
         f"sampler seed {seed}, {n_samples} samples; 2-core shared machine.", "",
         "Question (issue 5): the target is an optimised S-Sharp plan whose predicted "
         "peak wall force is at most half the naive plan's.  Is it reachable under the "
         "current mechanics model (parameters "
         f"{load_params().version}), and how close does the optimiser get to the best "
         "feasible plan that can be found?  Method: module docstring of "
         "`planner/benchmarks/plan_study.py`.  Feasible = `planner.optimize.verify_plan` "
         "passes (bends within the limit, every segment inside the channel by the margin, "
         "tip within the goal tolerance) and the tip is within the NLP's own bound "
         f"({opt.TIP_FRACTION:g} x tolerance); one bend per cycle; cycles of at most 4 "
         "slots; FJM strategy ES1..ES4.  Judge: `planner.mechanics.simulate` (FJM mode), "
         "the full simulation `jsnake plan` uses for its discrete choices.", "",
         "History: under the M3 parameters (1.20261214-be52d488, commit e9f4302) the "
         "NLP-only plan was 706.4 mN = 0.65 x the naive 1082.3 mN, 17 % of 298 random "
         "feasible plans beat 0.5 x and the best found was 133.1 mN (0.12 x); that led to "
         "the sampled competitors of `planner.optimize.choose_by_simulation` "
         "(`explore_candidates`, `planner/sampling.py`: 706.4 -> 280.9 mN).  Under the "
         "M3.1 refit they no longer win anywhere, so `EXPLORE_SAMPLES` is 0 (off); both "
         "optimiser rows below are measured.", "",
         f"**Conclusion (this run):** best feasible plan found {overall.peak_n * 1e3:.1f} "
         f"mN = {overall.peak_n / naive.peak_n:.2f} x naive; optimised (NLP only) "
         + (f"{nlp_only.peak_n * 1e3:.1f} mN = {nlp_only.peak_n / naive.peak_n:.2f} x "
            f"naive, {100 * (nlp_only.peak_n / overall.peak_n - 1):.0f} % above the best "
            "found" if nlp_only else "n/a")
         + f"; target 0.5 x = {0.5 * naive.peak_n * 1e3:.1f} mN "
         + ("met." if nlp_only and nlp_only.peak_n <= 0.5 * naive.peak_n else "not met."),
         "",
         "## Result", "",
         "| plan | peak mN | / naive | mean mN | partition | cycle bends (deg, + = left) "
         "| strategy |",
         "|---|---|---|---|---|---|---|"]

    def row(label, e):
        L.append(f"| {label} | {e.peak_n * 1e3:.1f} | {e.peak_n * 1e3 / nv:.2f} | "
                 f"{e.mean_n * 1e3:.1f} | {list(e.plan.partition)} | "
                 f"{_deg(e.plan.cycle_bends)} | {e.plan.strategy} |")
    row("naive (reference bends, 1 segment/cycle, ES1)", naive)
    if nlp_only:
        row("optimised, NLP candidates only (`EXPLORE_SAMPLES = 0`)", nlp_only)
    if chosen:
        row(f"optimised (`jsnake plan` with EXPLORE_SAMPLES = {n_explore} sampled "
            "competitors)", chosen)
    row("best random sample", ranked[0])
    row("best found (samples + local search)", overall)
    L += ["", f"Target 0.5 x naive = {0.5 * nv:.1f} mN.", ""]

    L += ["## Where the peak is", "",
          "The state and contact carrying the largest single contact force over the "
          "execution (`peak_location`: segment = deployed body segment, proximal first).", "",
          f"* naive: {_fmt_where(where_naive)}"]
    if where_nlp:
        L.append(f"* optimised, NLP only: {_fmt_where(where_nlp)}")
    if where_chosen:
        L.append(f"* optimised with sampled competitors: {_fmt_where(where_chosen)}")
    L += [f"* best found: {_fmt_where(where_best)}", ""]

    qs = np.percentile(fin, [0, 10, 25, 50, 75, 90, 100]) if fin.size else [math.nan] * 7
    L += ["## Random sampling", "",
          f"{len(samples)} feasible plans accepted of {sum(draws)} chains drawn "
          f"({sum(draws) / max(len(samples), 1):.1f} draws per accepted plan), sampling + "
          f"simulation CPU {sample_cpu:.1f} s.  Simulated peak (mN):", "",
          "| min | p10 | p25 | median | p75 | p90 | max |", "|---|---|---|---|---|---|---|",
          "| " + " | ".join(f"{q:.1f}" for q in qs) + " |", "",
          "| peak below | plans | share |", "|---|---|---|"]
    for thr, lab in ((0.5 * nv, "0.5 x naive (target)"),
                     ((nlp_only.peak_n * 1e3) if nlp_only else math.nan,
                      "the NLP-only optimised plan"),
                     (nv, "the naive plan")):
        k = int(np.sum(fin < thr)) if math.isfinite(thr) else 0
        L.append(f"| {lab} ({thr:.1f} mN) | {k} | {100 * k / max(len(fin), 1):.0f} % |")
    L += ["", "Best 10 samples:", "",
          "| # | peak mN | mean mN | partition | cycle bends (deg) | strategy "
          "| min clearance mm | tip error mm |",
          "|---|---|---|---|---|---|---|---|"]
    for e in ranked[:10]:
        L.append(f"| {samples.index(e) + 1} | {e.peak_n * 1e3:.1f} | {e.mean_n * 1e3:.1f} | "
                 f"{list(e.plan.partition)} | {_deg(e.plan.cycle_bends)} | {e.plan.strategy} | "
                 f"{e.check['min_clearance_m'] * 1e3:.2f} | {e.check['tip_error_m'] * 1e3:.2f} |")
    L += ["", "## Robustness of the best plan found", "",
          f"The best plan after the local searches ({perturbed_best.peak_n * 1e3:.1f} mN): "
          "its cycle bends perturbed uniformly by up to +-a (independently per cycle; "
          "partition and strategy kept; feasible perturbations only), simulated peak (mN).  "
          "The best plan found (perturbations included) has simulation status "
          f"{best_diag['status']}, "
          f"{best_diag['unconverged_states']} unconverged states, "
          f"{best_diag['servo_unconverged']} servo runs at their iteration limit.", "",
          "| a (deg) | plans | min | median | max | below the target |",
          "|---|---|---|---|---|---|"]
    for amp, vals in robust.items():
        if vals:
            L.append(f"| {amp:g} | {len(vals)} | {min(vals):.1f} | {np.median(vals):.1f} | "
                     f"{max(vals):.1f} | {sum(v < 0.5 * nv for v in vals)} |")
    L += ["", "## Local search", "",
          f"Coordinate descent over the cycle bends (steps 2, 1, 0.5, 0.25 deg), then "
          f"partition merge/split neighbours and strategies; at most {ls_budget} new "
          "simulations per start.", "",
          "| start | start peak mN | best peak mN | / naive | simulations | best partition "
          "| best cycle bends (deg) | strategy |",
          "|---|---|---|---|---|---|---|---|"]
    for label, e0, b, ns, _ in searched:
        L.append(f"| {label} | {e0.peak_n * 1e3:.1f} | {b.peak_n * 1e3:.1f} | "
                 f"{b.peak_n * 1e3 / nv:.2f} | {ns} | {list(b.plan.partition)} | "
                 f"{_deg(b.plan.cycle_bends)} | {b.plan.strategy} |")
    good = sorted([e for e in judge.memo.values() if math.isfinite(e.peak_n)],
                  key=lambda e: e.peak_n)
    L += ["", "## Structure of the best plans", "",
          "Per-slot signed bends (deg) of the 10 best plans of all simulated ones "
          "(samples and local-search iterates):", "",
          "| peak mN | " + " | ".join(f"j{i}" for i in range(len(ref)))
          + " | partition | strategy |",
          "|---|" + "---|" * len(ref) + "---|---|"]
    for e in good[:10]:
        L.append(f"| {e.peak_n * 1e3:.1f} | "
                 + " | ".join(f"{math.degrees(x):.1f}" for x in e.plan.slot_bends())
                 + f" | {list(e.plan.partition)} | {e.plan.strategy} |")
    L.append("| naive | " + " | ".join(f"{math.degrees(x):.1f}" for x in ref) + " | all 1 | ES1 |")
    L += ["", f"Simulations: {judge.simulations} (CPU {judge.cpu_s:.1f} s, "
          f"{1e3 * judge.cpu_s / max(judge.simulations, 1):.0f} ms each); `jsnake plan` "
          f"subprocess {plan_wall:.1f} s; total {wall:.0f} s wall, {cpu:.0f} s CPU.", ""]
    return "\n".join(L) + "\n"


def summary_lines() -> list[str]:
    if not _LAST:
        return []
    nv = _LAST["naive"].peak_n * 1e3
    b = _LAST["best"].peak_n * 1e3

    def f(e):
        return f"{e.peak_n * 1e3:.1f} mN ({e.peak_n * 1e3 / nv:.2f})" if e else "n/a"
    return [f"S-Sharp peak: naive {nv:.1f} mN, optimised NLP only {f(_LAST['nlp_only'])}, "
            f"with sampled competitors {f(_LAST['chosen'])}, best feasible plan found "
            f"{b:.1f} mN ({b / nv:.2f})"]
