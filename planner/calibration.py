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


def model_tables(params, scenario: Scenario, columns=COLUMNS) -> dict:
    """{column: forces table (N)} of the model on one scenario for ``columns`` (default
    Tendon, ES1..ES4); ``PEAK_KEY``: {column: peak wall force (N)}; ``UNCONV_KEY``: the
    number of unconverged states over the columns' simulations."""
    from .mechanics import simulate
    out = {PEAK_KEY: {}, UNCONV_KEY: 0}
    for col in columns:
        mode = "tdcr" if col == "Tendon" else "fjm"
        pred = simulate(scenario.problem, scenario.bends, scenario.directions, mode=mode,
                        strategy=None if mode == "tdcr" else col, params=params,
                        record_rects=False)
        out[col] = pred.forces
        out[PEAK_KEY][col] = pred.metrics["peak_wall_force_n"]
        out[UNCONV_KEY] += int(pred.diagnostics.get("unconverged_states", 0))
    return out


#: Key of the per-column peak wall force (N) in :func:`model_tables`' result.
PEAK_KEY = "_peak_wall_force_n"
#: Key of the unconverged-state count in :func:`model_tables`' result.
UNCONV_KEY = "_unconverged_states"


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
                if col not in tables:          # e.g. the tendon-only grid's Tendon column
                    continue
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


def fit(start, scenarios, names=None, max_evals: int = 200, step0: float = 0.7,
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
              "- Model changes since the previous fit (docs/mechanics.md, M3.1, "
              "Numerics): a ring in the gap between two rolling caps is felt by the nearer "
              "segment end (it was felt by none, and the sample assignment flipped), a "
              "state whose assignment does not settle is solved once more before it is "
              "recorded (it was recorded at a never-solved assignment: the M3 fit's "
              "S-Sharp FJM cells came from such states), 6 advance sub-steps per segment "
              "instead of 3 (the peaks were sampled 22-24 % low), and 200 evaluations "
              "of the search instead of 80 (still improving at 80).",
              "- Before (M3): steering "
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
              "between neighbouring stiffnesses.",
              "- How the cells depend on the rig unknowns the paper does not give (ring "
              "positions, the pathway between the rings, the vented stiffness): "
              "docs/rig-sensitivity.md (`jsnake calibrate --sensitivity`; a study, nothing "
              "refitted)."]
    lines += ["", "## Summary", "",
              f"- numeric cells within ±1 sd: {n_sd} / {n_num}",
              f"- numeric cells within a factor 1.5: {n_15} / {n_num}",
              f"- no-touch cells reproduced: {n_nt_ok} / {n_nt}", *extra_lines, ""]
    return "\n".join(lines)


# ----------------------------------------------------------------- rig sensitivity study
#
# The paper gives no drawing of its test rig (Sec. V-B: three 20 mm rings "at the
# beginning, middle, and end of the pathway"); the problem files are a reconstruction
# (problems/c_gentle.toml, s_sharp.toml).  The study below varies the rig unknowns one at
# a time, in memory, on copies of the two given scenarios, with every other parameter at
# its calibrated value, and counts the cells the model then reproduces.  It is a study,
# not a refit: nothing it computes is written to the parameters or the problem files.


def scenario_variant(scenario: Scenario, ring_s_mm: dict | None = None) -> Scenario:
    """A copy of ``scenario`` whose checkpoint rings sit at route arc lengths
    ``ring_s_mm`` ({ring name: s in mm}, the problem file's ``s_mm``); the problem file
    is re-read and rebuilt in memory (``problem_from_dict``), never written."""
    import copy
    import tomllib

    from .problem import problem_from_dict
    if not ring_s_mm:
        return scenario
    src = Path(scenario.problem.file)
    data = copy.deepcopy(tomllib.loads(src.read_text(encoding="utf-8")))
    names = {cp.get("name") for cp in data.get("checkpoint", [])}
    unknown = set(ring_s_mm) - names
    if unknown:
        raise BadInputError(f"{src}: no checkpoint named {sorted(unknown)} to move (the "
                            f"problem has {sorted(names)}).")
    for cp in data["checkpoint"]:
        if cp["name"] in ring_s_mm:
            cp["s_mm"] = float(ring_s_mm[cp["name"]])
    prob = problem_from_dict(data, file=f"{src} (in-memory variant)", base_dir=src.parent)
    return Scenario(scenario.name, prob, scenario.bends, scenario.directions,
                    scenario.cells, scenario.problems_dir)


