"""``jsnake run``: the whole job (plan, preview, emulated execution, journal, report).

Runs the real CLI entry point in-process: real problem files, the real schedule
compiler, the real board emulator on a pseudo-terminal and the real driver.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from planner.cli import main
from planner.commands.run import bundled_problems

ROOT = Path(__file__).resolve().parents[1]
C_GENTLE = ROOT / "problems" / "c_gentle.toml"


def test_bundled_problems_are_the_shipped_ones():
    found = bundled_problems(ROOT / "problems")
    assert found and all(p.parent == ROOT / "problems" for p in found)
    assert not any("bad" in p.parts[-2] for p in found)
    assert {p.stem for p in found} >= {"c_gentle", "c_sharp"}


def test_run_one_problem_end_to_end(tmp_path, capsys):
    """The README's main command: real search + optimisation + schedule, then preview,
    emulated execution with journal, and report."""
    rc = main(["run", str(C_GENTLE), "-o", str(tmp_path), "--time-scale", "0.002", "--json"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    [oc] = json.loads(cap.out)
    assert oc["status"] == "ok" and oc["problem"] == "c_gentle"
    out = tmp_path / "c_gentle"
    for name in ("plan.json", "preview.png", "journal.jsonl", "report.png"):
        assert (out / name).is_file(), name
    assert sorted(oc["files"]) == ["journal", "plan", "preview", "report"]
    from planner.planfile import read_plan
    plan = read_plan(out / "plan.json")           # a valid plan file, as `jsnake plan` writes
    assert len(plan["path"]["joints"]) == 12 and oc["cycles"] == len(plan["cycles"])
    assert "search" in plan["solver"] and plan["schedule"]
    # the journal records every schedule command as done, and the emulator's sensors
    recs = [json.loads(x) for x in (out / "journal.jsonl").read_text().splitlines()]
    done = {r["index"] for r in recs if r["type"] == "done" and r.get("index") is not None}
    assert done == set(range(len(plan["schedule"])))
    assert any(r["type"] == "sensors" for r in recs)
    assert recs[-1]["type"] in ("sensors", "emulator") and any(
        r["type"] == "end" and r["status"] == "completed" for r in recs)
    # progress lines for every stage on stderr
    for stage in ("plan ok", "preview ->", "executed", "report ->"):
        assert stage in cap.err, stage
    # predicted peaks of both modes reach the summary
    assert oc["peak_fjm_mN"] is not None and oc["peak_tdcr_mN"] is not None


def test_run_summary_table_and_bad_input_exit_code(tmp_path, capsys):
    """A bad problem does not stop the good one; the exit code is 2 (bad input)."""
    bad = ROOT / "problems" / "bad" / "bad_kind.toml"
    rc = main(["run", str(C_GENTLE), str(bad), "--reference", "-o", str(tmp_path),
               "--time-scale", "0"])
    cap = capsys.readouterr()
    assert rc == 2, cap.err
    lines = [ln for ln in cap.out.splitlines() if ln.startswith("| ")]
    assert lines[0].startswith("| problem | status |")
    rows = {ln.split("|")[1].strip(): ln.split("|")[2].strip() for ln in lines[1:]}
    assert rows["c_gentle"] == "ok"
    assert rows["bad_kind"] == "failed"
    assert "bad_kind.toml" in cap.out and "Traceback" not in cap.out + cap.err
    assert (tmp_path / "c_gentle" / "report.png").is_file()


def test_run_rejects_a_bad_time_scale_and_missing_files(tmp_path, capsys):
    assert main(["run", str(C_GENTLE), "--time-scale", "fast", "-o", str(tmp_path)]) == 2
    assert "--time-scale" in capsys.readouterr().err
    assert main(["run", str(tmp_path / "missing.toml"), "-o", str(tmp_path)]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_predicted_sensors_read_the_ring_forces_at_the_deployed_length():
    """The emulator's sensor model: base b mm -> b / 15 slots deployed -> the total force
    (mN) the prediction's segments exert on each ring in the states at that length."""
    import numpy as np

    from planner.commands.preview import simulate_prediction
    from planner.commands.run import PredictedSensors, reference_plan
    from planner.problem import load_problem
    problem = load_problem(C_GENTLE)
    plan = reference_plan(problem)
    pred = simulate_prediction(plan, problem, "fjm", "ES1")
    names = [c.name for c in problem.checkpoints]
    model = PredictedSensors(pred, names, problem.robot.segment_length)
    ells = np.array([s.ell for s in pred.steps])
    for ell in (3.0, 7.0, 12.0):
        at = [s for s, e in zip(pred.steps, ells, strict=True) if abs(e - ell) < 1e-6]
        assert at, ell
        want = np.mean([np.asarray(s.ring_force).sum(axis=1) for s in at], axis=0) * 1e3
        got = model({"positions_mm": {"base": 15.0 * ell}}, 0.0)
        assert list(got) == names
        np.testing.assert_allclose([got[n] for n in names], want, rtol=1e-12, atol=1e-9)
    # halfway between two deployed lengths the reading is interpolated
    a = model({"positions_mm": {"base": 15.0 * 7.0}}, 0.0)
    b = model({"positions_mm": {"base": 15.0 * 8.0}}, 0.0)
    e = sorted({round(x, 6) for x in ells if 7.0 < x < 8.0})
    if not e:  # no sub-step states in between: plain linear interpolation
        mid = model({"positions_mm": {"base": 15.0 * 7.5}}, 0.0)
        for n in names:
            assert mid[n] == pytest.approx(0.5 * (a[n] + b[n]), abs=1e-9)
