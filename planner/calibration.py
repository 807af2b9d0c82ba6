"""Calibration of the mechanics model to the given rows of the paper's Table II.

Only the C-Gentle and S-Sharp rows of Table II are given (the other two are
withheld and are what the model is judged on); ``planner/data/paper_table2.json``
holds exactly those rows.  :func:`fit` adjusts the few uncertain parameters
(:data:`planner.mechanics.params.FITTED`) with a deterministic pattern search in
log space from the built-in defaults (fixed start, fixed step schedule, no
randomness), so ``jsnake calibrate`` is reproducible.  :func:`compare` gives the
cell-by-cell comparison that ``docs/calibration.md`` shows.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from . import units
from .errors import BadInputError

COLUMNS = ("Tendon", "ES1", "ES2", "ES3", "ES4")
PHASES = ("phase1", "phase2", "phase3")
CHECKPOINTS = ("bottom", "middle", "top")

#: A numeric cell missed by more than this factor costs as much as this factor.
CELL_COST_CAP = 3.0

#: Search bounds (SI) of the fitted parameters.
BOUNDS = {
    "k_body": (2e-4, 0.2),
    "k_jammed": (2e-3, 20.0),
    "fjm_friction_per_rad": (1e-3, 20.0),
    "fjm_offset_friction": (1.0, 2e4),
    "steer_error": (1e-3, 0.2),
    "paper_rig_clearance": (1e-4, 0.015),
    "k_tendon": (5e3, 1e6),
    "tendon_max_tension": (0.2, 10.0),
    "jammed_lock_fraction": (1e-3, 0.98),
}


def load_paper_table() -> dict:
    """The given rows of Table II (``planner/data/paper_table2.json``)."""
    res = resources.files("planner").joinpath("data/paper_table2.json")
    return json.loads(res.read_text())


def resolve_problem(path: str, problems_dir=None) -> Path:
    """Locate a scenario's problem file (as named in the table file)."""
    cands = []
    if problems_dir is not None:
        cands.append(Path(problems_dir) / Path(path).name)
    cands += [Path(path), Path(__file__).resolve().parent.parent / path]
    for c in cands:
        if c.is_file():
            return c
    raise BadInputError(
        f"cannot find the problem file {path!r} of a calibration scenario (looked in "
        f"{', '.join(str(c) for c in cands)}). Run from the repository root or pass "
        "--problems-dir.")


@dataclass
class Scenario:
    name: str
    problem: object
    bends: np.ndarray
    directions: np.ndarray
    cells: dict
    problems_dir: object = None


#: Channels of Sec. V-A's shape-conservation test (Fig. 3 D: C, S, spiral) and the range
#: of lambda_FTL after 4 segments the paper measured on them.
LAMBDA_CHANNELS = ("c_gentle.toml", "s_sharp.toml", "spiral_sharp.toml")
LAMBDA_RANGE = (0.09, 0.2)


def load_scenarios(problems_dir=None) -> list[Scenario]:
    from .problem import load_problem
    table = load_paper_table()
    out = []
    for name, sc in table["scenarios"].items():
        prob = load_problem(resolve_problem(sc["problem"], problems_dir))
        sb = np.asarray(prob.reference_bends(), float).ravel()
        out.append(Scenario(name, prob, np.abs(sb), np.where(sb >= 0, 0.0, math.pi),
                            sc["cells"], problems_dir))
    return out


def model_tables(params, scenario: Scenario) -> dict:
    """{column: forces table (N)} of the model on one scenario (Tendon, ES1..ES4)."""
    from .mechanics import simulate
    out = {}
    for col in COLUMNS:
        mode = "tdcr" if col == "Tendon" else "fjm"
        pred = simulate(scenario.problem, scenario.bends, scenario.directions, mode=mode,
                        strategy=None if mode == "tdcr" else col, params=params,
                        record_rects=False)
        out[col] = pred.forces
        out.setdefault(PEAK_KEY, {})[col] = pred.metrics["peak_wall_force_n"]
    return out


#: Key of the per-column peak wall force (N) in :func:`model_tables`' result.
PEAK_KEY = "_peak_wall_force_n"


