"""``jsnake bench plan``: optimised vs naive vs tendon-only plans, NLP solve times, the
discrete choices measured, and the solve time against path length up to 200 segments.

* **Plans** (every shipped problem): the *naive* plan (channel centre line = the
  problem's reference bends, one segment per cycle, ES1), the *optimised* plan (search
  seed 0 -> :func:`planner.optimize.optimize` -> strategy by simulation) and the
  *tendon-only* baseline (the same naive path run as a plain TDCR), each predicted by
  ``planner.mechanics.simulate`` (planar; 3D problems report the NLP's stand-in
  objective only) and scheduled by :func:`planner.schedule.compile_schedule`.
* **Solve times**: NLP build, the chosen solve and the whole optimisation (medians and
  spreads over repeats), and the whole ``jsnake plan`` command in fresh processes (5
  interleaved runs per configuration: default, two simulation workers, no bytecode
  cache), wall and CPU, with the stage times the plan file records.
* **Solvers** by name on the same problem; **partitions**: the DP candidates against
  exhaustive enumeration of every composition; **strategies** ES1..ES4 by simulation.
* **Scaling**: a serpentine 20 mm channel traced by a chain of n segments (10 deg bends),
  n = 12 .. 200, the NLP with the clearance force model (the mechanics core is built for
  the 12-segment prototype).
"""

from __future__ import annotations

import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SUMMARY = "optimised vs naive vs tendon-only plans, NLP solve times, scaling to 200 segments"
_LAST: dict = {}
ROOT = Path(__file__).resolve().parents[2]


