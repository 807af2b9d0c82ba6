"""``jsnake report JOURNAL -o report.png``: force traces and the force table of an execution.

Reads an execution journal (``hw.journal``, JSONL: header, intent/ack/done per
command, checkpoint force-sensor readings where the board or the emulator
provides them), reconstructs when the tip passed each checkpoint from the
executed base moves, and plots the force trace of every checkpoint over time
with the three phases shaded (paper Fig. 5), plus the paper-style table
(Table II): per checkpoint and phase, the highest over segments of the mean
force a segment exerts while passing (``planner.metrics.force_table``).  With
``--plan`` (or when the journal names its plan) the plan's predicted table is
shown beside the measured one.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import units
from ..errors import BadInputError

SENSOR_TYPES = ("sensors", "sensor", "force", "forces", "readings")


@dataclass
class JournalData:
    """What a report needs from a journal (times in s from the journal's start).

    sensors : checkpoint name -> (t (K,), force (K,) mN).
    base : (t (M,), base position (M,) mm) breakpoints of the executed base moves
        (linear in between).
    cycles : (t, cycle) at the start of each annotated cycle.
    status : 'completed', 'fault: ...' or 'incomplete'.
    header : the header record; time_scale : the emulator's time scale if recorded.
    """

    sensors: dict = field(default_factory=dict)
    base: tuple = (np.zeros(0), np.zeros(0))
    cycles: list = field(default_factory=list)
    status: str = "incomplete"
    header: dict = field(default_factory=dict)
    time_scale: float | None = None
    n_done: int = 0


def _readings(rec: dict) -> dict | None:
    for key in ("readings", "forces_mN", "readings_mN", "sensors", "values"):
        v = rec.get(key)
        if isinstance(v, dict):
            return {str(k): float(x) for k, x in v.items() if isinstance(x, (int, float))}
    if "checkpoint" in rec and isinstance(rec.get("force_mN"), (int, float)):
        return {str(rec["checkpoint"]): float(rec["force_mN"])}
    return None


def read_journal(path) -> JournalData:
    """Parse a ``jsnake-journal/1`` file (``hw.journal.read_records``) into JournalData."""
    from hw.errors import HwError
    from hw.journal import read_records

    from ..fileio import check_input_file
    path = Path(path)
    check_input_file(path, "journal", hint="A journal is the JSONL file that 'jsnake execute "
                     "PLAN --journal FILE' or 'jsnake run' writes.")
    try:
        recs = read_records(str(path))
    except HwError as exc:
        raise BadInputError(str(getattr(exc, "message", exc))) from exc
    bad = next((k for k, r in enumerate(recs) if not isinstance(r, dict)), None)
    if not recs or bad is not None or not str(recs[0].get("format", "")).startswith(
            "jsnake-journal/"):
        where = f"record {bad + 1} is not a JSON object" if bad is not None else \
            "the first record is not a 'jsnake-journal/1' header"
        raise BadInputError(f"journal '{path}': {where}, so this is not an execution journal; "
                            "pass the JSONL file that 'jsnake execute PLAN --journal FILE' or "
                            "'jsnake run' writes.", file=str(path))
    head = recs[0]
    t0 = float(head.get("t", recs[0].get("t", 0.0)))
    ts = head.get("time_scale")
    for r in recs:  # 'jsnake run' records the emulator's time scale
        if r.get("type") == "emulator" and isinstance(r.get("time_scale"), (int, float)):
            ts = r["time_scale"]
    scale = float(ts) if isinstance(ts, (int, float)) and ts > 0 else None
    data = JournalData(header=head, time_scale=scale)

    def tt(r):
        t = float(r.get("t", t0)) - t0
        return t / scale if scale else t

    sensors: dict[str, list] = {}
    ops: dict = {}            # command id -> op json
    base_t, base_v = [0.0], [0.0]
    last_done_t = 0.0
    seen_cycles = set()
    for r in recs[1:]:
        typ = r.get("type")
        if typ in SENSOR_TYPES:
            rd = _readings(r)
            if rd:
                for k, v in rd.items():
                    sensors.setdefault(k, []).append((tt(r), v))
        elif typ == "intent":
            ops[r.get("id")] = r.get("op") or {}
            op = r.get("op") or {}
            c = op.get("cycle")
            if isinstance(c, int) and c not in seen_cycles:
                seen_cycles.add(c)
                data.cycles.append((tt(r), c))
        elif typ == "done":
            op = ops.get(r.get("id"), {})
            t = tt(r)
            data.n_done += 1
            if op.get("op") == "move" and "base" in (op.get("axes") or {}):
                dur = float(op.get("duration_s", 0.0) or 0.0)
                start = max(last_done_t, t - dur)
                base_t += [start, t]
                base_v += [base_v[-1], float(op["axes"]["base"])]
            elif op.get("op") == "home":
                base_t += [t]
                base_v += [0.0]
            last_done_t = t
        elif typ == "end":
            data.status = str(r.get("status", "completed"))
        elif typ == "fault":
            data.status = f"fault: {r.get('reason', '?')}"
    data.sensors = {k: (np.array([a for a, _ in v]), np.array([b for _, b in v]))
                    for k, v in sensors.items()}
    bt = np.asarray(base_t)
    order = np.argsort(bt, kind="stable")
    data.base = (bt[order], np.asarray(base_v)[order])
    return data


def phase_spans(tip_t: np.ndarray, tip_s: np.ndarray, ring_s: list[float], t_end: float
                ) -> list[tuple[str, float, float]]:
    """Phase I/II/III time spans from the tip's route position over time (paper Sec. V-B).

    Phase I lasts until the tip reaches the second checkpoint (it passes the first),
    phase II until it reaches the third (it crosses the middle one), phase III to the
    end.  ring_s: checkpoint route positions (m) in route order; tip_s in m.
    """
    bounds = []
    tip_t = np.asarray(tip_t, dtype=float)
    tip_s = np.asarray(tip_s, dtype=float)
    for s in sorted(ring_s)[1:3]:
        hit = np.nonzero(tip_s >= s)[0]
        if not len(hit):
            bounds.append(t_end)
        elif hit[0] == 0:
            bounds.append(float(tip_t[0]))
        else:  # the tip moves linearly between breakpoints: interpolate the crossing
            k = hit[0]
            f = (s - tip_s[k - 1]) / max(tip_s[k] - tip_s[k - 1], 1e-15)
            bounds.append(float(tip_t[k - 1] + f * (tip_t[k] - tip_t[k - 1])))
    edges = [0.0, *bounds, t_end]
    labels = ["I", "II", "III"][: len(edges) - 1]
    return [(lab, edges[k], edges[k + 1]) for k, lab in enumerate(labels)]


@dataclass
class _Rec:
    phase: int
    duration: float
    ring_force: np.ndarray
    passing: np.ndarray


def slot_route_positions(plan: dict | None, problem) -> np.ndarray | None:
    """Route arc length (m) of the plan's joint points (entry first): S[m] is where the
    tip is with m slots deployed (segments plus the rolling-cap gaps), or None."""
    pts = np.asarray(((plan or {}).get("path") or {}).get("points_mm") or [], dtype=float)
    if pts.ndim != 2 or len(pts) < 2:
        return None
    seg = np.linalg.norm(np.diff(units.mm_to_m(pts), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def tip_route_position(base_mm, problem, slot_s: np.ndarray | None = None):
    """The tip's route position (m) with the base at ``base_mm``: m = base / L slots
    deployed (planner.schedule: base = m L), mapped through the plan's slot positions
    ``slot_s`` (so the joint gaps count) or m L without a plan."""
    m = np.asarray(base_mm, dtype=float) / units.m_to_mm(problem.robot.segment_length)
    if slot_s is None:
        return m * problem.robot.segment_length
    k = np.arange(len(slot_s))
    return np.interp(m, k, slot_s, right=None) + np.where(
        m > k[-1], (m - k[-1]) * problem.robot.segment_length, 0.0)


def measured_force_table(data: JournalData, problem, *, slot_s: np.ndarray | None = None,
                         nt_threshold_mn: float = 1.0) -> dict:
    """The paper's Table II from the journal's sensor traces (mN; None = no pass).

    Each reading is attributed to the segment whose body span covers the ring centre at
    that moment: with the base at ``b`` there are m = b / L slots deployed and segment k
    (0 = head) spans the route from slot position m - k - 1 to m - k (through the
    plan's joint points ``slot_s`` when given, see :func:`tip_route_position`); so
    the head starts passing a ring exactly when the tip reaches it, which is where the
    paper's phases II and III start (its "--" cells: the middle ring is not passed in
    phase I, the top ring only in phase III).
    Phase per reading from the tip position against the checkpoints (phase_spans).
    Aggregation is ``planner.metrics.force_table`` (time-weighted means per segment,
    highest per phase).
    """
    from .. import metrics
    spec = problem.robot
    L = spec.segment_length
    n_seg = spec.segment_count
    names = [c.name for c in problem.checkpoints]
    ring_s = [float(c.s) for c in problem.checkpoints]
    bt, bv = data.base
    if not names or not data.sensors:
        return {}
    recs = []
    # one common time base: the union of reading times of the rings we know
    times = np.unique(np.concatenate([data.sensors[n][0] for n in names if n in data.sensors]))
    if len(times) == 0:
        return {}
    sorted_s = sorted(ring_s)
    Lmm = units.m_to_mm(L)
    for q, t in enumerate(times):
        dt = (times[q + 1] - t) if q + 1 < len(times) else (t - times[q - 1] if q else 1.0)
        b = float(np.interp(t, bt, bv)) if len(bt) else 0.0
        ends = tip_route_position(b - Lmm * np.arange(n_seg + 1), problem, slot_s)
        tip = float(ends[0])
        phase = 1 + sum(1 for s in sorted_s[1:3] if tip >= s)
        force = np.zeros((len(names), n_seg))
        passing = np.zeros((len(names), n_seg), dtype=bool)
        for k, nm in enumerate(names):
            if nm not in data.sensors:
                continue
            ts, fs = data.sensors[nm]
            f = float(np.interp(t, ts, fs)) if len(ts) else 0.0
            for seg in range(n_seg):
                hi_s, lo_s = ends[seg], ends[seg + 1]
                if b - Lmm * (seg + 1) > -Lmm and lo_s < ring_s[k] <= hi_s + 1e-9:
                    passing[k, seg] = True
            if passing[k].any():
                force[k, passing[k]] = units.mn_to_n(f)
        recs.append(_Rec(phase, float(max(dt, 1e-6)), force, passing))
    table = metrics.force_table(names, recs, units.mn_to_n(nt_threshold_mn))
    return metrics.table_to_mn(table)


def register(sub) -> None:
    p = sub.add_parser(
        "report", help="plot force traces and the force table from an execution journal",
        description="Plot the checkpoint force traces of an execution over time (phases "
                    "shaded, paper Fig. 5) and the paper-style force table (Table II: per "
                    "checkpoint and phase, the highest mean force per segment).")
    p.add_argument("journal", help="execution journal (JSONL, from 'jsnake execute' / "
                                   "'jsnake run')")
    p.add_argument("-o", "--output", default=None,
                   help="image to write (.png/.pdf/.svg; default: JOURNAL with .png)")
    p.add_argument("--plan", default=None,
                   help="the plan that was executed (for the checkpoints' route positions "
                        "and the predicted table; default: the plan named in the journal)")
    p.add_argument("--problem", default=None, help="problem file (default: the plan's)")
    p.add_argument("--json", action="store_true",
                   help="print the measured table and what was drawn as JSON")
    p.set_defaults(func=run)


def make_report(journal, output, *, plan_path=None, problem_path=None, plan=None,
                problem=None, title=None):
    """Write the report image; returns (manifest, measured table (mN), notes)."""
    from ..preview import plan_predictions, save_report
    from .preview import load_plan, resolve_problem
    data = read_journal(journal)
    notes = []
    plan_path = plan_path or data.header.get("plan") or data.header.get("plan_file")
    if plan is None and plan_path:
        plan = load_plan(plan_path)
    if problem is None and (plan is not None or problem_path):
        problem, n = resolve_problem(plan or {}, plan_path or ".", problem_path)
        notes += n
    traces = dict(data.sensors)
    if problem is not None:
        for c in problem.checkpoints:  # every checkpoint gets a panel, in route order
            traces.setdefault(c.name, (np.zeros(0), np.zeros(0)))
        order = [c.name for c in problem.checkpoints]
        traces = {k: traces[k] for k in order + [k for k in traces if k not in order]}
    if not data.sensors:
        notes.append("the journal has no checkpoint force readings (the board has no "
                     "sensors fitted, or the emulator ran without a sensor model)")
    tables, phases, measured = {}, [], {}
    t_end = max([float(v[0][-1]) for v in data.sensors.values() if len(v[0])]
                + [float(data.base[0][-1]) if len(data.base[0]) else 0.0])
    if problem is not None and len(data.base[0]):
        bt, bv = data.base
        slot_s = slot_route_positions(plan, problem)
        phases = phase_spans(bt, tip_route_position(bv, problem, slot_s),
                             [c.s for c in problem.checkpoints], t_end)
        measured = measured_force_table(data, problem, slot_s=slot_s)
        mode = "fjm"
        if plan is not None:
            preds = plan_predictions(plan)
            mode = next(iter(preds), "fjm")
            if preds.get(mode, {}).get("forces_mN"):
                tables[f"predicted ({mode})"] = preds[mode]["forces_mN"]
        if measured:
            tables[f"measured ({mode})"] = measured
    elif problem is None:
        notes.append("no plan/problem given: phases and the force table need the checkpoints' "
                     "route positions (pass --plan PLAN)")
    name = (plan or {}).get("problem", {}).get("name") if plan else None
    ttl = title or (f"Execution report: {name or Path(journal).name} — {data.status}, "
                    f"{data.n_done} commands done")
    note = None
    if problem is not None and not problem.checkpoints:
        note = f"problem '{problem.name}' has no checkpoints (force-sensor rings)"
    manifest = save_report(traces, output, tables=tables, phases=phases,
                           events=[(t, f"cycle {c}") for t, c in data.cycles], title=ttl,
                           motion=data.base, note=note,
                           time_label="time (s)" + (" (board time)" if data.time_scale
                                                    else ""))
    return manifest, measured, notes


def run(args) -> int:
    from ..fileio import check_output_file
    from .preview import IMAGE_SUFFIXES
    read_journal(args.journal)          # a bad journal is named before the output path
    out = args.output or str(Path(args.journal).with_suffix(".png"))
    check_output_file(out, "-o", suffixes=IMAGE_SUFFIXES, what="image")
    manifest, measured, notes = make_report(args.journal, out, plan_path=args.plan,
                                            problem_path=args.problem)
    for n in notes:
        print(f"jsnake report: note: {n}", file=sys.stderr)
    if args.json:
        print(json.dumps({"measured_forces_mN": measured, "figure": manifest.to_json()},
                         indent=2))
    else:
        print(f"wrote {out}")
    return 0
