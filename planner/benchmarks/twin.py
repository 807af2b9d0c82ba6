"""``jsnake bench twin``: the MuJoCo twin against the quasi-static model.

On every paper channel (``problems/{c,s}_{gentle,sharp}.toml``), the reference
FTL execution (the designed bends, one slot per cycle) is simulated by both
models in tendon-only mode and FJM-assisted mode (ES1; ``--twin-all-es``: ES1..ES4),
and the force tables are compared cell by cell (checkpoint x phase).  Reported:

* every cell of both models side by side (mN; NT = no touch, -- = no segment passed),
  their ratio, and the paper's value where the paper gives one (C-Gentle, S-Sharp);
* agreement: the share of cells where both predict contact that agree within a
  factor 2, and the cells where only one of them predicts contact;
* the paper's trends in each model (FJM-assisted below tendon-only; sharp above
  gentle);
* the time-step check (the twin at half the time step) and speed (wall-clock per
  replay, simulated seconds per wall second).
"""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path

import numpy as np

SUMMARY = "MuJoCo twin vs the quasi-static model on the paper channels (cells, trends, speed)"

CHANNELS = ("c_gentle", "c_sharp", "s_gentle", "s_sharp")
PHASES = ("phase1", "phase2", "phase3")

#: The paper's Table II (mN, mean over the three tests) for the two scenarios it
#: publishes; "NT" = no touch, None = no segment passed.  (C-Sharp and S-Gentle are
#: withheld in the paper and deliberately not reconstructed.)
PAPER = {
    "c_gentle": {
        "tdcr": {"bottom": ("NT", "NT", "NT"), "middle": (None, 90, 67),
                 "top": (None, None, "NT")},
        "ES1": {"bottom": ("NT", "NT", "NT"), "middle": (None, 34, "NT"),
                "top": (None, None, "NT")},
    },
    "s_sharp": {
        "tdcr": {"bottom": (129, 249, 144), "middle": (None, 418, 340),
                 "top": (None, None, 45)},
        "ES1": {"bottom": ("NT", "NT", "NT"), "middle": (None, 103, 52),
                "top": (None, None, "NT")},
    },
}


def add_arguments(parser) -> None:
    parser.add_argument("--twin-channels", default=",".join(CHANNELS),
                        help="twin: comma-separated problem names under problems/ "
                             "(default: the four paper channels)")
    parser.add_argument("--twin-all-es", action="store_true",
                        help="twin: compare every extension strategy ES1..ES4, not only ES1")


def _problems_dir() -> Path:
    for cand in (Path.cwd() / "problems", Path(__file__).resolve().parents[2] / "problems"):
        if cand.is_dir():
            return cand
    return Path("problems")


def _fmt(v) -> str:
    if v is None:
        return "--"
    if v == 0:
        return "NT"
    return f"{v:.0f}" if v >= 10 else f"{v:.1f}"


def _paper_fmt(v) -> str:
    if v is None:
        return "--"
    return str(v)


def compare_cells(qs: dict, tw: dict) -> list[dict]:
    """Cell-by-cell comparison of two force tables in mN ({cp: {phase: v}}).

    Returns one dict per cell: checkpoint, phase, qs, twin, kind ("both" = both
    predict contact, "qs-only", "twin-only", "none" = neither touches, "n/a" = no
    segment passed in one of them), ratio (twin / qs, both > 0), agree (ratio in
    [0.5, 2])."""
    out = []
    for cp, row in qs.items():
        for ph, a in row.items():
            b = tw.get(cp, {}).get(ph)
            if a is None or b is None:
                kind, ratio = "n/a", None
            elif a > 0 and b > 0:
                kind, ratio = "both", b / a
            elif a > 0:
                kind, ratio = "qs-only", None
            elif b > 0:
                kind, ratio = "twin-only", None
            else:
                kind, ratio = "none", None
            out.append({"checkpoint": cp, "phase": ph, "qs": a, "twin": b, "kind": kind,
                        "ratio": ratio,
                        "agree": ratio is not None and 0.5 <= ratio <= 2.0})
    return out


