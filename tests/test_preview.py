"""Plan previews: the figure's CONTENT (panels, every checkpoint, limit lines, legends).

Plans here are built from each bundled problem's designed bends (Problem.reference_bends
+ forward kinematics), with the real mechanics model's predictions for both modes, so
every shipped problem is previewed.  The assertions read the matplotlib artists of
the figure itself (texts, lines, patches), not only the manifest the builder returns.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from planner import kinematics, units
from planner.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = sorted(p for p in (ROOT / "problems").glob("*.toml"))


def entry_rotation(problem) -> np.ndarray:
    """Base frame (columns e1 = u, e2 = d x u, e3 = d) of docs/conventions.md."""
    d = np.asarray(problem.entry.direction, dtype=float)
    u = np.asarray(problem.entry.reference, dtype=float)
    return np.column_stack([u, np.cross(d, u), d])


def reference_plan(problem, cycles_per_slot: int = 1) -> dict:
    """A plan dict (DESIGN.md shape, file units) following the problem's designed bends."""
    ref = np.asarray(problem.reference_bends(), dtype=float)
    if problem.dim == 2:
        bends, dirs = kinematics.signed_to_bends(ref)
    else:
        bends, dirs = kinematics.from_bend_vector(ref)
    fk = kinematics.forward_kinematics(problem.robot, bends, dirs,
                                       entry_position=problem.entry.position,
                                       entry_rotation=entry_rotation(problem))
    n = len(bends)
    cycles = [{"segments": cycles_per_slot, "fjm_order": [1, 2, 3, 4],
               "bend_deg": float(units.rad_to_deg(bends[k])),
               "direction_deg": float(units.rad_to_deg(dirs[k]))}
              for k in range(0, n, cycles_per_slot)]
    return {
        "format": "jsnake-plan/1",
        "robot": problem.robot.to_mm_dict(),
        "problem": {"name": problem.name, "sha256": problem.sha256, "file": problem.file},
        "path": {"joints": [{"bend_deg": float(units.rad_to_deg(b)),
                             "twist_deg": float(units.rad_to_deg(g)) % 360.0}
                            for b, g in zip(bends, dirs, strict=True)],
                 "points_mm": units.m_to_mm(fk.points).tolist()},
        "cycles": cycles,
        "schedule": [],
        "solver": {"status": "reference"},
    }


def predictions(plan, problem) -> tuple[dict, str | None]:
    """The real mechanics model's predictions for both modes (planar problems), or
    ({}, the model's refusal) for the problems it does not cover (3D)."""
    from planner.commands.preview import comparison_predictions
    preds, notes = comparison_predictions(plan, problem)
    return preds, ("; ".join(notes) or None)


def axes_by_title(fig) -> dict:
    out = {}
    for ax in fig.axes:
        for loc in ("center", "left", "right"):
            if ax.get_title(loc=loc):
                out[ax.get_title(loc=loc)] = ax
    return out


def test_bundled_problems_exist():
    names = {p.stem for p in PROBLEMS}
    assert {"c_gentle", "c_sharp"} <= names, names


