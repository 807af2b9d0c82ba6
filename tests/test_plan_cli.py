"""``jsnake plan``: the plan file, exit codes, diagnoses on purpose-built bad problems."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from planner import geometry, kinematics
from planner.cli import main
from planner.planfile import read_plan
from planner.problem import load_problem

ROOT = Path(__file__).resolve().parents[1]


def test_plan_writes_a_valid_plan_file(tmp_path, capsys):
    out = tmp_path / "plan.json"
    rc = main(["plan", str(ROOT / "problems" / "s_sharp.toml"), "-o", str(out), "--seed", "3",
               "--planner", "EST", "--time-limit", "20", "--stop-after", "search"])
    assert rc == 0
    cap = capsys.readouterr()
    assert "wrote" in cap.out and "min clearance" in cap.out
    assert "[plan] searching with EST, seed 3" in cap.err
    plan = read_plan(out)
    assert plan["solver"]["search"]["planner"] == "EST"
    assert plan["solver"]["search"]["seed"] == 3
    # the file alone reproduces a valid path: FK from the joints, geometry on the points
    problem = load_problem(ROOT / "problems" / "s_sharp.toml")
    assert plan["problem"]["sha256"] == problem.sha256
    b = np.radians([j["bend_deg"] for j in plan["path"]["joints"]])
    g = np.radians([j["twist_deg"] for j in plan["path"]["joints"]])
    assert b.max() <= problem.bend_limit + 1e-9
    fk = kinematics.forward_kinematics(problem.robot, b, g, problem.entry.position,
                                       problem.entry.rotation)
    np.testing.assert_allclose(fk.points * 1000, plan["path"]["points_mm"], atol=1e-5)
    clr = geometry.segment_clearance(problem, fk.poles[:, 0], fk.poles[:, 1],
                                     problem.robot.radius)
    assert clr.min() >= problem.margin
    assert abs(plan["path"]["min_clearance_mm"] - clr.min() * 1000) < 0.05
    assert np.linalg.norm(fk.tip - problem.goal.position) <= problem.goal.tolerance


@pytest.mark.parametrize("name, text", [
    ("infeasible_narrow", "the channel narrows to 14.0 mm"),
    ("infeasible_turn", "deg per joint even on the widest line the channel allows, above the "
                        "10 deg limit"),
    ("infeasible_goal", "the goal lies 3.00 mm from obstacle 'post'"),
    ("infeasible_entry", "the entry is blocked"),
    ("infeasible_long", "the route is 300 mm long"),
])
def test_infeasible_problems_exit_2_with_the_diagnosis(tmp_path, capsys, name, text):
    out = tmp_path / "plan.json"
    rc = main(["plan", str(ROOT / "problems" / "bad" / f"{name}.toml"), "-o", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "infeasible for this robot, so no search was run" in err
    assert text in err
    assert "Traceback" not in err
    assert not out.exists()
    assert os.listdir(tmp_path) == []


def test_stop_after_search_writes_only_the_search_sections(tmp_path):
    out = tmp_path / "p.json"
    assert main(["plan", str(ROOT / "problems" / "c_gentle.toml"), "-o", str(out),
                 "--stop-after", "search"]) == 0
    plan = read_plan(out)
    assert set(plan) == {"format", "robot", "problem", "path", "solver"}
    assert set(plan["solver"]["stage_times_s"]) == {"load", "search"}


def test_malformed_problem_exits_2(tmp_path, capsys):
    rc = main(["plan", str(ROOT / "problems" / "bad" / "unknown_key.toml"), "-o",
               str(tmp_path / "p.json")])
    assert rc == 2
    assert "unknown field" in capsys.readouterr().err


def test_bad_time_limit_exits_2(tmp_path, capsys):
    rc = main(["plan", str(ROOT / "problems" / "c_gentle.toml"), "-o", str(tmp_path / "p.json"),
               "--time-limit", "0"])
    assert rc == 2
    assert "--time-limit must be a positive number" in capsys.readouterr().err


def test_same_seed_same_plan_across_processes(tmp_path):
    """Two separate `jsnake plan` processes with the same seed write the same path."""
    paths = []
    for i in range(2):
        out = tmp_path / f"p{i}.json"
        r = subprocess.run([sys.executable, "-m", "planner.cli", "plan",
                            str(ROOT / "problems" / "c_gentle.toml"), "-o", str(out),
                            "--seed", "11", "--stop-after", "search"],
                           capture_output=True, text=True, cwd=ROOT,
                           timeout=120)
        assert r.returncode == 0, r.stderr
        assert "nanobind" not in r.stderr            # no leaked OMPL objects at exit
        paths.append(json.loads(out.read_text())["path"])
    assert paths[0] == paths[1]


def test_failed_optimisation_uses_the_search_path_explicitly(tmp_path, capsys):
    """IPOPT limited to one iteration cannot solve any candidate: by default the plan is
    the verified search path, and the summary, stderr and solver.optimize say so."""
    out = tmp_path / "plan.json"
    rc = main(["plan", str(ROOT / "problems" / "c_gentle.toml"), "-o", str(out),
               "--solver-option", "ipopt.max_iter=1", "--strategy", "ES1"])
    assert rc == 0
    cap = capsys.readouterr()
    assert "WARNING: this plan is the verified search path" in cap.out
    assert "optimise FAILED" in cap.err and "VERIFIED SEARCH PATH" in cap.err
    plan = read_plan(out)
    opt = plan["solver"]["optimize"]
    assert opt["status"] == "search_path" and opt["plan_source"] == "search"
    assert "Maximum_Iterations_Exceeded" in opt["optimize_failure"]["message"]
    assert plan["path"]["source"] == "search"
    assert plan["path"]["joints"] == plan["search_path"]["joints"]
    assert all(c["segments"] == 1 for c in plan["cycles"])
    assert plan["predicted"]["tendon_only"]["mode"] == "tdcr"
    # the paper's tendon-only baseline (centre line, one segment per cycle, as a TDCR),
    # recomputed here from the problem alone
    from planner import optimize as O
    problem = load_problem(ROOT / "problems" / "c_gentle.toml")
    th, g, cyc, _ref = O.naive_plan(problem)
    base = O.predict(problem, th, g, cyc, mode="tdcr", record_rects=False)
    got = plan["predicted"]["tendon_only_naive"]
    assert got["status"] == base.status == "ok"
    assert got["peak_mN"] == pytest.approx(1e3 * base.metrics["peak_wall_force_n"], rel=1e-9)
    assert f"{got['peak_mN']:.1f} mN (baseline" in cap.out


def test_failed_optimisation_with_fail_policy_writes_nothing(tmp_path, capsys):
    out = tmp_path / "plan.json"
    rc = main(["plan", str(ROOT / "problems" / "c_gentle.toml"), "-o", str(out),
               "--solver-option", "ipopt.max_iter=1", "--on-optimize-failure", "fail"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "No plan was written (--on-optimize-failure fail)" in err
    assert "Traceback" not in err
    assert not out.exists() and os.listdir(tmp_path) == []


def test_solver_options_parse_nested_keys_and_reject_bad_ones(tmp_path, capsys):
    from planner.commands.plan import parse_solver_options
    from planner.errors import BadInputError

    assert parse_solver_options(["ipopt.max_iter=50", "ipopt.tol=1e-6", "expand=false",
                                 "ipopt.linear_solver=mumps"]) == {
        "ipopt": {"max_iter": 50, "tol": 1e-6, "linear_solver": "mumps"}, "expand": False}
    with pytest.raises(BadInputError, match="expected KEY=VALUE"):
        parse_solver_options(["max_iter"])
    rc = main(["plan", str(ROOT / "problems" / "c_gentle.toml"), "-o",
               str(tmp_path / "p.json"), "--solver-option", "oops"])
    assert rc == 2 and not (tmp_path / "p.json").exists()


def test_effort_is_recorded_in_the_plan_file(tmp_path, capsys):
    """``--effort fast`` reaches the optimiser and the plan file says so
    (``solver.optimize.effort``); an unknown effort exits 2 and writes nothing."""
    out = tmp_path / "plan.json"
    rc = main(["plan", str(ROOT / "problems" / "c_gentle.toml"), "-o", str(out),
               "--effort", "fast"])
    assert rc == 0
    plan = read_plan(out)
    assert plan["solver"]["optimize"]["effort"] == "fast"
    assert plan["solver"]["optimize"]["result"] == "optimal"
    bad = tmp_path / "bad.json"
    with pytest.raises(SystemExit) as exc:
        main(["plan", str(ROOT / "problems" / "c_gentle.toml"), "-o", str(bad),
              "--effort", "slow"])
    assert exc.value.code == 2 and not bad.exists()
    assert "--effort" in capsys.readouterr().err


def test_effort_and_force_model_choices_are_the_optimisers():
    # the CLI lists the efforts and force models literally (importing planner.optimize
    # would load CasADi on every command); they must stay planner.optimize's
    from planner import optimize as O
    from planner.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    plan = sub.choices["plan"]
    effort = next(a for a in plan._actions if a.dest == "effort")
    assert sorted(effort.choices) == sorted(O.EFFORTS)
    force = next(a for a in plan._actions if a.dest == "force_model")
    assert tuple(force.choices) == O.FORCE_MODELS