def checkpoint_peaks(cells: list[dict]) -> list[dict]:
    """Per (channel, case, checkpoint) the peak over phases of both models, as cells
    (phase "max"): insensitive to which side of a phase boundary a state falls."""
    groups: dict = {}
    for c in cells:
        key = (c.get("channel"), c.get("case"), c["checkpoint"])
        g = groups.setdefault(key, [None, None])
        for k, v in enumerate((c["qs"], c["twin"])):
            if v is not None:
                g[k] = v if g[k] is None else max(g[k], v)
    out = []
    for (ch, case, cp), (a, b) in groups.items():
        row = compare_cells({cp: {"max": a}}, {cp: {"max": b}})[0]
        row.update(channel=ch, case=case)
        out.append(row)
    return out


def agreement(cells: list[dict]) -> dict:
    """Counts over cells from :func:`compare_cells`: both, agree, share, qs_only,
    twin_only, none."""
    both = [c for c in cells if c["kind"] == "both"]
    agree = sum(1 for c in both if c["agree"])
    return {"both": len(both), "agree": agree,
            "share": (agree / len(both)) if both else float("nan"),
            "qs_only": sum(1 for c in cells if c["kind"] == "qs-only"),
            "twin_only": sum(1 for c in cells if c["kind"] == "twin-only"),
            "none": sum(1 for c in cells if c["kind"] == "none")}


def _peak(table_mn: dict) -> float:
    vals = [v for row in table_mn.values() for v in row.values() if v is not None]
    return max(vals) if vals else 0.0


def _run_case(problem, mode, strategy, twin_mod, mech_mod, settings=None, params=None):
    ref = np.asarray(problem.reference_bends(), float)
    bends, dirs = np.abs(ref), np.where(ref >= 0, 0.0, math.pi)
    t0 = time.perf_counter()
    pr = mech_mod.simulate(problem, bends, dirs, mode=mode, strategy=strategy, params=params)
    t_qs = time.perf_counter() - t0
    t0 = time.perf_counter()
    tw = twin_mod.simulate(problem, bends, dirs, mode=mode, strategy=strategy,
                           settings=settings, params=params)
    t_tw = time.perf_counter() - t0
    return pr, tw, t_qs, t_tw


def run(args, progress) -> str:
    from .. import mechanics, twin
    from ..problem import load_problem

    names = [n.strip() for n in str(getattr(args, "twin_channels", ",".join(CHANNELS))
                                     ).split(",") if n.strip()]
    strategies = ["ES1", "ES2", "ES3", "ES4"] if getattr(args, "twin_all_es", False) \
        else ["ES1"]
    pdir = _problems_dir()
    lines = ["# MuJoCo twin vs quasi-static model", "",
             f"Generated by `jsnake bench twin` on {time.strftime('%Y-%m-%d %H:%M')}; "
             f"channels: {', '.join(names)}; FJM strategies: {', '.join(strategies)}.",
             "Both models replay the paper channels' designed bends (one slot per cycle) "
             "with the same parameters (mechanics params version "
             f"`{mechanics.load_params().version}`): *calibrated* = the packaged file; "
             "*frictionless* = the same with every FJM-channel and wall friction term "
             "zeroed (isolates the contact mechanics).  Forces in mN (NT = no touch, "
             "-- = no segment passed).  See docs/twin.md for why cells disagree.", ""]
    from dataclasses import replace as _replace
    base_params = mechanics.load_params()
    variants = [("calibrated", base_params)]
    if not getattr(args, "quick", False):
        variants.append(("frictionless", _replace(base_params, fjm_friction_base=0.0,
                                                  fjm_friction_per_rad=0.0,
                                                  fjm_offset_friction=0.0, mu_wall=0.0)))
    summary = []
    for vname, vparams in variants:
        body, ag, trend_lines, extra = _compare(names, strategies, pdir, vname, vparams,
                                                twin, mechanics, load_problem, progress)
        lines += body
        summary.append((vname, ag, trend_lines))
        if vname == "calibrated":
            timings, statuses = extra
    lines += ["## Summary", "", "| parameters | compared | both touch | within x2 | share | "
              "only qs | only twin |", "|---|---|---|---|---|---|---|"]
    for vname, ag, _t in summary:
        for label, a in (("cells", ag), ("checkpoint peaks", ag["per_checkpoint"])):
            share = f"{100 * a['share']:.0f} %" if a["both"] else "n/a"
            lines.append(f"| {vname} | {label} | {a['both']} | {a['agree']} | {share} | "
                         f"{a['qs_only']} | {a['twin_only']} |")
    lines.append("")
    for vname, _ag, tl in summary:
        lines += [f"Trends ({vname}):", ""] + tl + [""]
    return _tail(lines, names, twin, load_problem, pdir, timings, statuses, progress)