@pytest.mark.parametrize("path", PROBLEMS, ids=lambda p: p.stem)
def test_preview_content_of_every_bundled_problem(path, tmp_path):
    from planner.preview import build_preview
    problem = load_problem(path)
    plan = reference_plan(problem, cycles_per_slot=3)
    preds, missing = predictions(plan, problem)
    # the mechanics model covers every planar problem (and says why not otherwise)
    assert (set(preds) == {"fjm", "tdcr"}) == (problem.dim == 2), missing
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig, man = build_preview(plan, problem, compare=preds, missing=missing)
        out = tmp_path / "p.png"
        fig.savefig(out, dpi=60)
    assert out.stat().st_size > 10_000

    titles = axes_by_title(fig)
    ws = [ax for t, ax in titles.items() if t.startswith("workspace")]
    assert len(ws) == (1 if problem.dim == 2 else 2)
    assert set(man.views) and len(man.views) == len(ws)
    for key in ("bends", "forces", "info"):
        assert man.axes[key] in titles, (key, list(titles))

    # every checkpoint drawn and labelled in every workspace view
    names = [c.name for c in problem.checkpoints]
    assert list(man.checkpoints) == names
    for ax in ws:
        labels = [t.get_text() for t in ax.texts]
        for n in names:
            assert labels.count(n) == 1, (n, labels)
        # the body is drawn: at least one filled patch per segment in the plan
        assert len(ax.patches) >= len(plan["path"]["joints"])
        # the axes are in mm with an equal aspect (a circle must look like a circle)
        assert ax.get_aspect() == 1.0
        x0, x1 = ax.get_xlim()
        y0, y1 = ax.get_ylim()
        pts = np.asarray(plan["path"]["points_mm"])
        i = "xyz".index(ax.get_xlabel()[0])
        j = "xyz".index(ax.get_ylabel()[0])
        assert x0 < pts[:, i].min() and pts[:, i].max() < x1
        assert y0 < pts[:, j].min() and pts[:, j].max() < y1

    # limit lines at the robot's 10 and 15 deg limits
    ax_b = titles[man.axes["bends"]]
    ys = sorted({round(float(ln.get_ydata()[0]), 6) for ln in ax_b.get_lines()
                 if len(set(np.round(ln.get_ydata(), 9))) == 1})
    gentle = units.rad_to_deg(problem.robot.bend_limit_gentle)
    sharp = units.rad_to_deg(problem.robot.bend_limit_max)
    for v in (gentle, sharp):
        assert any(math.isclose(y, v, abs_tol=1e-6) for y in ys), ys
    assert {round(v, 6) for v in man.limit_lines_deg} >= {round(gentle, 6), round(sharp, 6)}
    # one bar per joint, heights = the plan's bends
    bars = [p for p in ax_b.patches if p.get_height() != 0 or p.get_width() > 0]
    heights = sorted(abs(p.get_height()) for p in bars)
    want = sorted(abs(j["bend_deg"]) for j in plan["path"]["joints"])
    assert len(heights) == len(want)
    np.testing.assert_allclose(heights, want, atol=1e-9)

    ax_f = titles[man.axes["forces"]]
    if not preds:  # no prediction: the panel says why, and draws no bars
        assert man.modes == () and len(ax_f.patches) == 0
        texts = " ".join(t.get_text().replace("\n", " ") for t in ax_f.texts)
        assert missing.split(":")[0] in texts, texts
        return
    if not names:
        assert any("no checkpoints" in t.get_text() for t in ax_f.texts)
        return
    # force panel: both modes in the legend, one bar per checkpoint and phase and mode
    leg = [t.get_text() for t in ax_f.get_legend().get_texts()]
    assert any(t.startswith("FJM-assisted") for t in leg) and "tendon-only" in leg, leg
    assert set(man.modes) == {"fjm", "tdcr"}
    assert len(ax_f.patches) == 2 * 3 * len(names)
    for m, colour in (("fjm", "#009901"), ("tdcr", "#CB0000")):
        table = preds[m]["forces_mN"]
        got = [p.get_height() for p in ax_f.patches
               if np.allclose(p.get_facecolor()[:3],
                              [int(colour[k:k + 2], 16) / 255 for k in (1, 3, 5)])]
        exp = [0.0 if table[n][ph] is None else table[n][ph]
               for n in names for ph in ("phase1", "phase2", "phase3")]
        np.testing.assert_allclose(got, exp, rtol=1e-12)
    info = "\n".join(t.get_text() for t in titles[man.axes["info"]].texts)
    assert f"{len(plan['cycles'])} FTL cycles" in info
    fig.clear()


