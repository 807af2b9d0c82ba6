"""``jsnake bench search``: every shipped problem x planners x seeds -> bench/search.md.

Each run is one :func:`planner.search.find_path` call (a forked, freshly seeded OMPL
search; the time is its whole wall clock: diagnosis, clearance field, planning,
refinement and the exact check).  Reported per problem and planner: success rate,
median / IQR / min-max of the time, the minimum clearance beyond the body (median and
worst), the path length and the OMPL propagations.  ``--planner-arena FILE`` also writes
the runs as an OMPL benchmark log (``ompl_benchmark_statistics FILE -d out.db`` then
opens in Planner Arena).
"""

from __future__ import annotations

import os
import platform
import socket
import time
from pathlib import Path

import numpy as np

SUMMARY = "OMPL path search: shipped problems x planners x 20 seeds"

_LAST: dict = {}


def add_arguments(parser) -> None:
    g = parser.add_argument_group("search benchmark")
    g.add_argument("--search-seeds", type=int, default=20,
                   help="seeds per problem and planner (default 20; --quick: 3)")
    g.add_argument("--search-planners", default=None,
                   help="comma-separated planners (default: all of planner.search.PLANNERS)")
    g.add_argument("--search-problems", default=None,
                   help="comma-separated problem names (default: every problems/*.toml)")
    g.add_argument("--search-time-limit", type=float, default=10.0,
                   help="time limit per run, s (default 10)")
    g.add_argument("--planner-arena", default=None, metavar="FILE",
                   help="also write an OMPL benchmark log for Planner Arena")


def _problems(root: Path, names):
    files = sorted((root / "problems").glob("*.toml"))
    if names:
        want = [n.strip() for n in names.split(",") if n.strip()]
        files = [f for f in files if f.stem in want]
    return files


def _fmt_t(x):
    return f"{x * 1000:.0f} ms" if x < 1 else f"{x:.2f} s"


def run(args, progress) -> str:
    from .. import search
    from ..problem import load_problem

    root = Path(__file__).resolve().parents[2]
    seeds = 3 if getattr(args, "quick", False) else int(args.search_seeds)
    planners = (args.search_planners.split(",") if args.search_planners
                else list(search.PLANNERS))
    tl = float(args.search_time_limit)
    files = _problems(root, args.search_problems)
    load0 = os.getloadavg()
    t_all = time.perf_counter()
    rows = []
    runs = {}
    for f in files:
        problem = load_problem(f)
        kind = ("paper" if f.stem.startswith(("c_", "s_")) else
                "3D" if problem.dim == 3 else "2D")
        for pl in planners:
            rs = []
            for seed in range(seeds):
                r = search.find_path(problem, planner=pl, seed=seed, time_limit=tl)
                rs.append(r)
            runs[(f.stem, pl)] = rs
            ok = [r for r in rs if r.ok]
            t = np.array([r.time_s for r in rs])
            tk = np.array([r.time_s for r in ok]) if ok else np.array([np.nan])
            clr = np.array([r.min_clearance - problem.margin for r in ok]) * 1000
            row = {
                "problem": f.stem, "kind": kind, "dim": problem.dim, "planner": pl,
                "ok": len(ok), "n": len(rs),
                "t_med": float(np.median(tk)), "t_q1": float(np.percentile(tk, 25)),
                "t_q3": float(np.percentile(tk, 75)), "t_min": float(np.min(t)),
                "t_max": float(np.max(t)),
                "cpu_med": float(np.median([r.diagnostics.get("cpu_s", np.nan) for r in ok]))
                if ok else float("nan"),
                "clr_med": float(np.median(clr)) if ok else float("nan"),
                "clr_min": float(np.min(clr)) if ok else float("nan"),
                "len_med": float(np.median([r.length for r in ok]) * 1000) if ok else float("nan"),
                "len_min": float(np.min([r.length for r in ok]) * 1000) if ok else float("nan"),
                "len_max": float(np.max([r.length for r in ok]) * 1000) if ok else float("nan"),
                "props": float(np.median([r.diagnostics.get("propagations", 0) for r in rs])),
                "restarts": int(sum(r.diagnostics.get("restarts", 0) for r in rs)),
                "margin": problem.margin * 1000,
            }
            rows.append(row)
            progress(f"search {f.stem:14s} {pl:8s} {row['ok']}/{row['n']}  median "
                     f"{_fmt_t(row['t_med'])}  max {_fmt_t(row['t_max'])}")
    total = time.perf_counter() - t_all
    load1 = os.getloadavg()
    if getattr(args, "planner_arena", None):
        _write_arena_log(Path(args.planner_arena), runs, tl, seeds, total)
        progress(f"wrote the OMPL benchmark log {args.planner_arena}")
    _LAST.clear()
    _LAST.update(rows=rows, seeds=seeds, default=search.DEFAULT_PLANNER)
    return _markdown(rows, seeds, planners, tl, total, load0, load1, search)