def ring_s_mm(scenario: Scenario) -> dict:
    """{ring name: route arc length in mm} of a scenario's checkpoints."""
    return {cp.name: float(units.m_to_mm(cp.s)) for cp in scenario.problem.checkpoints}


@dataclass(frozen=True)
class Unknown:
    """One rig unknown of the sensitivity study: ``key`` (short name), ``label`` (what it
    is, with unit), ``values`` (in the label's unit), ``kind`` "ring" (``ring`` names the
    checkpoint; values are offsets in mm from the problem file's s_mm, or absolute s_mm
    with ``absolute``) or "param" (``param`` names a MechanicsParams field; ``scale`` maps
    a value to SI)."""

    key: str
    label: str
    values: tuple
    kind: str
    ring: str = ""
    param: str = ""
    scale: float = 1.0
    absolute: bool = False
    source: str = ""
    numerics: bool = False     # a check of the model's discretisation, not a rig unknown
    measure: str = ""          # what the lab would measure to fix it


#: The rig unknowns the study varies (docs/rig-sensitivity.md).
UNKNOWNS = (
    Unknown("bottom_ring", "bottom ring: distance from the entry s_mm (mm)",
            (7.5, 15.0, 22.5, 30.0, 37.5, 45.0), "ring", ring="bottom", absolute=True,
            measure="path length from the actuator's exit (the body's first free joint) to "
                    "the bottom ring's centre",
            source="Sec. V-B: 'at the beginning ... of the pathway'; problem files: 15 mm"),
    Unknown("middle_ring", "middle ring: offset from the problem file's s_mm (mm)",
            (-15.0, -7.5, 0.0, 7.5, 15.0), "ring", ring="middle",
            measure="path length from the actuator's exit to the middle ring's centre",
            source="Sec. V-B: 'middle'; problem files: half the route"),
    Unknown("top_ring", "top ring: offset from the problem file's s_mm (mm)",
            (-15.0, -7.5, 0.0, 7.5, 15.0), "ring", ring="top",
            measure="path length from the actuator's exit to the top ring's centre",
            source="Sec. V-B: 'end of the pathway'; problem files: one segment before the "
                   "end"),
    Unknown("clearance", "pathway clearance beyond the rings, `paper_rig_clearance` (mm)",
            (0.5, 1.0, 2.0, 3.0, 4.2, 6.0, 8.0, 12.0), "param", param="paper_rig_clearance",
            scale=1e-3, measure="inner width of the pathway between the rings (a drawing of "
                                "the rig)",
            source="not in the paper; fitted (docs/calibration.md)"),
    Unknown("lock_fraction", "vented stiffness: `jammed_lock_fraction` (-)",
            (0.0, 0.15, 0.3, 0.5, 0.7, 0.85, 0.95), "param", param="jammed_lock_fraction",
            measure="bending stiffness per joint of the robot with its four FJMs vented "
                    "(cantilever load vs tip deflection)",
            source="Sec. IV-A 3400 % is the FJM's own ratio; fitted (docs/calibration.md)"),
    Unknown("k_body", "vented stiffness: `k_body` (mN m/rad)",
            (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0), "param", param="k_body",
            scale=1e-3, measure="the same cantilever test without FJMs (body alone)",
            source="not in the paper; fitted (docs/calibration.md)"),
    Unknown("substeps", "numerics check: advance sub-steps per segment (-)", (3, 6, 12, 24),
            "param", param="substeps_per_segment",
            source="fixed 6 (docs/mechanics.md, Numerics; 3 before M3.1); not a rig unknown",
            numerics=True),
)