def test_preview_without_predictions_says_so():
    from planner.preview import build_preview
    problem = load_problem(ROOT / "problems" / "c_gentle.toml")
    plan = reference_plan(problem)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig, man = build_preview(plan, problem)
    assert man.modes == ()
    assert any("no FJM-assisted prediction" in n for n in man.notes)
    ax_f = axes_by_title(fig)[man.axes["forces"]]
    assert any("no force prediction" in t.get_text() for t in ax_f.texts)


def test_over_limit_bend_is_flagged_in_red():
    """A joint bent past the problem's limit is drawn red and named in the legend."""
    from planner.preview import build_preview
    problem = load_problem(ROOT / "problems" / "c_gentle.toml")
    plan = reference_plan(problem)
    plan["path"]["joints"][3]["bend_deg"] = 12.5     # gentle problem: 10 deg allowed
    fig, man = build_preview(plan, problem)
    ax_b = axes_by_title(fig)[man.axes["bends"]]
    red = [p for p in ax_b.patches if np.allclose(p.get_facecolor()[:3], (214 / 255, 39 / 255,
                                                                           40 / 255))]
    assert [round(p.get_height(), 6) for p in red] == [12.5]
    assert any("over the 10° limit" in lab for lab in man.legends["bends"])


def test_cycles_and_duration_from_schedule():
    """The info panel's duration is the board's own timing of the schedule: moves at
    their durations, dwells, and one vacuum switch per state change (re-jamming a
    jammed FJM costs nothing)."""
    from hw.commands import Dwell, Jam, Move, schedule_to_json
    from planner.preview import schedule_duration_s
    from planner.robot import RobotSpec
    from planner.schedule import board_table
    spec = RobotSpec()
    sched = schedule_to_json([Jam(1), Move({"base": 15.0}, 7.5), Dwell(1.25), Jam(1)])
    d = schedule_duration_s({"schedule": sched, "robot": spec.to_mm_dict()})
    assert d == pytest.approx(board_table(spec).vacuum_switch_s + 7.5 + 1.25, abs=1e-9)
    assert schedule_duration_s({"schedule": []}) is None


def test_save_preview_is_atomic(tmp_path):
    """A failing save leaves neither the target nor a temp file behind."""
    from planner.preview import atomic_savefig
    problem = load_problem(ROOT / "problems" / "c_gentle.toml")
    from planner.preview import build_preview
    fig, _ = build_preview(reference_plan(problem), problem)
    with pytest.raises(ValueError):
        atomic_savefig(fig, tmp_path / "x.notaformat")
    assert list(tmp_path.iterdir()) == []
    # a successful save has the mode a plain open() would give, not mkstemp's 0600
    import os
    import stat
    out = atomic_savefig(fig, tmp_path / "ok.png", dpi=30)
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o666 & ~mask
    assert [p.name for p in tmp_path.iterdir()] == ["ok.png"]


def test_animation_frames_and_swept_area(tmp_path):
    from PIL import Image

    from planner.preview import animate_plan
    problem = load_problem(ROOT / "problems" / "c_gentle.toml")
    plan = reference_plan(problem, cycles_per_slot=3)
    out = tmp_path / "a.gif"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        man = animate_plan(plan, problem, out, frames_per_cycle=2, dpi=40)
    assert man.frames == 2 * len(plan["cycles"])
    with Image.open(out) as im:
        assert im.n_frames == man.frames
    # ideal FTL along the planned path sweeps (almost) nothing outside the body
    lam = float(man.notes[0].split()[-1])
    assert 0.0 <= lam < 0.05


