"""Plan files: atomic write, validated read, errors naming the file and the field."""

from __future__ import annotations

import copy
import json
import os
from pathlib import Path

import pytest

from planner import planfile, search
from planner.errors import PlanFileError
from planner.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def plan():
    problem = load_problem(ROOT / "problems" / "s_gentle.toml")
    res = search.find_path(problem, seed=0)
    return planfile.plan_from_search(problem, res), problem, res


def test_plan_has_the_design_shape(plan):
    p, problem, res = plan
    assert p["format"] == planfile.FORMAT == "jsnake-plan/1"
    assert p["robot"] == problem.robot.to_mm_dict()
    assert p["problem"]["name"] == "s_gentle"
    assert p["problem"]["sha256"] == problem.sha256
    joints = p["path"]["joints"]
    assert len(joints) == res.n
    for j, b, g in zip(joints, res.bends, res.directions, strict=True):
        assert j["bend_deg"] == pytest.approx(float(b) * 180 / 3.141592653589793, abs=1e-8)
        assert 0.0 <= j["twist_deg"] < 360.0
        assert j["twist_deg"] == pytest.approx((float(g) * 180 / 3.141592653589793) % 360,
                                               abs=1e-8)
    pts = p["path"]["points_mm"]
    assert len(pts) == res.n + 1
    assert pts[0] == pytest.approx(list(problem.entry.position * 1000), abs=1e-6)
    assert p["path"]["min_clearance_mm"] == pytest.approx(res.min_clearance * 1000, abs=1e-6)
    assert p["path"]["length_mm"] == pytest.approx(res.length * 1000, abs=1e-6)
    s = p["solver"]["search"]
    assert (s["planner"], s["seed"], s["status"]) == (search.DEFAULT_PLANNER, 0, "exact")
    assert s["time_s"] > 0


def test_write_then_read_round_trips(plan, tmp_path):
    p = plan[0]
    out = planfile.write_plan(tmp_path / "sub" / "plan.json", p)
    assert out.exists()
    assert planfile.read_plan(out) == json.loads(json.dumps(p))
    assert [f.name for f in out.parent.iterdir()] == ["plan.json"]   # no temp file left


def test_invalid_plan_is_not_written_and_old_file_survives(plan, tmp_path):
    target = tmp_path / "plan.json"
    planfile.write_plan(target, plan[0])
    before = target.read_bytes()
    bad = copy.deepcopy(plan[0])
    bad["path"]["joints"][3]["bend_deg"] = 16.5
    with pytest.raises(PlanFileError, match=r"path\.joints\[3\]\.bend_deg' is 16\.5, above"):
        planfile.write_plan(target, bad)
    assert target.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == ["plan.json"]


@pytest.mark.parametrize("mutate, field, text", [
    (lambda d: d.update(format="jsnake-plan/0"), "format", "this version reads"),
    (lambda d: d.update(format="something"), "format", "is this a plan file"),
    (lambda d: d.pop("robot"), "robot", "is missing"),
    (lambda d: d["robot"].update(segment_length_mm="15"), "robot.segment_length_mm",
     "expected a finite number"),
    (lambda d: d["problem"].update(sha256="abc"), "problem.sha256", "64 lowercase hex"),
    (lambda d: d["path"].update(joints=[]), "path.joints", "is missing or empty"),
    (lambda d: d["path"]["joints"][0].pop("twist_deg"), "path.joints[0].twist_deg",
     "is missing"),
    (lambda d: d["path"]["joints"][1].update(twist_deg=360.0), "path.joints[1].twist_deg",
     "expected an angle in [0, 360)"),
    (lambda d: d["path"]["points_mm"].pop(), "path.points_mm", "must list 13 points"),
    (lambda d: d["path"]["points_mm"][2].__setitem__(1, None), "path.points_mm[2][1]",
     "expected a finite number"),
    (lambda d: d["path"].pop("min_clearance_mm"), "path.min_clearance_mm", "is missing"),
    (lambda d: d["solver"]["search"].update(seed=1.5), "solver.search.seed",
     "expected an integer"),
    (lambda d: d.pop("solver"), "solver.search", "is missing"),
])
def test_read_rejects_malformed_plans_naming_file_and_field(plan, tmp_path, mutate, field, text):
    d = copy.deepcopy(plan[0])
    mutate(d)
    f = tmp_path / "bad.json"
    f.write_text(json.dumps(d))
    with pytest.raises(PlanFileError) as ei:
        planfile.read_plan(f)
    msg = ei.value.message
    assert msg.startswith(f"{f}: ")
    assert f"'{field}'" in msg
    assert text in msg
    assert ei.value.exit_code == 2


def test_read_missing_and_broken_files(tmp_path):
    with pytest.raises(PlanFileError, match="no such plan file"):
        planfile.read_plan(tmp_path / "nope.json")
    f = tmp_path / "broken.json"
    f.write_text('{"format": "jsnake-plan/1",\n  "robot": }')
    with pytest.raises(PlanFileError, match=r"not valid JSON \(line 2, column 12"):
        planfile.read_plan(f)


def test_unknown_sections_are_kept(plan, tmp_path):
    """Sections this reader does not know (a later stage's) survive a write/read."""
    d = copy.deepcopy(plan[0])
    d["notes"] = {"operator": "lab 2", "runs": [1, 2]}
    d["solver"]["extra_stage"] = {"status": "ok"}
    out = planfile.write_plan(tmp_path / "p.json", d)
    back = planfile.read_plan(out)
    assert back["notes"] == d["notes"]
    assert back["solver"]["extra_stage"] == {"status": "ok"}