def _count(rows) -> dict:
    """Cell counts of :func:`compare` rows: within 1 sd, within x1.5 (numeric cells), NT
    cells reproduced."""
    out = {"n_num": 0, "sd": 0, "x15": 0, "n_nt": 0, "nt": 0,
           "n_num_t": 0, "sd_t": 0, "x15_t": 0}
    for r in rows:
        if isinstance(r["paper"], dict):
            ok15 = r["ratio"] is not None and 1 / 1.5 <= r["ratio"] <= 1.5
            out["n_num"] += 1
            out["sd"] += bool(r["within_sd"])
            out["x15"] += ok15
            if r["column"] == "Tendon":
                out["n_num_t"] += 1
                out["sd_t"] += bool(r["within_sd"])
                out["x15_t"] += ok15
        elif r["paper"] == "NT":
            out["n_nt"] += 1
            out["nt"] += bool(r["within_sd"])
    return out


def _variant_inputs(unk: Unknown, value, params, scenarios):
    """(params, scenarios) of one value of an unknown (in memory)."""
    if unk.kind == "param":
        v = float(value) * unk.scale
        if isinstance(getattr(params, unk.param), int):
            v = int(round(v))
        return params.with_values(**{unk.param: v}), scenarios
    out = []
    for sc in scenarios:
        base = ring_s_mm(sc)[unk.ring]
        s = float(value) if unk.absolute else base + float(value)
        # a ring must lie on the route: clipped half its thickness inside either end
        route = float(units.m_to_mm(sc.problem.route_length))
        half = max(float(units.m_to_mm(cp.thickness)) for cp in sc.problem.checkpoints) / 2
        s = min(max(s, half), route - half)
        out.append(scenario_variant(sc, {unk.ring: s}))
    return params, out


def sensitivity_study(params, scenarios, unknowns=UNKNOWNS, progress=None) -> list[dict]:
    """Run every value of every unknown on both given scenarios (all five columns).

    Returns one dict per (unknown, value): ``key``, ``value``, ``rows`` (the
    :func:`compare` rows of both scenarios, mN), ``counts`` (:func:`_count`), ``peaks``
    {scenario: {column: mN}}, ``lambda`` {channel: lambda_FTL} (parameter unknowns only:
    the ring positions do not change the shape), ``ring_s_mm`` {scenario: {ring: mm}} and
    ``unconverged`` (states that did not converge, summed).  The first record (key
    ``"shipped"``) is the model as shipped."""
    out = []
    shipped = Unknown("shipped", "shipped parameters and problem files", (1.0,), "param",
                      param="k_body", scale=params.k_body)
    for unk in (shipped, *unknowns):
        for value in unk.values:
            p, scs = _variant_inputs(unk, value, params, scenarios)
            rows, peaks, unconv = [], {}, 0
            for sc in scs:
                tab = model_tables(p, sc)
                peaks[sc.name] = {col: float(units.n_to_mn(v))
                                  for col, v in tab[PEAK_KEY].items()}
                unconv += tab[UNCONV_KEY]
                rows += compare(sc, tab)
            lam = lambda_values(p, scenarios[0].problems_dir) if unk.kind == "param" else {}
            rec = {"key": unk.key, "value": value, "rows": rows, "counts": _count(rows),
                   "peaks": peaks, "lambda": lam, "unconverged": unconv,
                   "ring_s_mm": {sc.name: ring_s_mm(sc) for sc in scs}}
            out.append(rec)
            if progress:
                c = rec["counts"]
                progress(f"{unk.key} = {value:g}: {c['sd']}/{c['n_num']} within 1 sd, "
                         f"{c['x15']}/{c['n_num']} within x1.5, NT {c['nt']}/{c['n_nt']}")
    return out


def _groups(scenario_name: str, rows) -> list[tuple]:
    """(checkpoint, phase) groups of a scenario that hold a numeric paper cell, in table
    order."""
    seen = []
    for r in rows:
        if r["scenario"] == scenario_name and isinstance(r["paper"], dict):
            g = (r["checkpoint"], r["phase"])
            if g not in seen:
                seen.append(g)
    return seen