def _markdown(rows, seeds, planners, tl, total, load0, load1, search) -> str:
    d = search.DEFAULT_PLANNER
    L = ["# Path search benchmark", "",
         "Generated by `jsnake bench search` on "
         f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
         f" ({platform.python_implementation()} {platform.python_version()}, "
         f"{os.cpu_count()} CPUs, load average {load0[0]:.1f} at the start and "
         f"{load1[0]:.1f} at the end: the machine is shared, so times are noisy).", "",
         f"Problems {', '.join(sorted({r['problem'] for r in rows}))} (every shipped "
         f"`problems/*.toml` unless filtered) x planners {', '.join(planners)} x {seeds} seeds "
         f"(seeds 0..{seeds - 1}), time limit {tl:g} s per run; {total:.0f} s in all.  "
         "A run counts as solved only when `find_path` returns an exact path that passed the "
         "exact check (rolling-cap FK, every bend <= limit, every segment capsule clear by the "
         "margin, tip within the goal tolerance).  Time = the whole `find_path` call (forked "
         "search: diagnosis, clearance field, OMPL, refinement, exact check).  Clearance = "
         "minimum over segments of the capsule clearance *beyond the margin*.  CPU = CPU "
         "seconds of the call (parent + search child), less sensitive to the shared load.  "
         "Formulation "
         "and design measurements: `planner/search.py` docstring.", "",
         "## Targets", ""]
    paper = [r for r in rows if r["planner"] == d and r["kind"] == "paper"]
    three = [r for r in rows if r["planner"] == d and r["dim"] == 3]
    dflt = [r for r in rows if r["planner"] == d]
    all_ok = all(r["ok"] == r["n"] for r in dflt)
    L.append(f"- Default planner ({d}) solves every shipped problem in every seed: "
             f"**{'yes' if all_ok else 'no'}** ("
             + ", ".join(f"{r['problem']} {r['ok']}/{r['n']}" for r in dflt) + ").")
    if paper:
        worst = max(r["t_med"] for r in paper)
        yes = "yes" if worst < 0.1 else "no"
        L.append(f"- Median time < 100 ms on the paper channels: **{yes}**"
                 f" (largest median {_fmt_t(worst)}: "
                 + ", ".join(f"{r['problem']} {_fmt_t(r['t_med'])}" for r in paper) + ").")
    if three:
        worst = max(r["t_med"] for r in three)
        L.append(f"- Median time < 1 s on the 3D problems: **{'yes' if worst < 1.0 else 'no'}** ("
                 + ", ".join(f"{r['problem']} {_fmt_t(r['t_med'])}" for r in three) + ").")
    L += ["", "## Results", "",
          "| problem | planner | solved | time median | IQR | min - max | CPU median | "
          "clearance median / worst (mm) | length median (min - max) (mm) | "
          "propagations (median) | restarts |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(
            f"| {r['problem']} | {r['planner']}{' (default)' if r['planner'] == d else ''} | "
            f"{r['ok']}/{r['n']} | {_fmt_t(r['t_med'])} | {_fmt_t(r['t_q1'])} - "
            f"{_fmt_t(r['t_q3'])} | {_fmt_t(r['t_min'])} - {_fmt_t(r['t_max'])} | "
            f"{_fmt_t(r['cpu_med'])} | {r['clr_med']:.2f} / {r['clr_min']:.2f} | "
            f"{r['len_med']:.1f} "
            f"({r['len_min']:.1f} - {r['len_max']:.1f}) | {r['props']:.0f} | {r['restarts']} |")
    L += ["", "Reproduce: `uv run jsnake bench search` (add `--planner-arena search.log` for an "
          "OMPL benchmark log; `--quick` for a 3-seed smoke run).", ""]
    return "\n".join(L)


def summary_lines() -> list[str]:
    rows = _LAST.get("rows", [])
    d = _LAST.get("default")
    out = []
    for r in rows:
        if r["planner"] == d:
            out.append(f"- {r['problem']}: {r['ok']}/{r['n']}, median {_fmt_t(r['t_med'])}, "
                       f"clearance {r['clr_med']:.2f} mm beyond the margin")
    return out


def _write_arena_log(path: Path, runs: dict, time_limit: float, seeds: int, total: float):
    """Write the runs in OMPL's benchmark log format (one experiment per problem, in one
    file per problem: ``path`` with the problem name inserted before the suffix)."""
    import ompl

    by_problem: dict = {}
    for (prob, pl), rs in runs.items():
        by_problem.setdefault(prob, []).append((pl, rs))
    version = getattr(ompl, "__version__", "2.0.1")
    for prob, entries in by_problem.items():
        target = path if len(by_problem) == 1 else path.with_name(
            f"{path.stem}.{prob}{path.suffix or '.log'}")
        lines = [f"OMPL version {version}", f"Experiment {prob}",
                 f"Running on {socket.gethostname()}",
                 f"Starting at {time.strftime('%Y-%m-%d %H:%M:%S')}",
                 "<<<|", "jsnake segment-constrained search (ompl.control)", "|>>>",
                 "<<<|", f"{platform.platform()}", "|>>>",
                 "0 random seed", f"{time_limit:g} seconds per run", "1024 MB per run",
                 f"{seeds} runs per planner", f"{total:.3f} seconds spent to collect the data",
                 "0 enum types", f"{len(entries)} planners"]
        for pl, rs in entries:
            lines += [f"control_{pl}", "0 common properties", "6 properties for each run",
                      "time REAL", "solved BOOLEAN", "exact BOOLEAN", "graph states INTEGER",
                      "best cost REAL", "solution clearance REAL", f"{len(rs)} runs"]
            for r in rs:
                solved = 1 if r.ok else 0
                cost = f"{r.length:.6g}" if r.ok else ""
                clr = f"{r.min_clearance:.6g}" if r.ok else ""
                lines.append(f"{r.time_s:.6f}; {solved}; {solved}; "
                             f"{r.diagnostics.get('propagations', 0)}; {cost}; {clr}; ")
            lines.append(".")
        from ..fileio import atomic_write_text
        atomic_write_text(target, "\n".join(lines) + "\n")