def trend_cost(tables: dict) -> float:
    """Objective term of the paper's trend on the model's *peak* wall force (the
    optimiser's objective): Fig. 4 caption, "significantly lower forces exerted by
    FJM-assisted operations across all scenarios" -- every ES column's peak below the
    tendon-only peak of the same scenario; an ES peak above it costs like a numeric
    cell missed by the same factor."""
    pk = tables.get(PEAK_KEY, {})
    t = pk.get("Tendon", 0.0)
    cost = 0.0
    for col in COLUMNS[1:]:
        v = pk.get(col)
        if v is not None and t > 0 and v >= t:
            x = min(math.log(v / t), math.log(CELL_COST_CAP))
            cost += (x / math.log(1.25)) ** 2
    return cost


def compare(scenario: Scenario, tables: dict) -> list[dict]:
    """Cell-by-cell comparison (mN): paper cell, model value, within 1 sd, ratio."""
    rows = []
    for cp, phases in scenario.cells.items():
        for ph, cols in phases.items():
            for col, cell in cols.items():
                v = tables[col].get(cp, {}).get(ph)
                model = None if v is None else float(units.n_to_mn(v))
                row = {"scenario": scenario.name, "checkpoint": cp, "phase": ph,
                       "column": col, "paper": cell, "model_mN": model}
                if isinstance(cell, dict):
                    m, sd = cell["mean_mN"], cell["sd_mN"]
                    row["within_sd"] = model is not None and abs(model - m) <= sd
                    row["ratio"] = (model / m) if model is not None else None
                elif cell == "NT":
                    row["within_sd"] = model is not None and model == 0.0
                    row["ratio"] = None
                else:  # "--"
                    row["within_sd"] = model is None
                    row["ratio"] = None
                rows.append(row)
    return rows


def cell_cost(row: dict) -> float:
    """Objective contribution of one cell (dimensionless)."""
    cell, model = row["paper"], row["model_mN"]
    if isinstance(cell, dict):
        m = cell["mean_mN"]
        v = 0.0 if model is None else model
        # a miss beyond a factor CELL_COST_CAP counts as that factor: the few cells the
        # model cannot reach (docs/calibration.md) must not drown the others in the fit
        x = min(abs(math.log((v + 2.0) / (m + 2.0))), math.log(CELL_COST_CAP))
        return (x / math.log(1.25)) ** 2
    if cell == "NT":
        # a touch of 20 mN (about one standard deviation of Table II) counts like a
        # numeric cell missed by a factor 1.25
        return 0.0 if not model else min(model / 20.0, math.log(CELL_COST_CAP)
                                         / math.log(1.25)) ** 2
    return 0.0


def _lambda_routes(problems_dir=None):
    """(problem, bends (n,) rad, directions (n,) rad) of the reference route of every
    LAMBDA_CHANNELS problem that is found (missing ones are skipped)."""
    from .problem import load_problem
    for name in LAMBDA_CHANNELS:
        try:
            prob = load_problem(resolve_problem(f"problems/{name}", problems_dir))
        except BadInputError:
            continue
        sb = np.asarray(prob.reference_bends(), float)
        yield prob, np.abs(sb), np.where(sb >= 0, 0.0, math.pi)


def lambda_values(params, problems_dir=None) -> dict:
    """{channel name: lambda_FTL after 4 segments} of the model (FJM mode, ES1)."""
    from .mechanics import simulate
    return {prob.name: simulate(prob, b, d, params=params).metrics["lambda_ftl"]
            for prob, b, d in _lambda_routes(problems_dir)}


def lambda_cost(lams: dict) -> float:
    """Objective term of Sec. V-A: lambda_FTL "ranges from 0.09 to 0.2 after 4 segments
    extension" on the C, S and spiral channels; a value outside costs (distance / 0.02)^2
    (0.02 outside counts like a numeric cell missed by a factor 1.25)."""
    lo, hi = LAMBDA_RANGE
    return float(sum((max(v - hi, lo - v, 0.0) / 0.02) ** 2 for v in lams.values()
                     if math.isfinite(v)))