def _med(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return statistics.median(xs) if xs else float("nan")


def _spread(xs):
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return (min(xs), max(xs)) if xs else (float("nan"), float("nan"))


def _peak_mean(pred):
    if pred is None:
        return float("nan"), float("nan")
    return 1e3 * pred.metrics["peak_wall_force_n"], 1e3 * pred.metrics["mean_wall_force_n"]


def _fmt(x, nd=1):
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


# ----------------------------------------------------------------------------- scaling problem
def serpentine_problem(n: int):
    """A 2D problem whose 20 mm channel is the axis of an n-segment chain with the bend
    pattern 0, 0, +10 x 4, 0, 0, -10 x 4 (deg) repeated; goal = that chain's tip."""
    from planner import kinematics as kin
    from planner.problem import problem_from_dict
    from planner.robot import RobotSpec

    pat = [0, 0, 10, 10, 10, 10, 0, 0, -10, -10, -10, -10]
    deg = [pat[j % len(pat)] for j in range(n)]
    spec = RobotSpec().with_segments(n)
    fk = kin.planar_forward_kinematics(spec, np.radians(deg), entry_xy=(0.0, 0.0),
                                       entry_heading=math.pi / 2)
    pts = [[round(float(x) * 1e3, 6), round(float(y) * 1e3, 6)] for x, y, _ in fk.points[1:]]
    tip = pts[-1]
    data = {
        "format": "jsnake-problem/1", "name": f"serpentine_{n}", "dim": 2,
        "bend_mode": "gentle", "margin_mm": 0.5, "robot": {"segment_count": n},
        "entry": {"position_mm": [0.0, 0.0], "direction": [0.0, 1.0]},
        "channel": [{"name": "serpentine", "inner_diameter_mm": 20.0,
                     "pieces": [{"kind": "polyline", "points_mm": pts}]}],
        "goal": {"position_mm": tip, "tolerance_mm": 2.0},
        "reference": {"signed_bends_deg": deg},
    }
    return problem_from_dict(data, file=f"<serpentine {n}>")


# ----------------------------------------------------------------------------- sections
def _plans(progress, repeats):
    import glob

    from planner import optimize as O
    from planner import schedule as S
    from planner.problem import load_problem
    from planner.search import find_path

    rows = []
    for path in sorted(glob.glob(str(ROOT / "problems" / "*.toml"))):
        prob = load_problem(path)
        progress(f"plan: {prob.name}")
        th, g, cyc, _ref = O.naive_plan(prob)
        naive_pred = O.predict(prob, th, g, cyc, mode="fjm", strategy="ES1")
        tdcr_pred = O.predict(prob, th, g, cyc, mode="tdcr")
        naive_dur = S.schedule_duration(S.compile_schedule(prob, th, g, cyc), prob.robot)
        sr = find_path(prob, seed=0)
        times, solve_t, build_t, res = [], [], [], None
        tdcr_opt = (float("nan"), float("nan"))
        if prob.dim == 2:
            # the tendon-only baseline optimised too (jsnake plan --mode tdcr)
            rt = O.choose_by_simulation(prob, O.optimize(prob, sr, mode="tdcr",
                                                         simulate=False))
            tdcr_opt = _peak_mean(rt.predicted)
        fast = None
        if prob.dim == 2:
            # the fast effort (jsnake plan --effort fast), timed like the default below:
            # from an empty simulation memo
            O._PREDICT_CACHE.clear()
            t0 = time.process_time()
            rfast = O.optimize(prob, sr, simulate=False, effort="fast")
            t_fast = time.process_time() - t0
            rfast = O.choose_strategy(prob, rfast, explore=O.EFFORTS["fast"].get("explore"))
            fast = {"peak": _peak_mean(rfast.predicted)[0], "cpu": t_fast,
                    "sims": rfast.solver.get("force_model_stats", {}).get("simulations"),
                    "partition": list(rfast.partition), "strategy": rfast.strategy}
        cpu_full = []
        for _ in range(repeats):
            O._PREDICT_CACHE.clear()
            t0 = time.perf_counter()
            c0 = time.process_time()
            res = O.optimize(prob, sr, simulate=False)
            times.append(time.perf_counter() - t0)
            cpu_full.append(time.process_time() - c0)
            solve_t.append(res.solver["solve_time_s"])
            build_t.append(res.solver["build_time_s"])
        t0 = time.perf_counter()
        res = O.choose_strategy(prob, res)
        sim_t = time.perf_counter() - t0
        sched = S.compile_schedule(prob, res.bends, res.directions, res.cycles)
        dur = S.schedule_duration(sched, prob.robot)
        nlp_sim = [c for c in res.solver.get("shortlist", [])
                   if c.get("source") == "nlp" and "score" in c]      # not the rejected
        nlp_best = min(nlp_sim, key=lambda c: c["score"]) if nlp_sim else None
        rows.append({"name": prob.name, "dim": prob.dim, "naive": _peak_mean(naive_pred),
                     "nlp_sim": (nlp_best["peak_mN"], nlp_best["mean_mN"]) if nlp_best
                     else (float("nan"), float("nan")),
                     "source": res.solver.get("chosen_source", "nlp"),
                     "opt": _peak_mean(res.predicted), "tdcr": _peak_mean(tdcr_pred),
                     "tdcr_opt": tdcr_opt,
                     "agreement": res.solver.get("model_agreement", {}),
                     "warm": res.solver.get("warm_start", ""),
                     "sims": res.solver.get("force_model_stats", {}).get("simulations"),
                     "nlp_peak": res.objective["force_peak_mN"],
                     "naive_cycles": len(cyc), "cycles": len(res.cycles),
                     "partition": list(res.partition), "strategy": res.strategy,
                     "naive_dur": naive_dur, "dur": dur, "opt_time": times,
                     "solve": solve_t, "build": build_t, "n_solves": res.solver["n_solves"],
                     "sim_time": sim_t, "force_model": res.solver["force_model"],
                     "strategies": res.solver.get("strategies", []),
                     "fast": fast, "cpu_full": cpu_full})
    return rows


#: ``jsnake plan`` configurations timed in fresh processes: label -> (extra args, env)
CLI_CONFIGS = (
    ("default", (), {}),
    ("--effort fast", ("--effort", "fast"), {}),
)


def _run_cli(name, extra=(), env_extra=None):
    """One ``jsnake plan`` in a fresh process: (wall s, CPU s of the process tree, stage
    times dict) or (nan, nan, {}) if it failed or printed no prediction."""
    import json
    import os
    import resource

    out = f"/tmp/jsnake-bench-{name}.plan.json"
    env = dict(os.environ)
    # a normal installation caches bytecode; this sandbox sets PYTHONDONTWRITEBYTECODE,
    # which recompiles every module at each start (~0.4 s): measured as its own row
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    env.update(env_extra or {})
    fresh = None
    if env.get("PYTHONPYCACHEPREFIX") == "<fresh>":      # an empty cache: nothing to read
        import tempfile
        fresh = tempfile.mkdtemp(prefix="jsnake-nopyc-")
        env["PYTHONPYCACHEPREFIX"] = fresh
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "planner.cli", "plan",
                        str(ROOT / "problems" / f"{name}.toml"), "-o", out, *extra],
                       capture_output=True, text=True, cwd=ROOT, env=env)
    wall = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    if fresh is not None:
        import shutil
        shutil.rmtree(fresh, ignore_errors=True)
    if r.returncode != 0 or "vs tendon-only" not in r.stdout:
        return float("nan"), float("nan"), {}
    try:
        plan = json.loads(Path(out).read_text())
        stages = dict(plan["solver"].get("stage_times_s", {}))
        opt = plan["solver"].get("optimize", {})
        stages["nlp_build"] = opt.get("build_time_s", float("nan"))
        stages["nlp_solves"] = opt.get("solve_time_total_s", float("nan"))
        stages["simulations"] = opt.get("simulate_time_s", float("nan"))
    except (OSError, ValueError, KeyError):
        stages = {}
    return wall, cpu, stages