def _compare(names, strategies, pdir, vname, vparams, twin, mechanics, load_problem,
             progress):
    """One parameter variant: per-channel tables, agreement and trends (Markdown lines)."""
    lines = [f"# Parameters: {vname}", ""]
    all_cells = []
    peaks = {}
    timings = {"qs": [], "twin": [], "ratio": []}
    statuses = []
    shape_diff = []
    for name in names:
        problem = load_problem(pdir / f"{name}.toml")
        cols = []                       # (label, qs table, twin table)
        for mode, strat in [("tdcr", None)] + [("fjm", s) for s in strategies]:
            label = "tdcr" if mode == "tdcr" else strat
            progress(f"twin: {vname} {name} {label}")
            pr, tw, t_qs, t_tw = _run_case(problem, mode, strat or "ES1", twin, mechanics,
                                           params=vparams)
            statuses.append((name, label, pr.status, tw.status))
            qs_mn, tw_mn = pr.forces_mn(), tw.forces_mn()
            cols.append((label, qs_mn, tw_mn))
            qb = np.degrees(np.asarray(pr.steps[-1].q, float))
            tb = np.asarray(tw.diagnostics.get("final_bends_deg", []), float)
            n = min(len(qb), len(tb))
            shape_diff.append((name, label, float(np.max(np.abs(qb[:n] - tb[:n])))
                               if n else float("nan")))
            cells = compare_cells(qs_mn, tw_mn)
            for c in cells:
                c.update(channel=name, case=label)
            all_cells += cells
            peaks[(name, label)] = (_peak(qs_mn), _peak(tw_mn))
            timings["qs"].append(t_qs)
            timings["twin"].append(t_tw)
            sim_t = tw.diagnostics.get("sim_time_s", float("nan"))
            timings["ratio"].append(sim_t / max(tw.timings["replay"], 1e-9))
        lines += [f"## {name} ({vname})", ""]
        head = "| checkpoint | phase | " + " | ".join(
            f"{lab} qs | {lab} twin | ratio" + (" | paper" if name in PAPER and lab in
                                               PAPER[name] else "")
            for lab, _, _ in cols) + " |"
        lines += [head, "|" + "---|" * (head.count("|") - 1)]
        for cp in cols[0][1]:
            for k, ph in enumerate(PHASES):
                row = f"| {cp} | {ph[-1]} |"
                for lab, qs_mn, tw_mn in cols:
                    a, b = qs_mn.get(cp, {}).get(ph), tw_mn.get(cp, {}).get(ph)
                    ratio = f"{b / a:.2f}" if a and b else ""
                    row += f" {_fmt(a)} | {_fmt(b)} | {ratio} |"
                    if name in PAPER and lab in PAPER[name]:
                        row += f" {_paper_fmt(PAPER[name][lab].get(cp, (None,) * 3)[k])} |"
                lines.append(row)
        lines.append("")
    ag = agreement(all_cells)
    lines += [f"## Agreement ({vname})", "",
              f"Cells where both models predict contact: **{ag['both']}**; within a factor 2: "
              f"**{ag['agree']}** ({100 * ag['share']:.0f} %)." if ag["both"] else
              "No cell where both models predict contact.",
              f"Only the quasi-static model touches: {ag['qs_only']} cells; only the twin: "
              f"{ag['twin_only']}; neither: {ag['none']}.", "",
              "| channel | case | checkpoint | phase | qs | twin | ratio |",
              "|---|---|---|---|---|---|---|"]
    for c in all_cells:
        if c["kind"] in ("both", "qs-only", "twin-only") and not c["agree"]:
            ratio = f"{c['ratio']:.2f}" if c["ratio"] else c["kind"]
            lines.append(f"| {c['channel']} | {c['case']} | {c['checkpoint']} | "
                         f"{c['phase'][-1]} | {_fmt(c['qs'])} | {_fmt(c['twin'])} | {ratio} |")
    lines += ["", "(the rows above are the disagreeing cells)", ""]
    # trends
    lines += [f"## Trends ({vname}; peak cell per case, mN)", "",
              "| channel | tdcr qs | tdcr twin | ES1 qs | ES1 twin |", "|---|---|---|---|---|"]
    for name in names:
        a = peaks.get((name, "tdcr"), (0, 0))
        b = peaks.get((name, "ES1"), (0, 0))
        lines.append(f"| {name} | {a[0]:.0f} | {a[1]:.0f} | {b[0]:.0f} | {b[1]:.0f} |")
    lines.append("")
    trend_lines = []
    for k, model in enumerate(("quasi-static", "twin")):
        fjm_low = [n for n in names if peaks[(n, "ES1")][k] < peaks[(n, "tdcr")][k]]
        sharp = []
        for shape in ("c", "s"):
            g, s = f"{shape}_gentle", f"{shape}_sharp"
            if g in names and s in names:
                for lab in ("tdcr", "ES1"):
                    sharp.append((f"{shape.upper()} {lab}",
                                  peaks[(s, lab)][k] > peaks[(g, lab)][k]))
        trend_lines.append(
            f"* {model}: FJM-assisted peak below tendon-only on "
            f"{len(fjm_low)}/{len(names)} channels ({', '.join(fjm_low) or 'none'}); "
            "sharp above gentle: " + (", ".join(
                f"{lab} {'yes' if ok else 'no'}" for lab, ok in sharp) or "n/a") + ".")
    lines += trend_lines + [""]
    for n, lab, a, b in statuses:
        if a != "ok" or b != "ok":
            lines.append(f"* status {n} {lab}: quasi-static {a}, twin {b}")
    lines.append("")
    lines += ["Final body shape: largest joint-bend difference between the models (deg): "
              + ", ".join(f"{n} {lab} {d:.2f}" for n, lab, d in shape_diff) + ".", ""]
    agp = agreement(checkpoint_peaks(all_cells))
    lines += [f"Per checkpoint (peak over the phases, {vname}): both touch in {agp['both']} "
              f"rows, {agp['agree']} within a factor 2"
              + (f" ({100 * agp['share']:.0f} %)" if agp["both"] else "")
              + f"; only qs {agp['qs_only']}, only twin {agp['twin_only']}.", ""]
    ag["per_checkpoint"] = agp
    return lines, ag, trend_lines, (timings, statuses)


