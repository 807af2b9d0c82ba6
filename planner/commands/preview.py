"""``jsnake preview PLAN -o plan.png [--animate plan.gif]``: plot a plan to an image.

One figure from which a user judges a plan before trusting it on hardware:
the channel walls, obstacles and checkpoints, the path and the body, the joint
bends against the 10°/15° limits, the predicted force per checkpoint and phase
(FJM-assisted against tendon-only) and the cycles and duration.  The plotting
itself is :mod:`planner.preview`; this module finds the problem, fills in the
prediction for the mode the plan does not carry (``planner.mechanics.simulate``)
and writes the files.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from ..errors import BadInputError, JSnakeError, PlanFileError

OTHER_MODE = {"fjm": "tdcr", "tdcr": "fjm"}
IMAGE_SUFFIXES = (".png", ".pdf", ".svg")


def register(sub) -> None:
    p = sub.add_parser(
        "preview", help="plot a plan (channel, body, bends, forces) to an image",
        description="Plot a plan to one image: channel walls, obstacles and every checkpoint, "
                    "the path and the body at the end of each FTL cycle, the joint bends "
                    "against the 10/15 deg limits, the predicted force per checkpoint and "
                    "phase for FJM-assisted and tendon-only operation, the cycles and the "
                    "duration.  --animate also writes a GIF of the FTL cycles with the swept "
                    "area (paper Fig. 3 D).")
    p.add_argument("plan", help="plan file (JSON, from 'jsnake plan')")
    p.add_argument("-o", "--output", default=None,
                   help="image to write (.png/.pdf/.svg; default: PLAN with .png)")
    p.add_argument("--animate", metavar="GIF", default=None,
                   help="also write an animation of the FTL cycles (GIF)")
    p.add_argument("--frames", type=int, default=36,
                   help="most animation frames (default 36; every state still counts "
                        "towards the swept area)")
    p.add_argument("--problem", default=None,
                   help="problem file (default: the file named in the plan)")
    p.add_argument("--no-compare", action="store_true",
                   help="do not simulate the other mode (tendon-only / FJM) for comparison")
    p.add_argument("--dpi", type=int, default=110, help="image resolution (default 110)")
    p.add_argument("--json", action="store_true",
                   help="print what was drawn (the figure manifest) as JSON")
    p.set_defaults(func=run)


def load_plan(path) -> dict:
    """Read and validate a plan file (``planner.planfile.read_plan``); PlanFileError if bad.

    Before that: the path must be a readable UTF-8 file (not a folder, not binary), and a
    problem file given where a plan is expected is named as such; after it, a NaN or
    infinite number anywhere in the plan is refused naming its field.
    """
    from ..fileio import check_input_file, non_finite_field, sniff_kind
    from ..planfile import read_plan
    path = Path(path)
    make = "create one with 'jsnake plan PROBLEM.toml -o plan.json'"
    check_input_file(path, "plan file", hint=f"A plan is the JSON that 'jsnake plan' writes; "
                     f"{make}.", error=PlanFileError)
    if sniff_kind(path) == "problem" or (path.suffix.lower() == ".toml"
                                         and sniff_kind(path) != "plan"):
        raise PlanFileError(f"'{path}' is a problem file, not a plan: plan it first with "
                            f"'jsnake plan {path} -o plan.json', then pass plan.json.",
                            file=str(path))
    plan = read_plan(path)
    bad = non_finite_field(plan)
    if bad:
        raise PlanFileError(f"{path}: field '{bad}' is NaN or infinite, expected a finite "
                            "number; the file was edited or damaged: re-run 'jsnake plan'.",
                            file=str(path), field=bad)
    return plan


def resolve_problem(plan: dict, plan_path, problem_path=None):
    """The Problem a plan was made for: ``problem_path`` if given, else the plan's
    ``problem.file`` (as written, relative to the plan's folder, then its file name in
    the plan's folder or in ``./problems``).

    Returns (Problem, notes); a note warns when the problem file's sha256 differs
    from the one recorded in the plan.  Raises BadInputError if no file is found.
    """
    from ..problem import load_problem

    notes = []
    info = plan.get("problem") or {}
    if problem_path is None:
        name = info.get("file") or info.get("path")
        if not name:
            raise BadInputError(
                f"plan '{plan_path}' does not name its problem file (field 'problem.file'); "
                "pass it with --problem FILE.")
        here = Path(plan_path).parent
        cands = [Path(name), here / name, here / Path(name).name,
                 Path("problems") / Path(name).name]   # a plan made in another checkout
        found = next((c for c in cands if c.is_file()), None)
        if found is None:
            raise BadInputError(
                f"plan '{plan_path}' names the problem file '{name}' (field 'problem.file'), "
                "which does not exist relative to the working directory or the plan; pass "
                "it with --problem FILE.")
        problem_path = found
    problem = load_problem(problem_path)
    want = info.get("sha256")
    if want and problem.sha256 and want != problem.sha256:
        notes.append(f"problem file '{problem_path}' has changed since the plan was made "
                     f"(sha256 {problem.sha256[:10]}… vs {str(want)[:10]}… in the plan); "
                     "the preview shows the plan on the current file")
    return problem, notes


def plan_joints_si(plan: dict):
    """(bends (n,), directions (n,)) in rad from ``plan['path']['joints']``."""
    import numpy as np

    from .. import units
    joints = plan.get("path", {}).get("joints", []) or []
    bends = units.deg_to_rad(np.array([float(j.get("bend_deg", 0.0)) for j in joints]))
    dirs = units.deg_to_rad(np.array([float(j.get("twist_deg", 0.0)) for j in joints]))
    return bends, dirs


def plan_cycles_si(plan: dict, mode: str | None = None):
    """The plan's cycles as :class:`planner.schedule.Cycle` (SI).  ``mode='tdcr'``
    gives them an empty FJM order (tendon-only operation)."""
    from .. import units
    from ..preview import plan_cycles
    from ..schedule import Cycle
    out = []
    for c in plan_cycles(plan):
        order = () if mode == "tdcr" else tuple(int(k) for k in c["fjm_order"])
        bend = units.deg_to_rad(float(c.get("bend_deg", 0.0)))
        direction = units.deg_to_rad(float(c.get("direction_deg", c.get("twist_deg", 0.0))))
        out.append(Cycle(segments=int(c["segments"]), bend=bend, direction=direction,
                         fjm_order=order or (() if mode == "tdcr" else (1, 2, 3, 4))))
    return out


def simulate_prediction(plan: dict, problem, mode: str, strategy: str | None = None):
    """Run ``planner.mechanics.simulate`` for the plan's path and cycles in ``mode``
    ('fjm' or 'tdcr'); returns the Prediction (forces, per-state records, metrics)."""
    from .. import mechanics
    bends, dirs = plan_joints_si(plan)
    cycles = plan_cycles_si(plan, mode) or None
    kwargs = {"mode": mode}
    if strategy:
        kwargs["strategy"] = strategy
    return mechanics.simulate(problem, bends, dirs, cycles, **kwargs)


def simulate_mode(plan: dict, problem, mode: str, strategy: str | None = None) -> dict:
    """:func:`simulate_prediction` as the DESIGN.md prediction JSON (forces_mN, metrics)."""
    data = simulate_prediction(plan, problem, mode, strategy).to_json()
    data.setdefault("mode", mode)
    return data


def comparison_predictions(plan: dict, problem, keep: dict | None = None
                           ) -> tuple[dict, list[str]]:
    """Predictions for the modes the plan does not carry, by simulation.

    Returns (mode -> prediction JSON, notes).  A failing simulation becomes a
    note (the preview then says the comparison is missing), never an exception.
    ``keep``: if given, receives mode -> the simulated Prediction (states included).
    """
    from ..preview import plan_predictions
    have = plan_predictions(plan)
    out, notes = {}, []
    strategy = next((p.get("strategy") for p in have.values() if p.get("strategy")), None)
    for mode in ("fjm", "tdcr"):
        if mode in have:
            continue
        try:
            pred = simulate_prediction(plan, problem, mode, strategy if mode == "fjm" else None)
            out[mode] = {**pred.to_json(), "mode": mode}
            if keep is not None:
                keep[mode] = pred
        except (ImportError, NotImplementedError) as exc:
            notes.append(f"no {mode} prediction: the mechanics model is not available ({exc})")
        except JSnakeError as exc:
            notes.append(f"no {mode} prediction: {exc.message}")
        except (ValueError, TypeError, KeyError) as exc:
            notes.append(f"no {mode} prediction: simulation failed ({exc})")
    if len(notes) == 2 and notes[0].split(":", 1)[1] == notes[1].split(":", 1)[1]:
        notes = ["no FJM-assisted or tendon-only prediction:" + notes[0].split(":", 1)[1]]
    return out, notes


def make_preview(plan_path, output, *, animate=None, problem_path=None, compare=True,
                 dpi=110, plan=None, problem=None, frames=36, sims=None):
    """Write the preview (and the animation) of a plan; returns (manifest, notes).

    compare: True to simulate the modes the plan does not carry, False for none, or a
    dict mode -> prediction JSON computed by the caller (then ``sims`` may hold the
    matching mode -> Prediction objects, whose final bodies are drawn).
    """
    from ..preview import animate_plan, save_preview
    plan = plan if plan is not None else load_plan(plan_path)
    notes: list[str] = []
    if problem is None:
        problem, n = resolve_problem(plan, plan_path, problem_path)
        notes += n
    extra: dict = {}
    sims = dict(sims or {})          # mode -> Prediction (with the per-state bodies)
    if isinstance(compare, dict):  # predictions computed by the caller
        extra = compare
    pred_notes: list[str] = []
    if compare is True:
        extra, pred_notes = comparison_predictions(plan, problem, keep=sims)
        notes += pred_notes
    if compare is not False and problem.dim == 2:
        # the plan's own mode, simulated for its bodies (final shape, animation)
        from ..preview import plan_predictions
        for mode, p in plan_predictions(plan).items():
            if mode not in sims:
                try:
                    sims[mode] = simulate_prediction(plan, problem, mode, p.get("strategy"))
                except (ImportError, NotImplementedError, JSnakeError, ValueError) as exc:
                    notes.append(f"no predicted {mode} body: simulation failed ({exc})")
    bodies = {m: np.asarray(p.steps[-1].points) for m, p in sims.items() if p.steps}
    manifest = save_preview(plan, problem, output, compare=extra, dpi=dpi, bodies=bodies,
                            missing="; ".join(pred_notes) if pred_notes else None)
    if animate:
        from ..preview import plan_predictions
        main = next(iter(plan_predictions(plan).values()), {})
        pred = sims.get(main.get("mode", "fjm"))
        states = pred.steps if pred is not None else None
        if states is None and compare is not False:
            notes.append("the animation shows the ideal bodies (no mechanics states)")
        amani = animate_plan(plan, problem, animate, states=states, max_frames=frames)
        notes.append(f"animation: {amani.frames} frames, {amani.notes[0]} ({amani.notes[1]})"
                     f" -> {animate}")
    return manifest, notes


def run(args) -> int:
    from ..fileio import check_output_file
    plan = load_plan(args.plan)      # a bad plan file is named before the outputs
    out = args.output or str(Path(args.plan).with_suffix(".png"))
    check_output_file(out, "-o", suffixes=IMAGE_SUFFIXES, what="image")
    if args.animate:
        check_output_file(args.animate, "--animate", suffixes=(".gif",),
                          what="animation (Pillow writer; no ffmpeg needed)")
    if args.frames < 1:
        raise BadInputError(f"--frames {args.frames}: expected at least 1 frame.")
    if not 10 <= args.dpi <= 1200:
        raise BadInputError(f"--dpi {args.dpi}: expected a resolution from 10 to 1200 "
                            "(default 110).")
    manifest, notes = make_preview(args.plan, out, animate=args.animate,
                                   problem_path=args.problem, compare=not args.no_compare,
                                   dpi=args.dpi, frames=args.frames, plan=plan)
    said = " ".join(notes)
    for n in notes + [m for m in manifest.notes
                      if not (m.endswith("prediction available") and "prediction" in said)]:
        print(f"jsnake preview: note: {n}", file=sys.stderr)
    if args.json:
        print(json.dumps(manifest.to_json(), indent=2))
    else:
        print(f"wrote {out}" + (f" and {args.animate}" if args.animate else ""))
    return 0