def _cli_times(progress, repeats):
    """Whole ``jsnake plan`` runs per problem and configuration, interleaved (so drifts of
    the shared machine's load hit every configuration alike)."""
    out = []
    for name in ("c_gentle", "s_sharp"):
        runs = {label: [] for label, _a, _e in CLI_CONFIGS}
        for _ in range(repeats):
            for label, extra, env in CLI_CONFIGS:
                runs[label].append(_run_cli(name, extra, env))
        for label, _a, _e in CLI_CONFIGS:
            rs = runs[label]
            progress(f"jsnake plan {name} [{label}]: {_med([r[0] for r in rs]):.2f} s")
            out.append((name, label, rs))
    # the tendon-only baseline plan (its force core is much slower to evaluate)
    rs = [_run_cli("c_gentle", ("--mode", "tdcr")) for _ in range(max(1, repeats // 2))]
    progress(f"jsnake plan c_gentle --mode tdcr: {_med([r[0] for r in rs]):.2f} s")
    out.append(("c_gentle", "--mode tdcr (default)", rs))
    return out


def _solvers(progress):
    from planner import optimize as O
    from planner.problem import load_problem

    prob = load_problem(ROOT / "problems" / "c_gentle.toml")
    ref = prob.reference_bends()
    rows = []
    models = [O.ClearanceForceModel()]
    for kind in ("core", "simulation"):
        mech = O.default_force_model(prob, "fjm", kind=kind)
        if mech.name != models[0].name:
            models.append(mech)
    for fm in models:
        fm_name = fm.name
        # the simulation model: one solve of 2 linearisations (~1.3 s each)
        reps, outer = (1, 2) if fm.name == "mechanics-simulation" else (3, None)
        for solver in ("ipopt", "feasiblesqpmethod", "sqpmethod"):
            try:
                nlp = O.ChainNLP(prob, len(ref), solver=solver, force_model=fm)
                ts, rec = [], None
                for _ in range(reps):
                    fm.reset()
                    rec = nlp.solve((1,) * len(ref), "ES1", ref, max_outer=outer)
                    ts.append(rec.solve_time_s)
                rows.append((fm_name, solver, rec.status, rec.iterations, _med(ts),
                             rec.objective))
            except Exception as exc:  # noqa: BLE001 - a solver that cannot run is a result
                rows.append((fm_name, solver, f"error: {type(exc).__name__}", 0,
                             float("nan"), float("nan")))
            progress(f"solver {solver} ({fm_name}): {rows[-1][2]}")
    return rows


def _partitions(progress, quick):
    from planner import optimize as O
    from planner.problem import load_problem

    prob = load_problem(ROOT / "problems" / "s_sharp.toml")
    ref = prob.reference_bends()
    nlp = O.ChainNLP(prob, len(ref))
    fm = nlp.force_model
    fpar = fm.screening_values(ref, (1,) * len(ref), "ES1") if fm.sequential else None
    out = {}
    # exhaustive enumeration (1490 compositions) is not run: each candidate costs one
    # simulation (~0.1 s) under the simulation force model
    for label, cands in (("DP candidates", O.candidate_partitions([ref], 4)),):
        t0 = time.perf_counter()
        recs = [nlp.solve(p, "ES1", ref, max_outer=1, fparams=fpar) for p in cands]
        dt = time.perf_counter() - t0
        ok = [r for r in recs if r.success]
        best = min(ok, key=lambda r: r.total) if ok else None
        out[label] = (len(cands), dt, best)
        progress(f"partitions {label}: {len(cands)} candidates in {dt:.1f} s")
        if label.startswith("DP"):
            t0 = time.perf_counter()
            seen = {r.partition: r for r in recs}
            best2, n_ls = O.local_partition_search(nlp, best, seen, "ES1", 4, fpar)
            out["DP + local search (merge/split neighbours)"] = (
                len(cands) + n_ls, dt + time.perf_counter() - t0, best2)
    return out


def _agreement(progress):
    import glob

    from planner import optimize as O
    from planner.problem import load_problem

    rows = []
    for path in sorted(glob.glob(str(ROOT / "problems" / "*.toml"))):
        prob = load_problem(path)
        if prob.dim != 2:
            continue
        a = O.model_agreement(prob, steps_deg=(0.5, 1.0, 3.0), n_dirs=3)
        rows.append(a)
        progress(f"agreement {prob.name}: core/sim median "
                 f"{_med(a['core_ratio']):.3f}, lin/sim {np.round(a['lin_ratio'], 2)}")
    return rows


def _scaling(progress, sizes):
    from planner import optimize as O

    rows = []
    for n in sizes:
        prob = serpentine_problem(n)
        ref = prob.reference_bends()
        t0 = time.perf_counter()
        nlp = O.ChainNLP(prob, n, force_model=O.ClearanceForceModel())
        build = time.perf_counter() - t0
        part = O.dp_partition(ref, 4, 1e-6)
        ts, its, rec = [], [], None
        for _ in range(3):
            rec = nlp.solve(part, "ES1", ref)
            ts.append(rec.solve_time_s)
            its.append(rec.iterations)
        rows.append((n, nlp.nxv, nlp.ng, build, _med(ts), _spread(ts), int(_med(its)),
                     rec.status, len(part), 1 + rec.reassignments))
        progress(f"scaling n={n}: {_med(ts) * 1e3:.0f} ms, {rec.status}")
    return rows


# ----------------------------------------------------------------------------- report
def run(args, progress) -> str:
    quick = bool(getattr(args, "quick", False))
    t_all = time.perf_counter()
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    from planner import optimize as O
    from planner.problem import load_problem
    probe = O.default_force_model(load_problem(ROOT / "problems" / "c_gentle.toml"), "fjm")
    fm_note = ("the 2D problems minimise the simulator's prediction "
               "(`planner.mechanics.simulate`, linearised by finite differences inside a "
               "trust region whose acceptance test is the simulation: "
               "`SimulatedForceModel`)"
               if probe.name == "mechanics-simulation" else
               f"WARNING: the mechanics force core was unavailable ({probe.fallback_reason}); "
               "the 2D rows used the clearance stand-in")
    progress(fm_note)
    reps = 1          # an optimisation costs 40-70 simulations under the simulation model
    agree = _agreement(progress)
    plans = _plans(progress, reps)
    cli_reps = 1 if quick else 3
    cli = _cli_times(progress, cli_reps)
    solvers = _solvers(progress)
    parts = _partitions(progress, quick)
    sizes = (12, 25, 50) if quick else (12, 25, 50, 100, 150, 200)
    scal = _scaling(progress, sizes)
    load1 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    L = ["# Plan benchmark (`jsnake bench plan`)", "",
         f"Generated by `jsnake bench plan{' --quick' if quick else ''}` on "
         f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; {reps} repeat(s); "
         "2-core shared machine (wall-clock times are noisy: medians, min-max in brackets); "
         f"1-min load average {load0:.1f} at the start, {load1:.1f} at the end.",
         "", f"Force model: {fm_note}.", "",
         "## Predicted wall force: optimised vs naive vs tendon-only", "",
         "Naive = the channel centre line (reference bends), one segment per cycle, ES1.  "
         "Tendon-only = the naive path run as a plain TDCR.  Forces are the mechanics "
         "model's `simulate` (peak / mean wall force over the execution, mN); 3D problems "
         "cannot be simulated (the model is planar): their row gives the NLP's clearance "
         "stand-in objective only.  Durations are the compiled schedules' (s).", "",
         "'best NLP' is the best NLP candidate under the simulation; 'chosen' is the "
         "plan after the discrete choices by simulation, in which the naive plan competes "
         "(source = nlp or reference).", "",
         "'tendon-only' = the naive path as a TDCR; 'tendon-only opt.' = the optimised "
         "tendon-only plan (`jsnake plan --mode tdcr`: the same NLP and simulation in "
         "tendon-only mode).  c_sharp and s_gentle are evaluation-only scenarios (their "
         "Table II rows are withheld; nothing is tuned on them).", "",
         "| problem | naive peak / mean | best NLP peak / mean | NLP / naive | "
         "chosen peak / mean (source) | tendon-only peak | tendon-only / chosen | "
         "tendon-only opt. peak | tendon-only opt. / chosen | "
         "cycles naive -> chosen (partition) | strategy | duration naive -> chosen (ratio) |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in plans:
        npk, nmn = r["naive"]
        opk, omn = r["opt"]
        tpk, _ = r["tdcr"]
        tr = tpk / opk if opk and math.isfinite(opk) and opk > 0 else float("nan")
        bpk, bmn = r["nlp_sim"]
        ratio = bpk / npk if npk and math.isfinite(npk) and npk > 0 else float("nan")
        tor = (r["tdcr_opt"][0] / opk if math.isfinite(opk) and opk > 0
               else float("nan"))
        opt_cell = (f"{_fmt(opk)} / {_fmt(omn)} ({r['source']})" if math.isfinite(opk) else
                    f"n/a (NLP stand-in {_fmt(r['nlp_peak'])})")
        L.append(f"| {r['name']} | {_fmt(npk)} / {_fmt(nmn)} | {_fmt(bpk)} / {_fmt(bmn)} | "
                 f"{_fmt(ratio, 2)} | {opt_cell} | {_fmt(tpk)} | {_fmt(tr, 1)} | "
                 f"{_fmt(r['tdcr_opt'][0])} | "
                 f"{_fmt(tor, 1)} | "
                 f"{r['naive_cycles']} -> {r['cycles']} "
                 f"{r['partition']} | {r['strategy']} | {r['naive_dur']:.0f} -> {r['dur']:.0f} "
                 f"({r['dur'] / r['naive_dur']:.2f}) |")
    L += ["", "## Force-model agreement (the NLP's objective vs `simulate`)", "",
          "About each 2D problem's reference bends (one segment per cycle, ES1): the peak "
          "wall force of the CasADi force core (`--force-model core`, the NLP's objective "
          "before this change) and of the simulation model's linearisation (what the NLP "
          "minimises inside its trust region) against `simulate`'s peak, at 3 random "
          "directions (seed 0) of max-norm 0.5, 1 and 3 deg (perturbed bends are not "
          "checked against the walls: some press the body into a ring, where the simulated "
          "force jumps), and at the DP partitions of the reference bends.  Ratios are "
          "model / simulation; Spearman rank correlations over the 9 perturbed points and "
          "over the partitions.  'Iterates' = every trial step of the plan's trust-region "
          "refinement (model merit / simulated merit; rejected steps included).", "",
          "| problem | core / sim median [min-max] | core Spearman (points / partitions) | "
          "lin / sim 0.5 deg | lin / sim 1 deg | lin / sim 3 deg | lin Spearman | "
          "iterates: trials, within x1.5, median ratio |",
          "|---|---|---|---|---|---|---|---|"]
    itr = {r["name"]: r.get("agreement", {}) for r in plans}
    for a in agree:
        cr = a["core_ratio"]
        lr = np.asarray(a["lin_ratio"])
        st_ = [p["step_deg"] for p in a["points"] if p["kind"] == "perturbed"]

        def cell(step, lr=lr, st_=st_):
            v = [x for x, s_ in zip(lr, st_, strict=True) if s_ == step]
            return " ".join(f"{x:.2f}" for x in v) if v else "n/a"
        it = itr.get(a["problem"], {})
        itc = (f"{it.get('trials', 0)}, {_fmt(100 * it.get('within_1_5', float('nan')), 0)} %, "
               f"{_fmt(it.get('median_ratio', float('nan')), 2)}") if it else "n/a"
        lo, hi = _spread(cr)
        L.append(f"| {a['problem']} | {_med(cr):.3f} [{lo:.3f}-{hi:.3f}] | "
                 f"{_fmt(a['spearman_core'], 2)} / {_fmt(a['spearman_core_partitions'], 2)} | "
                 f"{cell(0.5)} | {cell(1.0)} | {cell(3.0)} | {_fmt(a['spearman_lin'], 2)} | "
                 f"{itc} |")
    L += ["", "## Solve times", "",
          "| problem | force model | warm start | NLP build ms | chosen solve ms | "
          "optimise total ms | solves | simulations in optimise | strategy simulations ms |",
          "|---|---|---|---|---|---|---|---|---|"]
    for r in plans:
        lo, hi = _spread(r["solve"])
        tlo, thi = _spread(r["opt_time"])
        L.append(f"| {r['name']} | {r['force_model']} | {r['warm'] or 'n/a'} | "
                 f"{_med(r['build']) * 1e3:.0f} | "
                 f"{_med(r['solve']) * 1e3:.0f} [{lo * 1e3:.0f}-{hi * 1e3:.0f}] | "
                 f"{_med(r['opt_time']) * 1e3:.0f} [{tlo * 1e3:.0f}-{thi * 1e3:.0f}] | "
                 f"{r['n_solves']} | {r['sims'] if r['sims'] is not None else 'n/a'} | "
                 f"{r['sim_time'] * 1e3:.0f} |")
    L += ["", f"Whole `jsnake plan FILE -o plan.json` in a fresh process ({cli_reps} "
          "interleaved runs per row; start-up, search, optimise, the simulations of the "
          "discrete choices and of both modes, schedule, write; a run that printed no "
          "prediction counts as n/a).  CPU = user + system time of the process and its "
          "simulation workers.  Stage columns are medians of the times the plan file "
          "records (s).", "",
          "| problem | configuration | wall s [min-max] | CPU s | optimise stage | "
          "NLP build | NLP solves | simulations |", "|---|---|---|---|---|---|---|---|"]
    for name, label, rs in cli:
        ts = [r[0] for r in rs]
        lo, hi = _spread(ts)

        def st(k, rs=rs):
            return _fmt(_med([r[2].get(k, float("nan")) for r in rs]), 2)
        L.append(f"| {name} | {label} | {_med(ts):.2f} [{lo:.2f}-{hi:.2f}] | "
                 f"{_fmt(_med([r[1] for r in rs]), 2)} | {st('optimize')} | "
                 f"{st('nlp_build')} | {st('nlp_solves')} | {st('simulations')} |")
    L += ["", "## Effort (`jsnake plan --effort full|fast`)", "",
          "The default (full) against the fast budget (`planner.optimize.EFFORTS`: one warm "
          f"start, at most {O.EFFORTS['fast']['local_max']} local-search partitions, one "
          "refinement step, screening solves without the start's simulation"
          + ("" if O.EFFORTS['fast']['explore'] == O.EXPLORE_SAMPLES else
             f", {O.EFFORTS['fast']['explore']} sampled competitors instead of "
             f"{O.EXPLORE_SAMPLES}")
          + "), per 2D problem: the chosen plan's simulated "
          "peak after the discrete choices and the CPU time of `optimize` (s, in-process, "
          "from an empty simulation memo).  c_sharp and s_gentle are evaluation-only: the "
          "fast budget was chosen on c_gentle, s_sharp and spiral_sharp.", "",
          "| problem | full peak mN | fast peak mN | fast / full | full optimise CPU s | "
          "fast optimise CPU s | simulations full -> fast | fast partition, strategy |",
          "|---|---|---|---|---|---|---|---|"]
    for r in plans:
        f = r.get("fast")
        if not f:
            continue
        opk = r["opt"][0]
        L.append(f"| {r['name']} | {_fmt(opk)} | {_fmt(f['peak'])} | "
                 f"{_fmt(f['peak'] / opk if opk else float('nan'), 2)} | "
                 f"{_med(r['cpu_full']):.2f} | {f['cpu']:.2f} | {r['sims']} -> {f['sims']} | "
                 f"{f['partition']} {f['strategy']} |")
    L += ["", "## Solvers by name (c_gentle, one segment per cycle, from the reference "
          "bends)", "", "| force model | solver | status | iterations | solve ms | "
          "objective |", "|---|---|---|---|---|---|"]
    for fm, solver, st, it, t, obj in solvers:
        L.append(f"| {fm} | {solver} | {st} | {it} | {_fmt(t * 1e3, 0)} | {_fmt(obj, 3)} |")
    L += ["", "## Discrete choices", "", "Cycle partition (s_sharp, cycles of at most 4 "
          "segments, each candidate one screening NLP (feasible bends nearest the "
          "reference) scored by its simulation; total = peak + 0.5 mean (mN) + 0.1 mN/s x "
          f"duration).  Exhaustive enumeration ({len(O.all_partitions(12, 4))} "
          "compositions) is not run under the simulation model (one simulation, ~0.1 s, "
          "per candidate); a one-off measurement under the CasADi core (session 1, not "
          "re-run here) found the DP + local search within 7 % of the exhaustive optimum "
          "at 1.5 % of its solves.", "",
          "| candidates | number | time s | best partition | best total |", "|---|---|---|---|---|"]
    for label, (num, dt, best) in parts.items():
        L.append(f"| {label} | {num} | {dt:.1f} | "
                 f"{list(best.partition) if best else 'none'} | "
                 f"{_fmt(best.total, 2) if best else 'n/a'} |")
    L += ["", "FJM extension strategy (optimised plans, full simulation of each):", "",
          "| problem | " + " | ".join(f"ES{k} peak mN" for k in range(1, 5)) + " |",
          "|---|---|---|---|---|"]
    for r in plans:
        if r["strategies"]:
            cells = {s["strategy"]: (_fmt(s["peak_mN"], 1)
                                     + (f" ({s['rejected']})" if s.get("rejected") else ""))
                     for s in r["strategies"]}
            L.append(f"| {r['name']} | " + " | ".join(cells.get(f"ES{k}", _fmt(None, 1))
                                                      for k in range(1, 5)) + " |")
    L += ["", "## Solve time against path length", "",
          "Serpentine 20 mm channel traced by an n-segment chain (0, 0, +10 x 4, 0, 0, "
          "-10 x 4 deg, repeated), DP partition, clearance force model, from the reference "
          "bends; median of 3 solves.  'IPOPT solves' = 1 + the region re-assignments "
          "(the solution moved sample points to other tube samples' regions, so the NLP is "
          "solved again from it, with its multipliers); iterations are summed over them.  "
          "Cold solves use IPOPT's adaptive barrier update, re-solves a warm start from the "
          "previous multipliers (measured before commit fe55f63, which made that "
          "change: 30 / 35 / 33 / 36 / 48 / 110 iterations, 200 segments 361 ms).", "",
          "| segments | variables | constraints | build s | solve ms [min-max] | "
          "iterations | IPOPT solves | ms / iteration | cycles | status |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for n, nv, ng, b, t, (lo, hi), it, st, nc, ns in scal:
        L.append(f"| {n} | {nv} | {ng} | {b:.2f} | {t * 1e3:.0f} [{lo * 1e3:.0f}-{hi * 1e3:.0f}] "
                 f"| {it} | {ns} | {t * 1e3 / max(it, 1):.2f} | {nc} | {st} |")
    L += ["", f"Total benchmark time {time.perf_counter() - t_all:.0f} s.", ""]
    _LAST.update({"plans": plans, "cli": cli, "scaling": scal})
    return "\n".join(L)


def summary_lines() -> list[str]:
    out = []
    for r in _LAST.get("plans", []):
        npk, opk, tpk = r["naive"][0], r["opt"][0], r["tdcr"][0]
        if math.isfinite(opk) and math.isfinite(npk):
            out.append(f"- {r['name']}: peak {opk:.0f} mN optimised vs {npk:.0f} naive, "
                       f"{tpk:.0f} tendon-only; duration {r['dur']:.0f} s vs "
                       f"{r['naive_dur']:.0f} s")
    for name, label, rs in _LAST.get("cli", []):
        if label == CLI_CONFIGS[0][0]:
            out.append(f"- `jsnake plan {name}`: {_med([r[0] for r in rs]):.2f} s wall")
        elif label == "--effort fast":
            out.append(f"- `jsnake plan {name} --effort fast`: "
                       f"{_med([r[0] for r in rs]):.2f} s wall")
    return out


def cost_curve() -> list[dict]:
    """Solve time against path length (the scaling rows) for ``bench/cost_vs_length.png``
    (hook documented in planner/benchmarks/__init__.py; added by the preview engineer)."""
    seg_mm = 15.0
    out = []
    for n, _nv, _ng, build, t, (lo, hi), _it, _st, _nc, _ns in _LAST.get("scaling", []):
        out.append({"series": "plan: NLP solve", "length_mm": n * seg_mm, "cost": t,
                    "lo": lo, "hi": hi, "cost_unit": "s"})
        out.append({"series": "plan: NLP build", "length_mm": n * seg_mm, "cost": build,
                    "cost_unit": "s"})
    return out
