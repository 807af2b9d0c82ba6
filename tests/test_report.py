"""Execution reports: journal -> force traces (Fig. 5) and the paper-style table (Table II).

Journals are written with the real ``hw.journal.Journal`` writer; the end-to-end test
executes a compiled schedule on the real emulator (a pseudo-terminal) through the real
driver, with the emulator's checkpoint sensors fed by the mechanics model.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from planner.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]
C_GENTLE = ROOT / "problems" / "c_gentle.toml"


def synthetic_journal(path, problem, reading_mN, *, n_slots=None, move_s=10.0, dt=0.05):
    """A journal of a base advancing one segment per Move (``move_s`` each) with sensor
    readings every ``dt`` s given by ``reading_mN(t, base_mm) -> {name: mN}``.

    The header comes from the real writer (``hw.journal.Journal.create``); the records
    are appended in its JSONL format without its per-record fsync (thousands of them)."""
    import json

    from hw.journal import Journal
    L = problem.robot.segment_length * 1e3
    n = n_slots or problem.robot.segment_count
    Journal.create(str(path), run_id=1, schedule_sha="x", n=n, port="test").close()
    lines = Path(path).read_text().splitlines()
    head = json.loads(lines[0])
    t0 = head["t"]
    recs = []
    t = 0.0
    base = 0.0
    for k in range(n):
        op = {"op": "move", "axes": {"base": (k + 1) * L}, "duration_s": move_s, "cycle": k}
        recs.append({"type": "intent", "t": t0 + t, "index": k, "id": k + 1, "boot_id": 1,
                     "op": op})
        for q in range(int(round(move_s / dt))):
            recs.append({"type": "sensors", "t": t0 + t + q * dt,
                         "readings": reading_mN(t + q * dt, base + L * q * dt / move_s)})
        t += move_s
        base = (k + 1) * L
        recs.append({"type": "done", "t": t0 + t, "index": k, "id": k + 1, "boot_id": 1})
    recs.append({"type": "end", "t": t0 + t, "status": "completed"})
    with open(path, "a") as f:
        f.writelines(json.dumps(r, separators=(",", ":")) + "\n" for r in recs)


def test_constant_reading_gives_it_in_every_passed_cell(tmp_path):
    """A ring reading a constant F: every (checkpoint, phase) cell in which some segment
    passes is F (a mean of a constant); cells no segment reaches are None.  A segment
    passes a ring while the ring centre lies within its span, so the phase structure is
    the paper's: the middle ring is not passed in phase I, the top ring only in III."""
    from planner.commands.report import measured_force_table, read_journal
    problem = load_problem(C_GENTLE)
    F = 42.0
    synthetic_journal(tmp_path / "j.jsonl", problem,
                      lambda t, b: {c.name: F for c in problem.checkpoints})
    data = read_journal(tmp_path / "j.jsonl")
    assert set(data.sensors) == {"bottom", "middle", "top"}
    table = measured_force_table(data, problem)
    assert table["bottom"] == {"phase1": F, "phase2": F, "phase3": F}
    assert table["middle"] == {"phase1": None, "phase2": F, "phase3": F}
    assert table["top"] == {"phase1": None, "phase2": None, "phase3": F}


def test_zero_reading_is_no_touch(tmp_path):
    from planner.commands.report import measured_force_table, read_journal
    problem = load_problem(C_GENTLE)
    synthetic_journal(tmp_path / "j.jsonl", problem,
                      lambda t, b: {c.name: 0.0 for c in problem.checkpoints})
    table = measured_force_table(read_journal(tmp_path / "j.jsonl"), problem)
    assert table["bottom"] == {"phase1": 0.0, "phase2": 0.0, "phase3": 0.0}
    assert table["top"]["phase1"] is None


def test_highest_segment_mean_is_reported(tmp_path):
    """The bottom ring (s = 15 mm) reads F only while the base (= the tip's route
    position) is in (16.5, 28.5) mm.  The head segment (b - 15, b] covers the ring centre
    for b in [15, 30) (15 mm of uniform base motion), so its mean is F * 12 / 15; the
    next segment covers it for b in [30, 45) and reads 0.  Phase I reports the highest
    segment mean, 4F/5, not the mean over all segments."""
    from planner.commands.report import measured_force_table, read_journal
    problem = load_problem(C_GENTLE)
    F = 80.0

    def reading(t, b):
        return {"bottom": F if 16.5 < b < 28.5 else 0.0, "middle": 0.0, "top": 0.0}

    synthetic_journal(tmp_path / "j.jsonl", problem, reading)
    table = measured_force_table(read_journal(tmp_path / "j.jsonl"), problem)
    assert table["bottom"]["phase1"] == pytest.approx(0.8 * F, rel=0.02)
    assert table["bottom"]["phase2"] == 0.0