def objective(params, scenarios) -> tuple[float, list]:
    """Sum of :func:`cell_cost` over the given cells, :func:`trend_cost` per scenario and
    :func:`lambda_cost`; the rows of :func:`compare` (peak wall forces in rows of
    checkpoint ``"peak"``, lambda_FTL in rows of checkpoint ``"lambda"``)."""
    rows, extra = [], 0.0
    if scenarios:
        lams = lambda_values(params, scenarios[0].problems_dir)
        extra += lambda_cost(lams)
        for nm, v in lams.items():
            rows.append({"scenario": nm, "checkpoint": "lambda", "phase": "all",
                         "column": "ES1", "paper": None, "model_mN": float(v),
                         "within_sd": None, "ratio": None})
    for sc in scenarios:
        tab = model_tables(params, sc)
        rows += compare(sc, tab)
        extra += trend_cost(tab)
        for col, v in tab.get(PEAK_KEY, {}).items():
            rows.append({"scenario": sc.name, "checkpoint": "peak", "phase": "all",
                         "column": col, "paper": None, "model_mN": float(units.n_to_mn(v)),
                         "within_sd": None, "ratio": None})
    return float(sum(cell_cost(r) for r in rows) + extra), rows


def _to_x(params, names):
    return np.array([math.log(getattr(params, n)) for n in names])


def _from_x(params, names, x):
    kw = {}
    for n, v in zip(names, x, strict=True):
        lo, hi = BOUNDS[n]
        kw[n] = float(min(max(math.exp(v), lo), hi))
    return params.with_values(**kw)


def fit(start, scenarios, names=None, max_evals: int = 80, step0: float = 0.7,
        step_min: float = 0.08, progress=None):
    """Deterministic pattern (compass) search in log-parameter space.

    Returns (best params, best cost, history [(evals, cost)]).  Fixed start, fixed
    coordinate order and step schedule: reproducible."""
    names = list(names or BOUNDS)
    x = _to_x(start, names)
    best, _rows = objective(_from_x(start, names, x), scenarios)
    evals, hist, step = 1, [(1, best)], step0
    while step >= step_min and evals < max_evals:
        improved = False
        for i in range(len(names)):
            for sgn in (+1.0, -1.0):
                if evals >= max_evals:
                    break
                xt = x.copy()
                xt[i] += sgn * step
                lo, hi = BOUNDS[names[i]]
                xt[i] = min(max(xt[i], math.log(lo)), math.log(hi))
                if xt[i] == x[i]:
                    continue
                c, _ = objective(_from_x(start, names, xt), scenarios)
                evals += 1
                if c < best - 1e-9:
                    best, x, improved = c, xt, True
                    hist.append((evals, best))
                    if progress:
                        progress(f"eval {evals}: cost {best:.3f} "
                                 f"({names[i]} -> {math.exp(xt[i]):.4g})")
                    break
        if not improved:
            step *= 0.5
    return _from_x(start, names, x), best, hist


def provenance(cost, hist, names) -> dict:
    return {"method": "jsnake calibrate: deterministic compass search in log space "
                      "from the built-in defaults",
            "fitted": list(names), "objective": round(float(cost), 4),
            "evaluations": int(hist[-1][0]) if hist else 0,
            "data": "Table II, rows C-Gentle and S-Sharp only (planner/data/paper_table2.json)",
            "date": time.strftime("%Y-%m-%d")}


def trend_report(rows) -> list[str]:
    """Markdown lines: the paper's trends checked on the model's cells (Sec. V-B)."""
    by = {}
    for r in rows:
        if r["checkpoint"] in ("peak", "lambda"):
            continue
        by.setdefault((r["scenario"], r["checkpoint"], r["phase"]), {})[r["column"]] = r
    lines = ["", "## Trends (Sec. V-B)", "",
             "| scenario | checkpoint | phase | paper: FJM < tendon | model tendon | model "
             "ES1..ES4 | FJM < tendon | ES spread (max-min)/mean |",
             "|---|---|---|---|---|---|---|---|"]
    for (sc, cp, ph), cols in by.items():
        t = cols["Tendon"]
        es = [cols[c] for c in COLUMNS[1:]]
        if not isinstance(t["paper"], dict):
            continue
        vt = t["model_mN"] or 0.0
        ve = [e["model_mN"] or 0.0 for e in es]
        spread = (max(ve) - min(ve)) / (sum(ve) / len(ve)) if sum(ve) > 0 else 0.0
        lines.append(f"| {sc} | {cp} | {ph[-1]} | yes | {vt:.0f} | "
                     f"{' / '.join(f'{v:.0f}' for v in ve)} | "
                     f"{'yes' if all(v < vt for v in ve) else 'no'} | {spread:.2f} |")
    return lines