def test_cost_curve_plot_and_summary_section(tmp_path):
    """`jsnake bench all` plots every module's cost_curve() points and tabulates them."""
    import types

    from planner.commands.bench import _cost_curve_section
    from planner.preview import build_cost_curve
    pts = [{"length_mm": 15.0 * n, "cost": 0.01 * n ** 1.5, "lo": 0.009 * n ** 1.5,
            "hi": 0.012 * n ** 1.5} for n in (12, 50, 100, 200)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fig, man = build_cost_curve([{"series": "solve", **p} for p in pts])
    [ax] = fig.axes
    assert ax.get_yscale() == "log"            # 0.42 .. 28 s spans more than 30x
    assert ax.get_xscale() == "log"            # 180 .. 3000 mm spans more than 10x
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["solve"]
    assert ax.get_xlabel() == "path length (mm)" and man.legends["cost:s"] == ("solve",)
    mods = {"plan": types.SimpleNamespace(cost_curve=lambda: pts),
            "hw": types.SimpleNamespace()}
    lines = _cost_curve_section(mods, ["plan", "hw"], tmp_path)
    assert (tmp_path / "cost_vs_length.png").stat().st_size > 5_000
    assert "![cost against path length](cost_vs_length.png)" in lines
    rows = [ln for ln in lines if ln.startswith("| plan |")]
    assert len(rows) == 4 and rows[0].startswith("| plan | 180 | 0.416 s |")
    assert _cost_curve_section({"hw": types.SimpleNamespace()}, ["hw"], tmp_path)[-2] == \
        "No benchmark reported cost-against-length points."


def test_preview_cli(tmp_path, capsys):
    """`jsnake preview PLAN -o PNG --animate GIF --json` on a real plan file."""
    import json

    from planner.cli import main
    from planner.commands.run import reference_plan
    from planner.planfile import write_plan
    problem = load_problem(ROOT / "problems" / "c_gentle.toml")
    plan_path = write_plan(tmp_path / "p.json", reference_plan(problem))
    rc = main(["preview", str(plan_path), "-o", str(tmp_path / "p.png"), "--animate",
               str(tmp_path / "p.gif"), "--frames", "6", "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    man = json.loads(cap.out)
    assert man["checkpoints"] == ["bottom", "middle", "top"] and set(man["modes"]) == {
        "fjm", "tdcr"}
    # the mechanics model's final body of both modes is drawn over the plan
    for label in ("FJM-assisted", "tendon-only"):
        assert f"predicted body axis at the end, {label}" in man["legends"]["workspace"]
    assert (tmp_path / "p.png").stat().st_size > 20_000
    assert (tmp_path / "p.gif").stat().st_size > 5_000
    assert "animation: 6 frames" in cap.err and "mechanics model states" in cap.err
    from PIL import Image
    with Image.open(tmp_path / "p.gif") as im:
        assert im.n_frames == 6


def test_preview_cli_bad_input(tmp_path, capsys):
    import json

    from planner.cli import main
    from planner.commands.run import reference_plan as compiled_plan
    assert main(["preview", str(tmp_path / "none.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    problem = load_problem(ROOT / "problems" / "c_gentle.toml")
    plan = compiled_plan(problem)
    plan["problem"]["file"] = str(tmp_path / "moved.toml")
    (tmp_path / "p.json").write_text(json.dumps(plan))
    assert main(["preview", str(tmp_path / "p.json"), "-o", str(tmp_path / "p.png")]) == 2
    err = capsys.readouterr().err
    assert "--problem" in err and "moved.toml" in err and "Traceback" not in err
    assert main(["preview", str(tmp_path / "p.json"), "-o", str(tmp_path / "p.jpeg")]) == 2
    assert not (tmp_path / "p.png").exists() and not (tmp_path / "p.jpeg").exists()
    # with --problem it renders, and a changed problem file is reported, not fatal
    assert main(["preview", str(tmp_path / "p.json"), "-o", str(tmp_path / "p.png"),
                 "--problem", str(ROOT / "problems" / "c_gentle.toml"), "--no-compare"]) == 0
    plan["problem"]["sha256"] = "0" * 64
    (tmp_path / "q.json").write_text(json.dumps(plan))
    capsys.readouterr()
    assert main(["preview", str(tmp_path / "q.json"), "-o", str(tmp_path / "q.png"),
                 "--problem", str(ROOT / "problems" / "c_gentle.toml"), "--no-compare"]) == 0
    assert "has changed since the plan was made" in capsys.readouterr().err