def _group_text(rows, sc, cp, ph, key) -> str:
    """'T <tendon> / ES <min>-<max>' of one group (key "paper" or "model_mN")."""
    sel = {r["column"]: r for r in rows
           if r["scenario"] == sc and r["checkpoint"] == cp and r["phase"] == ph}

    def one(r):
        v = r[key]
        if key == "paper":
            return (f"{v['mean_mN']:.0f}±{v['sd_mN']:.0f}" if isinstance(v, dict) else str(v))
        s = _fmt_model(v)
        if isinstance(r["paper"], dict):
            s += "*" if r["within_sd"] else ""
        elif r["paper"] == "NT" and v:
            s += "!"
        return s

    t = one(sel["Tendon"])
    es = [one(sel[c]) for c in COLUMNS[1:]]
    if key == "paper" and isinstance(sel["ES1"]["paper"], dict):
        ms = [sel[c]["paper"]["mean_mN"] for c in COLUMNS[1:]]
        es_txt = f"{min(ms):.0f}-{max(ms):.0f}"
    else:
        es_txt = es[0] if len(set(es)) == 1 else f"{es[0]}/{es[1]}/{es[2]}/{es[3]}"
    return f"T {t} · ES {es_txt}"


def _nt_misses(rows) -> str:
    """The NT cells the model touches: 'C-Gentle top III: T 234, ES 133-143'."""
    by = {}
    for r in rows:
        if r["paper"] == "NT" and r["model_mN"]:
            by.setdefault((r["scenario"], r["checkpoint"], r["phase"]), {})[r["column"]] = \
                r["model_mN"]
    parts = []
    for (sc, cp, ph), cols in by.items():
        t = cols.pop("Tendon", None)
        txt = f"{sc.split('-')[0][0]}-{sc.split('-')[1][:2]} {cp} {ph[-1]}:"
        if t is not None:
            txt += f" T {t:.0f}"
        if cols:
            txt += f" ES {min(cols.values()):.0f}-{max(cols.values()):.0f} ({len(cols)})"
        parts.append(txt)
    return "; ".join(parts) if parts else "none"


def _decides(recs) -> list[str]:
    """The cells whose verdict (within 1 sd / NT reproduced) changes over an unknown's
    range: 'S-Sharp bottom I Tendon (NT .. 133)'."""
    cells = {}
    for rec in recs:
        for r in rec["rows"]:
            if r["paper"] == "--":
                continue
            k = (r["scenario"], r["checkpoint"], r["phase"], r["column"])
            cells.setdefault(k, []).append((bool(r["within_sd"]), r["model_mN"] or 0.0))
    out = []
    for (sc, cp, ph, col), vals in cells.items():
        if len({ok for ok, _ in vals}) > 1:
            lo, hi = min(v for _, v in vals), max(v for _, v in vals)
            out.append(f"{sc} {cp} {ph[-1]} {col} ({_fmt_model(lo)} .. {_fmt_model(hi)} mN)")
    return out