def _tail(lines, names, twin, load_problem, pdir, timings, statuses, progress):
    # time step and speed
    chk = names[0]
    progress(f"twin: {chk} ES1 at half the time step")
    problem = load_problem(pdir / f"{chk}.toml")
    st = twin.TwinSettings()
    ref = np.asarray(problem.reference_bends(), float)
    bends, dirs = np.abs(ref), np.where(ref >= 0, 0.0, math.pi)
    full = twin.simulate(problem, bends, dirs, mode="fjm", settings=st)
    half = twin.simulate(problem, bends, dirs, mode="fjm", settings=st.halved())
    cells = compare_cells(full.forces_mn(), half.forces_mn())
    dmax = max((abs(c["qs"] - c["twin"]) for c in cells
                if c["qs"] is not None and c["twin"] is not None), default=0.0)
    lines += ["## Time step", "",
              f"{chk}, ES1: dt = {1000 * st.timestep:g} ms vs {500 * st.timestep:g} ms: largest "
              f"cell difference {dmax:.1f} mN; final bends differ by at most "
              f"{np.max(np.abs(np.subtract(full.diagnostics['final_bends_deg'], half.diagnostics['final_bends_deg']))):.2f} deg.",  # noqa: E501
              "", "## Speed", "",
              f"Per replay (median over {len(timings['twin'])} cases): quasi-static "
              f"{statistics.median(timings['qs']):.2f} s "
              f"(range {min(timings['qs']):.2f}-{max(timings['qs']):.2f}); twin "
              f"{statistics.median(timings['twin']):.2f} s "
              f"(range {min(timings['twin']):.2f}-{max(timings['twin']):.2f}); the twin "
              f"simulates {statistics.median(timings['ratio']):.1f} s of quasi-static motion "
              f"per wall-clock second (dt = {1000 * st.timestep:g} ms).", "",
              "## Status", ""]
    lines += [f"* {n} {lab}: quasi-static {a}, twin {b}" for n, lab, a, b in statuses]
    return "\n".join(lines) + "\n"