def test_phase_spans_follow_the_tip():
    from planner.commands.report import phase_spans
    t = np.array([0.0, 10.0])
    s = np.array([0.0, 0.2])             # 20 mm/s
    spans = phase_spans(t, s, [0.015, 0.09, 0.17], 12.0)
    assert [lab for lab, *_ in spans] == ["I", "II", "III"]
    assert spans[0][1:] == (0.0, pytest.approx(4.5))
    assert spans[1][1:] == (pytest.approx(4.5), pytest.approx(8.5))
    assert spans[2][2] == 12.0


@pytest.fixture(scope="module")
def emulated(tmp_path_factory):
    """c_gentle's designed-bend plan executed on the emulator with predicted sensors."""
    from planner.commands.preview import simulate_prediction
    from planner.commands.run import PredictedSensors, execute_on_emulator, reference_plan
    problem = load_problem(C_GENTLE)
    plan = reference_plan(problem)
    out = tmp_path_factory.mktemp("emu")
    pred = simulate_prediction(plan, problem, "fjm", "ES1")
    sensors = PredictedSensors(pred, [c.name for c in problem.checkpoints],
                               problem.robot.segment_length)
    res, n = execute_on_emulator(plan, problem, out / "journal.jsonl", time_scale=0.003,
                                 sensors=sensors)
    import json
    (out / "plan.json").write_text(json.dumps(plan))
    return problem, plan, out, res, n


def test_report_of_an_emulated_execution(emulated, tmp_path):
    from planner.commands.report import make_report
    problem, plan, out, res, n = emulated
    assert res.status == "completed" and n > 50
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        man, measured, notes = make_report(out / "journal.jsonl", tmp_path / "r.png",
                                           plan=plan, problem=problem)
    assert (tmp_path / "r.png").stat().st_size > 20_000
    names = [c.name for c in problem.checkpoints]
    assert list(man.checkpoints) == names
    for nm in names:
        assert f"trace:{nm}" in man.axes
    assert "phase I" in man.legends["traces"] and "measured force" in man.legends["traces"]
    # the table: header + one row per checkpoint, predicted and measured columns per phase
    rows = man.table
    assert rows[0][0] == "checkpoint" and [r[0] for r in rows[1:]] == names
    assert len(rows[0]) == 1 + 3 * 2
    # where the mechanics model says no segment passed, so does the journal (same geometry)
    pred = plan["predicted"]["forces_mN"]
    for nm in names:
        for ph in ("phase1", "phase2", "phase3"):
            assert (pred[nm][ph] is None) == (measured[nm][ph] is None), (nm, ph)
    # a per-segment mean lies between 0 and the highest reading of that checkpoint
    from planner.commands.report import read_journal
    data = read_journal(out / "journal.jsonl")
    for nm in names:
        top = float(np.max(data.sensors[nm][1]))
        for ph in ("phase1", "phase2", "phase3"):
            v = measured[nm][ph]
            assert v is None or 0.0 <= v <= top + 0.05, (nm, ph, v, top)


def test_report_cli(emulated, tmp_path, capsys):
    from planner.cli import main
    _problem, _plan, out, _res, _n = emulated
    rc = main(["report", str(out / "journal.jsonl"), "--plan", str(out / "plan.json"),
               "--problem", str(C_GENTLE), "-o", str(tmp_path / "r.png")])
    assert rc == 0 and (tmp_path / "r.png").is_file()
    assert "wrote" in capsys.readouterr().out


def test_report_cli_bad_input(tmp_path, capsys):
    from planner.cli import main
    assert main(["report", str(tmp_path / "nope.jsonl")]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "Traceback" not in err
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"type": "intent"}\n')
    assert main(["report", str(bad), "-o", str(tmp_path / "x.png")]) == 2
    assert "journal" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_report_without_sensor_readings(emulated, tmp_path):
    """A board without sensors: the report still shows the executed base advance, one
    (empty) panel per checkpoint that says so, and no measured table."""
    from planner.commands.report import make_report
    from planner.commands.run import execute_on_emulator
    problem, plan, _out, _res, _n = emulated
    res, n = execute_on_emulator(plan, problem, tmp_path / "j.jsonl", time_scale=0.0)
    assert res.status == "completed" and n == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        man, measured, notes = make_report(tmp_path / "j.jsonl", tmp_path / "r.png",
                                           plan=plan, problem=problem)
    assert measured == {}
    assert any("no checkpoint force readings" in x for x in notes)
    assert "motion" in man.axes and list(man.checkpoints) == ["bottom", "middle", "top"]
    # only the predicted columns remain in the table
    assert man.table[0] == ("checkpoint", "I: predicted (fjm)", "II: predicted (fjm)",
                            "III: predicted (fjm)")