def lambda_report(params, problems_dir=None) -> list[str]:
    """Markdown lines: lambda_FTL after a 4-segment extension on the C, S and spiral
    channels (Sec. V-A: the paper measured 0.09-0.2), for the model and for an ideal
    follow-the-leader body (no compliance, no friction, exact steering), which shows the
    floor the rectangle silhouette and the straight advance of each new head give."""
    from .mechanics import simulate
    ideal = params.with_values(k_jammed=50.0, k_body=1e-4, steer_error=0.0,
                               fjm_friction_per_rad=0.0, fjm_offset_friction=0.0,
                               k_tendon=1e9, mu_wall=0.0, jammed_lock_fraction=0.98,
                               tendon_max_tension=1e3, fjm_channel_play=0.0)
    lines = ["", "## Shape conservation: lambda_FTL after 4 segments (Sec. V-A, Fig. 3 D)", "",
             "| channel | model | ideal FTL body | paper range |", "|---|---|---|---|"]
    for prob, b, d in _lambda_routes(problems_dir):
        lam = simulate(prob, b, d, params=params).metrics["lambda_ftl"]
        lam0 = simulate(prob, b, d, params=ideal).metrics["lambda_ftl"]
        lines.append(f"| {prob.name} | {lam:.3f} | {lam0:.3f} | 0.09-0.2 |")
    lines += ["", "The ideal column is a body that keeps its jammed shape exactly (jammed "
              "stiffness 50 N m/rad, a limp vented head, no friction, no play, no tension "
              "cap) and is steered without error: its lambda_FTL is not zero because each "
              "new head advances straight before it is steered (Fig. 1 A2, steps 2-3) and "
              "the rigid 15 mm segments' corners sweep the bends (0.06-0.10, the floor of "
              "the paper's 0.09-0.2).  The model adds its fitted under-steer `steer_error` "
              "(every joint jammed short of its bend: the heading deficit grows along a C), "
              "the creep of the straight lead-in joints under the steering tension, and the "
              "tension cap near 15 deg.  Since M3 the objective includes the paper's range "
              "(`lambda_cost`; Sec. V-A is given data, not a withheld row)."]
    return lines


def _fmt_cell(cell) -> str:
    if isinstance(cell, dict):
        return f"{cell['mean_mN']:.0f} ± {cell['sd_mN']:.0f}"
    return str(cell)


def _fmt_model(v) -> str:
    if v is None:
        return "--"
    if v == 0:
        return "NT"
    return f"{v:.0f}"


