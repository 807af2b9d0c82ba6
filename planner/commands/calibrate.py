"""``jsnake calibrate``: fit the mechanics model to the given rows of Table II.

Deterministic (fixed start = the built-in defaults, fixed search schedule), so the
same code gives the same parameters.  Writes ``planner/data/mechanics_params.json``
(versioned, with provenance) and ``docs/calibration.md`` (cell by cell, paper vs
model), both atomically.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

DESCRIPTION = """\
Fit the uncertain parameters of the wall-force model (planner.mechanics.params.FITTED:
body and jammed-FJM stiffness, FJM friction, steering error, paper-rig clearance, tendon
stiffness and tension cap, jammed lock fraction) to the rows of the paper's Table II that are
given (C-Gentle and S-Sharp; the withheld rows are never used) with a deterministic
compass search from the built-in defaults.  Writes the versioned parameter file (default:
the packaged planner/data/mechanics_params.json) and docs/calibration.md with the fit
cell by cell.  --report-only re-renders the report for the current parameters;
--sensitivity runs the rig sensitivity study (docs/rig-sensitivity.md) instead: the rig
unknowns the paper does not give, varied one at a time in memory, nothing refitted."""


def fit_version(params) -> str:
    """Version string of a fitted parameter set: ``1.<date>-<hash>``, the hash over the
    fitted values (``params.FITTED``), so two fits of one day never share a version."""
    import hashlib

    from ..mechanics.params import FITTED
    vals = {n: float(getattr(params, n)) for n in FITTED}
    digest = hashlib.sha256(json.dumps(vals, sort_keys=True).encode()).hexdigest()[:8]
    return time.strftime("1.%Y%m%d") + "-" + digest


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="fit the mechanics model to the paper's force table",
                       description=DESCRIPTION)
    p.add_argument("--problems-dir", default=None,
                   help="directory holding c_gentle.toml and s_sharp.toml (default: problems/)")
    p.add_argument("--max-evals", type=int, default=200,
                   help="objective evaluations of the search (default 200; each runs the "
                        "two scenarios in all five columns)")
    p.add_argument("-o", "--output", default=None,
                   help="parameter file to write (default: the packaged one)")
    p.add_argument("--report", default="docs/calibration.md",
                   help="Markdown report to write (default docs/calibration.md)")
    p.add_argument("--report-only", action="store_true",
                   help="do not fit; evaluate the current parameters and write the report")
    p.add_argument("--sensitivity", action="store_true",
                   help="do not fit; run the rig sensitivity study (ring positions, pathway "
                        "clearance, vented stiffness varied one at a time in memory, the "
                        "other parameters as calibrated) and write --sensitivity-report")
    p.add_argument("--sensitivity-report", default="docs/rig-sensitivity.md",
                   help="Markdown report of --sensitivity (default docs/rig-sensitivity.md)")
    p.set_defaults(func=run)


def _atomic_write(path: Path, text: str) -> None:
    """``planner.fileio.atomic_write_text`` (temp file removed on failure, normal mode)."""
    from ..fileio import atomic_write_text
    atomic_write_text(path, text)


def _check_args(args) -> None:
    """Refuse bad flags before any work (BadInputError, exit 2)."""
    from ..errors import BadInputError
    from ..fileio import check_input_file, check_output_file
    if args.max_evals < 1:
        raise BadInputError(f"--max-evals is {args.max_evals}, expected an integer >= 1 "
                            "(default 200).", field="--max-evals")
    if args.report_only and args.sensitivity:
        raise BadInputError("--report-only and --sensitivity are exclusive: --sensitivity "
                            "writes only its own report (--sensitivity-report).",
                            field="--sensitivity")
    if args.sensitivity:
        if args.output is not None:
            check_input_file(args.output, "-o parameter file",
                             hint="With --sensitivity, -o names the parameter JSON to "
                                  "study; omit it for the packaged one.")
        check_output_file(args.sensitivity_report, "--sensitivity-report", what="report")
        return
    if args.report_only:
        if args.output is not None:
            check_input_file(args.output, "-o parameter file",
                             hint="With --report-only, -o names the parameter JSON to "
                                  "evaluate; omit it for the packaged one.")
    elif args.output is not None:
        check_output_file(args.output, "-o", what="parameter file")
    check_output_file(args.report, "--report", what="report")


def run(args) -> int:
    from .. import calibration as cal
    from ..mechanics.params import FITTED, MechanicsParams, default_params_path, load_params

    def progress(msg):
        print(f"[calibrate] {msg}", file=sys.stderr, flush=True)

    _check_args(args)
    scenarios = cal.load_scenarios(args.problems_dir)
    t0 = time.perf_counter()
    if args.sensitivity:
        params = load_params(args.output)
        study = cal.sensitivity_study(params, scenarios, progress=progress)
        grid = cal.tendon_grid_study(params, scenarios, progress=progress)
        md = cal.render_sensitivity(study, params, seconds=time.perf_counter() - t0,
                                    grid_rows=grid)
        _atomic_write(Path(args.sensitivity_report), md)
        progress(f"wrote {args.sensitivity_report} ({len(study)} variants)")
        return 0
    if args.report_only:
        params = load_params(args.output)
        cost, rows = cal.objective(params, scenarios)
    else:
        start = MechanicsParams()
        progress(f"fitting {', '.join(FITTED)} from the defaults "
                 f"(max {args.max_evals} evaluations)")
        best, cost, hist = cal.fit(start, scenarios, FITTED, max_evals=args.max_evals,
                                   progress=progress)
        version = fit_version(best)
        params = best.with_values(version=version,
                                  provenance=cal.provenance(cost, hist, FITTED))
        cost, rows = cal.objective(params, scenarios)
        out = Path(args.output) if args.output else Path(str(default_params_path()))
        _atomic_write(out, json.dumps(params.to_json(), indent=1) + "\n")
        progress(f"wrote {out}")
    what = "report only" if args.report_only else f"fit, {args.max_evals} evaluations max"
    extra = [f"- objective {cost:.3f} ({what}: {time.perf_counter() - t0:.0f} s on this "
             "2-core machine)",
             "- reproduce: `uv run jsnake calibrate` (deterministic; the report alone: "
             "`uv run jsnake calibrate --report-only`)"]
    extra += cal.trend_report(rows)
    extra += cal.lambda_report(params, args.problems_dir)
    md = cal.render_markdown(rows, params, cost, extra)
    _atomic_write(Path(args.report), md)
    progress(f"wrote {args.report} (objective {cost:.3f})")
    return 0