def render_sensitivity(study, params, unknowns=UNKNOWNS, seconds: float | None = None,
                       grid_rows=()) -> str:
    """docs/rig-sensitivity.md: one table per unknown (cells within 1 sd / x1.5 / NT and
    the numeric groups of both scenarios), the cells each unknown decides."""
    scen = list(dict.fromkeys(r["scenario"] for rec in study for r in rec["rows"]))
    first = study[0]["rows"]
    lines = ["# Rig sensitivity of the fitted wall-force model", "",
             "Generated by `jsnake calibrate --sensitivity` (do not edit by hand).  The paper "
             "gives no drawing of its test rig (Sec. V-B: three 20 mm force rings \"at the "
             "beginning, middle, and end of the pathway\"; no distance from the actuator, no "
             "pathway between the rings); the problem files are a reconstruction.  Each "
             "table varies one rig unknown on in-memory copies of the two given scenarios "
             "(C-Gentle, S-Sharp; the withheld rows are never used), every other parameter "
             f"at its calibrated value (parameters version `{params.version}`).  This is a "
             "study, not a refit: nothing here changes the shipped parameters or problem "
             "files, and no value in it is adopted without a measurement.", "",
             "Columns: counts over the given cells (20 numeric, 40 NT; `of them T`: the "
             "tendon-only numeric cells within 1 sd / x1.5); then per "
             "checkpoint/phase with a numeric paper cell: `T` tendon-only, `ES` ES1..ES4 "
             "(one number if all four agree), in mN; `*` = within the paper's 1 sd, `NT` = "
             "no touch (segment mean < 5 mN); `NT misses` = the paper's NT cells the model "
             "touches (`!`), with the forces.  `peak` = the largest contact force of any "
             "state (the optimiser's objective), tendon-only vs the largest ES column.", ""]
    base = next((r for r in study if r["key"] == "shipped"), None)
    if base is not None:
        c = base["counts"]
        lines += [f"Shipped model: {c['sd']} / {c['n_num']} numeric cells within 1 sd, "
                  f"{c['x15']} / {c['n_num']} within x1.5 -- of the {c['n_num_t']} "
                  f"tendon-only cells {c['sd_t']} within 1 sd and {c['x15_t']} within x1.5, "
                  f"of the {c['n_num'] - c['n_num_t']} FJM (ES) cells {c['sd'] - c['sd_t']} "
                  f"and {c['x15'] - c['x15_t']} -- and {c['nt']} / {c['n_nt']} NT cells "
                  "kept.", ""]
    hdr = ["value", "1 sd", "x1.5", "of them T", "NT"]
    paper_row = ["paper", "", "", "", ""]
    groups = []
    for sc in scen:
        for cp, ph in _groups(sc, first):
            groups.append((sc, cp, ph))
            hdr.append(f"{sc} {cp} {ph[-1]}")
            paper_row.append(_group_text(first, sc, cp, ph, "paper"))
    hdr += ["NT misses", "peak T / max ES (C · S)"]
    paper_row += ["", ""]
    by_key = {}
    for rec in study:
        by_key.setdefault(rec["key"], []).append(rec)
    for unk in unknowns:
        recs = by_key.get(unk.key, [])
        if not recs:
            continue
        lam_cols = sorted(recs[0]["lambda"]) if recs[0]["lambda"] else []
        h = hdr + [f"λ {c}" for c in lam_cols]
        lines += [f"## {unk.label}", "", f"Source of the shipped value: {unk.source}.", "",
                  "| " + " | ".join(h) + " |", "|" + "---|" * len(h),
                  "| " + " | ".join(paper_row + ["0.09-0.2"] * len(lam_cols)) + " |"]
        for rec in recs:
            c = rec["counts"]
            val = f"{rec['value']:g}"
            if unk.kind == "ring":
                ss = sorted({f"{v[unk.ring]:.1f}" for v in rec["ring_s_mm"].values()})
                val += f" (s = {' / '.join(ss)} mm)" if not unk.absolute else ""
            elif unk.param in ("jammed_lock_fraction", "k_body"):
                pv = params.with_values(**{unk.param: float(rec["value"]) * unk.scale})
                kv = pv.k_body + 4 * pv.k_released
                val += f" (vented body {kv * 1e3:.1f} mN m/rad)"
            if rec["unconverged"]:
                val += f" [{rec['unconverged']} unconverged states]"
            cells = [_group_text(rec["rows"], sc, cp, ph, "model_mN") for sc, cp, ph in groups]
            pk = []
            for sc in scen:
                v = rec["peaks"].get(sc, {})
                if v:
                    pk.append(f"{v['Tendon']:.0f} / {max(v[k] for k in COLUMNS[1:]):.0f}")
            row = [val, f"{c['sd']}/{c['n_num']}", f"{c['x15']}/{c['n_num']}",
                   f"{c['sd_t']} / {c['x15_t']} of {c['n_num_t']}", f"{c['nt']}/{c['n_nt']}",
                   *cells, _nt_misses(rec["rows"]), " · ".join(pk)]
            row += [f"{rec['lambda'][k]:.3f}" for k in lam_cols]
            lines.append("| " + " | ".join(row) + " |")
        dec = _decides(recs)
        lines += ["", "Cells whose verdict changes over this range: "
                  + ("; ".join(dec) if dec else "none") + ".", ""]
    lines += render_tendon_grid(list(grid_rows), base)
    lines += _lab_summary(study, unknowns)
    if seconds is not None:
        lines += [f"Run time: {seconds:.0f} s ({len(study)} variants x 10 simulations"
                  + (f", {len(grid_rows)} tendon-only combinations x 2" if grid_rows else "")
                  + ").", ""]
    lines += ["Reproduce: `uv run jsnake calibrate --sensitivity` (deterministic; writes this "
              "file only).", ""]
    return "\n".join(lines)