def render_markdown(rows, params, cost, extra_lines=()) -> str:
    """docs/calibration.md: the fit cell by cell, paper vs model."""
    lines = ["# Calibration of the wall-force model", "",
             "Generated by `jsnake calibrate` (do not edit by hand).  Data: the given rows of "
             "Table II (C-Gentle, S-Sharp) in `planner/data/paper_table2.json`; the withheld "
             "rows are not used.  Model: `planner/mechanics` (docs/mechanics.md), parameters "
             f"version `{params.version}` in `planner/data/mechanics_params.json`.", "",
             "## Fitted parameters", "", "| parameter | value (SI) |", "|---|---|"]
    from .mechanics.params import FITTED
    for n in FITTED:
        lines.append(f"| `{n}` | {getattr(params, n):.5g} |")
    lines += [f"| objective | {cost:.3f} |", "",
              "## Cell by cell (mN)", "",
              "`ok` = within the paper's ±1 sd (numbers), NT reproduced, or -- reproduced; "
              "ratio = model / paper mean.", "",
              "| scenario | checkpoint | phase | column | paper | model | ok | ratio |",
              "|---|---|---|---|---|---|---|---|"]
    n_num = n_sd = n_15 = n_nt = n_nt_ok = 0
    peaks = [r for r in rows if r["checkpoint"] == "peak"]
    rows = [r for r in rows if r["checkpoint"] not in ("peak", "lambda")]
    for r in rows:
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.2f}"
        lines.append(f"| {r['scenario']} | {r['checkpoint']} | {r['phase'][-1]} | "
                     f"{r['column']} | {_fmt_cell(r['paper'])} | {_fmt_model(r['model_mN'])} | "
                     f"{'yes' if r['within_sd'] else 'no'} | {ratio} |")
        if isinstance(r["paper"], dict):
            n_num += 1
            n_sd += bool(r["within_sd"])
            if r["ratio"] is not None and 1 / 1.5 <= r["ratio"] <= 1.5:
                n_15 += 1
        elif r["paper"] == "NT":
            n_nt += 1
            n_nt_ok += bool(r["within_sd"])
    if peaks:
        lines += ["", "## Peak wall force (mN, the optimiser's objective)", "",
                  "Fig. 4 caption: \"significantly lower forces exerted by FJM-assisted "
                  "operations across all scenarios\"; the objective adds a cost for every ES "
                  "column whose peak is not below the tendon-only peak (`trend_cost`).", "",
                  "| scenario | " + " | ".join(COLUMNS) + " | FJM < tendon |",
                  "|---|" + "---|" * (len(COLUMNS) + 1)]
        for sc in dict.fromkeys(r["scenario"] for r in peaks):
            v = {r["column"]: r["model_mN"] for r in peaks if r["scenario"] == sc}
            ok = all(v[c] < v["Tendon"] for c in COLUMNS[1:])
            lines.append(f"| {sc} | " + " | ".join(f"{v[c]:.0f}" for c in COLUMNS)
                         + f" | {'yes' if ok else 'no'} |")
    lines += ["", "## Reading the fit", "",
              "- The objective: over the given cells, (ln((model+2)/(paper+2)) / ln 1.25)^2 "
              "for numbers and (model / 20 mN)^2 for NT cells, each capped at the cost of a "
              "factor-3 miss (for an NT cell: a touch of ~98 mN) (M3: the S-Sharp "
              "tendon-only bottom cells, which the model cannot "
              "reach, cost ~350 each and drowned the rest); plus the peak-force trend "
              "(`trend_cost`, Fig. 4) and lambda_FTL outside 0.09-0.2 (`lambda_cost`, "
              "Sec. V-A).  NT = a segment mean below 5 mN (assumed sensor floor).",
              "- Model changes since the previous fit (docs/mechanics.md, M3): steering "
              "servo in FJM mode with a tension cap (the eq. (1) pull of M2 steered the "
              "15 deg heads to 10.3 deg), FJM friction as an internal force pair (M2's "
              "unbalanced rail friction bowed the advancing body outwards), the jam after "
              "an extension records the shape at rest, a dead band for the rails' tips "
              "(FJM channel play), and `jammed_lock_fraction`, which frees the vented "
              "stiffness from the fixed 35x ratio (M2: the tendon-only and FJM cells "
              "competed through it).",
              "- S-Sharp tendon-only bottom ring (129-249 mN): the ring sits at s = 15 mm, "
              "the distal pole of the first segment, which pivots about the entry; it is "
              "touched only if joint 0 turns by >= 9.5 deg (2.5 mm over 15 mm), which the "
              "soft body wedged in the S does not do.  The paper gives no distance from the "
              "actuator to its bottom ring (\"at the beginning ... of the pathway\", "
              "Sec. V-B), so the problem files were left alone.",
              "- C-Gentle top ring (Table II: NT): the FJM body reaches the end of the C "
              "with the heading deficit of the under-steer and the lead-in creep, so its "
              "straight head presses the top ring in phase III.",
              "- The compass search from the built-in defaults is local: the objective is "
              "rugged (contact switches), and the S-Sharp ES cells move by a factor 5 "
              "between neighbouring stiffnesses."]
    lines += ["", "## Summary", "",
              f"- numeric cells within ±1 sd: {n_sd} / {n_num}",
              f"- numeric cells within a factor 1.5: {n_15} / {n_num}",
              f"- no-touch cells reproduced: {n_nt_ok} / {n_nt}", *extra_lines, ""]
    return "\n".join(lines)