#: Tendon-only grid of the study: the unknowns that move the tendon-only cells most,
#: combined (bottom ring s_mm in mm, pathway clearance in mm, jammed_lock_fraction).
TENDON_GRID = {"bottom_ring": (15.0, 22.5, 30.0, 37.5),
               "clearance": (2.0, 4.2, 6.0, 8.0),
               "lock_fraction": (0.0, 0.3, 0.5, 0.7, 0.85)}


def tendon_grid_study(params, scenarios, grid=None, progress=None) -> list[dict]:
    """Tendon-only cells (both scenarios) over the product of ``grid`` (default
    :data:`TENDON_GRID`): bottom ring position x pathway clearance x vented stiffness.

    Returns one dict per combination: ``bottom_ring`` (mm), ``clearance`` (mm),
    ``lock_fraction``, ``rows`` (the :func:`compare` rows of the Tendon column only) and
    ``counts`` (:func:`_count` of those rows)."""
    grid = grid or TENDON_GRID
    out = []
    for sb in grid["bottom_ring"]:
        scs = [scenario_variant(sc, {"bottom": sb}) for sc in scenarios]
        for cl in grid["clearance"]:
            for lock in grid["lock_fraction"]:
                p = params.with_values(paper_rig_clearance=cl * 1e-3,
                                       jammed_lock_fraction=lock)
                rows = []
                for sc in scs:
                    rows += compare(sc, model_tables(p, sc, columns=("Tendon",)))
                out.append({"bottom_ring": sb, "clearance": cl, "lock_fraction": lock,
                            "rows": rows, "counts": _count(rows)})
        if progress:
            progress(f"tendon-only grid: bottom ring at {sb:g} mm done")
    return out


def _tendon_cells_text(rows) -> str:
    parts = []
    for r in rows:
        if isinstance(r["paper"], dict) or (r["paper"] == "NT" and r["model_mN"]):
            sc = r["scenario"].split("-")
            tag = f"{sc[0][0]}{sc[1][0]} {r['checkpoint']} {r['phase'][-1]}"
            mark = "*" if r["within_sd"] else ("!" if r["paper"] == "NT" else "")
            parts.append(f"{tag} {_fmt_model(r['model_mN'])}{mark}")
    return ", ".join(parts)


def render_tendon_grid(grid_rows, base=None) -> list[str]:
    """Markdown lines of :func:`tendon_grid_study`: per (bottom ring, clearance) and vented
    stiffness, the tendon-only numeric cells within 1 sd / x1.5 and the NT cells kept;
    then the best combinations with their cells."""
    if not grid_rows:
        return []
    locks = sorted({g["lock_fraction"] for g in grid_rows})
    c0 = grid_rows[0]["counts"]
    lines = ["## Tendon-only cells over bottom ring x clearance x vented stiffness", "",
             f"Tendon column only ({c0['n_num']} numeric cells: S-Sharp bottom I-III, middle "
             f"II-III, top III; C-Gentle middle II-III; {c0['n_nt']} NT cells).  Each entry: "
             "within 1 sd / within x1.5 / NT kept.  The ES columns at other vented "
             "stiffnesses are in the `jammed_lock_fraction` table above (they move with it).",
             "", "| bottom ring (mm) | clearance (mm) | "
             + " | ".join(f"lock {v:g}" for v in locks) + " |",
             "|---|---|" + "---|" * len(locks)]
    by = {}
    for g in grid_rows:
        by.setdefault((g["bottom_ring"], g["clearance"]), {})[g["lock_fraction"]] = g
    for (sb, cl), row in by.items():
        cells = []
        for v in locks:
            c = row[v]["counts"]
            cells.append(f"{c['sd']} / {c['x15']} / {c['nt']}")
        lines.append(f"| {sb:g} | {cl:g} | " + " | ".join(cells) + " |")
    best = sorted(grid_rows, key=lambda g: (-g["counts"]["x15"], -g["counts"]["sd"],
                                            -g["counts"]["nt"]))[:5]
    lines += ["", "Best combinations (most cells within x1.5; `*` within 1 sd, `!` a touch "
              "where the paper has NT):", ""]
    for g in best:
        c = g["counts"]
        lines.append(f"- bottom ring {g['bottom_ring']:g} mm, clearance {g['clearance']:g} "
                     f"mm, lock {g['lock_fraction']:g}: {c['sd']} / {c['x15']} of "
                     f"{c['n_num']}, NT {c['nt']}/{c['n_nt']} -- {_tendon_cells_text(g['rows'])}")
    if base is not None:
        c = base["counts"]
        es15 = c["x15"] - c["x15_t"]
        t15 = max(g["counts"]["x15"] for g in grid_rows)
        lines += ["", f"Even with the tendon-only column's vented stiffness decoupled from the "
                  f"FJM columns (which stay as shipped: {es15} / {c['n_num'] - c['n_num_t']} "
                  f"within x1.5), the best rig in this grid gives {es15 + t15} / "
                  f"{c['n_num']} numeric cells within x1.5."]
    return lines + [""]


def _lab_summary(study, unknowns=UNKNOWNS) -> list[str]:
    """Markdown lines: per unknown, the range of the cell counts over its values, the best
    value (not adopted) and how many cells it decides, most decisive first."""
    by = {}
    for rec in study:
        by.setdefault(rec["key"], []).append(rec)
    items = []
    for unk in unknowns:
        recs = by.get(unk.key)
        if not recs or unk.numerics:
            continue
        sd = [r["counts"]["sd"] for r in recs]
        x15 = [r["counts"]["x15"] for r in recs]
        nt = [r["counts"]["nt"] for r in recs]
        x15t = [r["counts"]["x15_t"] for r in recs]
        best = max(recs, key=lambda r: (r["counts"]["x15"], r["counts"]["sd"],
                                        r["counts"]["nt"]))
        items.append((len(_decides(recs)), unk, sd, x15, x15t, nt, best))
    items.sort(key=lambda t: -t[0])
    n_num, n_nt = study[0]["counts"]["n_num"], study[0]["counts"]["n_nt"]
    lines = ["## What the lab should measure, and which cells it decides", "",
             "Ranked by the number of given cells whose verdict (within 1 sd, or NT kept) "
             "changes over the studied range.  `best` is the value with the most cells "
             "within x1.5 -- reported, not adopted.", "",
             f"| unknown | cells decided | 1 sd (of {n_num}) | x1.5 (of {n_num}) | tendon-only "
             f"x1.5 (of {study[0]['counts']['n_num_t']}) | NT (of {n_nt}) | best value: 1 sd "
             "/ x1.5 / NT | measurement |", "|---|---|---|---|---|---|---|---|"]
    for n, unk, sd, x15, x15t, nt, best in items:
        c = best["counts"]
        lines.append(f"| {unk.label} | {n} | {min(sd)}-{max(sd)} | {min(x15)}-{max(x15)} | "
                     f"{min(x15t)}-{max(x15t)} | {min(nt)}-{max(nt)} | {best['value']:g}: "
                     f"{c['sd']} / {c['x15']} / {c['nt']} | {unk.measure} |")
    return lines + [""]
