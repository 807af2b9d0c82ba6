"""Path search: real OMPL planners on the shipped problems, checked independently.

Every returned path is re-checked here without the search's own code: the joint points
are recomputed from the returned bends with planner.kinematics, the capsule clearance
with planner.geometry, bends against the problem's limit and the tip against the goal.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import geometry, kinematics, search
from planner.errors import InfeasibleProblemError
from planner.problem import FORMAT, load_problem, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted(p.stem for p in (ROOT / "problems").glob("*.toml"))
PAPER = [n for n in SHIPPED if n.startswith(("c_", "s_"))]


def _load(name):
    return load_problem(ROOT / "problems" / f"{name}.toml")


def _load_bad(name):
    return load_problem(ROOT / "problems" / "bad" / f"{name}.toml")


def independent_check(problem, res):
    """Recompute everything from the returned bends; return the measured quantities."""
    assert res.status == "exact"
    n = len(res.bends)
    assert 1 <= n <= problem.robot.segment_count
    # bends within the limit (the search clips at limit * (1 - 1e-9))
    assert np.all(res.bends >= 0.0)
    assert np.all(res.bends <= problem.bend_limit + 1e-12), np.degrees(res.bends.max())
    if problem.dim == 2:
        # the 2D path is planar: directions 0 or 180 deg and signed bends consistent
        assert np.all(np.isclose(res.directions, 0.0) | np.isclose(res.directions, math.pi))
        sgn = np.where(np.isclose(res.directions, math.pi), -1.0, 1.0)
        np.testing.assert_allclose(res.signed_bends, sgn * res.bends, atol=1e-12)
        h0 = math.atan2(problem.entry.direction[1], problem.entry.direction[0])
        fk = kinematics.planar_forward_kinematics(problem.robot, res.signed_bends,
                                                  entry_xy=problem.entry.position[:2],
                                                  entry_heading=h0)
    else:
        fk = kinematics.forward_kinematics(problem.robot, res.bends, res.directions,
                                           entry_position=problem.entry.position,
                                           entry_rotation=problem.entry.rotation)
    np.testing.assert_allclose(fk.points, res.points, atol=1e-9)
    np.testing.assert_allclose(fk.points[0], problem.entry.position, atol=1e-12)
    # every segment capsule clear by the margin (geometry's own capsule clearance)
    clr = geometry.segment_clearance(problem, fk.poles[:, 0], fk.poles[:, 1],
                                     problem.robot.radius)
    assert clr.min() >= problem.margin, (clr.min(), problem.margin)
    # (geometry refines its 0.5 mm sampling around the coarse minimum: +-0.03 mm)
    np.testing.assert_allclose(res.min_clearance, clr.min(), atol=3e-5)
    # and densely sampled (0.1 mm) with the raw signed distance
    t = np.linspace(0.0, 1.0, 151)[None, :, None]
    dense = fk.poles[:, :1] + t * (fk.poles[:, 1:] - fk.poles[:, :1])
    sd = geometry.signed_distance(problem, dense.reshape(-1, 3))
    assert sd.min() - problem.robot.radius >= problem.margin - 1e-9
    # the tip (distal pole of the last slot) within the goal tolerance
    err = np.linalg.norm(fk.tip - problem.goal.position)
    assert err <= problem.goal.tolerance, err
    np.testing.assert_allclose(res.tip_error, err, atol=1e-12)
    # length: n segments plus the rolling-cap gaps of joints 1..n-1
    length = n * problem.robot.segment_length + kinematics.joint_gap(
        problem.robot, res.bends[1:]).sum()
    np.testing.assert_allclose(res.length, length, rtol=1e-12)
    return {"clearance": clr, "tip_error": err}


@pytest.mark.parametrize("name", SHIPPED)
def test_default_planner_solves_every_shipped_problem(name):
    problem = _load(name)
    assert search.diagnose(problem) == []
    res = search.find_path(problem, seed=1, time_limit=20.0)
    assert res.planner == search.DEFAULT_PLANNER
    independent_check(problem, res)


@pytest.mark.parametrize("planner", search.PLANNERS)
def test_each_planner_finds_a_valid_path_on_a_paper_channel(planner):
    problem = _load("s_sharp")
    res = search.find_path(problem, planner=planner, seed=2, time_limit=20.0)
    assert res.planner == planner
    independent_check(problem, res)


def test_planners_agree_on_the_paper_channel_shape():
    """Different planners find different paths, but all follow the same channel: the tip
    ends within the tolerance and the summed turn matches the channel's 120 deg."""
    problem = _load("c_sharp")
    turns = []
    for planner in search.PLANNERS:
        res = search.find_path(problem, planner=planner, seed=3, time_limit=20.0)
        independent_check(problem, res)
        turns.append(math.degrees(res.signed_bends.sum()))
    # the tip direction is free within the tolerance; the channel turns 120 deg
    assert all(abs(t - 120.0) < 10.0 for t in turns), turns


def test_seed_reproduces_the_search_and_different_seeds_differ():
    problem = _load("c_gentle")
    a = search.find_path(problem, seed=7)
    b = search.find_path(problem, seed=7)
    c = search.find_path(problem, seed=8)
    np.testing.assert_array_equal(a.bends, b.bends)
    np.testing.assert_array_equal(a.directions, b.directions)
    assert not np.array_equal(a.bends, c.bends)


def test_unknown_planner_is_rejected():
    with pytest.raises(ValueError, match="unknown planner 'PRM'"):
        search.find_path(_load("c_gentle"), planner="PRM")


def test_narrow_channel_keeps_the_body_off_the_walls():
    """C-sharp leaves 2.0 mm beyond the margin with the body on the centreline (the
    designed chain keeps 1.6 mm); the centring refinement must keep at least a quarter of
    the 2 mm everywhere, on every seed tried (the search alone only guarantees 0)."""
    problem = _load("c_sharp")
    for seed in (4, 5, 6):
        m = independent_check(problem, search.find_path(problem, seed=seed))
        assert m["clearance"].min() - problem.margin >= 0.25 * 2.0e-3


# ----------------------------------------------------------------------------- verify_path
def test_verify_path_reports_each_kind_of_violation():
    problem = _load("c_sharp")
    res = search.find_path(problem, seed=0)
    assert search.verify_path(problem, res.bends, res.directions) == []
    lim = problem.bend_limit
    over = res.bends.copy()
    over[5] = lim + math.radians(1.0)
    msgs = search.verify_path(problem, over, res.directions)
    assert any(m.startswith("joint 5 bends 16.000 deg, above the 15.0 deg limit") for m in msgs)
    # a straight robot runs into the wall of the 120 deg C channel and misses the goal
    straight = np.zeros(problem.robot.segment_count)
    msgs = search.verify_path(problem, straight, straight)
    assert any(re.match(r"segment \d+ is -?\d+\.\d+ mm from a wall", m) for m in msgs)
    assert any(m.startswith("the tip is ") and "beyond the 2.00 mm tolerance" in m
               for m in msgs)
    too_many = np.zeros(problem.robot.segment_count + 1)
    assert any("more than the robot's 12 segments" in m
               for m in search.verify_path(problem, too_many, too_many))


# ----------------------------------------------------------------------------- diagnoses
def _reasons(name):
    problem = _load_bad(name)
    reasons = search.diagnose(problem)
    with pytest.raises(InfeasibleProblemError) as ei:
        search.find_path(problem)
    assert ei.value.reasons == reasons
    assert ei.value.exit_code == 2
    return reasons


def test_diagnosis_channel_narrower_than_the_body():
    # 20 mm tube, a 10 mm sphere whose surface is 4 mm from the axis: the widest gap left
    # is 10 + 4 = 14 mm (the diagnosis samples cross-sections at 0.25 mm)
    (reason,) = _reasons("infeasible_narrow")
    m = re.fullmatch(r"the channel narrows to (\d+\.\d) mm at s = (\d+) mm, below the 15 mm body",
                     reason)
    assert m, reason
    assert abs(float(m.group(1)) - 14.0) <= 0.1
    assert abs(float(m.group(2)) - 60.0) <= 3.0


def test_diagnosis_turn_tighter_than_the_bend_limit():
    (reason,) = _reasons("infeasible_turn")
    m = re.fullmatch(r"the turn at s = (\d+) mm \(radius (\d+\.\d) mm, (\d+) deg\) needs "
                     r"(\d+\.\d) deg per joint even on the widest line the channel allows, "
                     r"above the 10 deg limit", reason)
    assert m, reason
    assert 40 <= float(m.group(1)) <= 103          # within the arc (s = 40 .. 102.8 mm)
    assert abs(float(m.group(2)) - 40.0) < 0.5
    assert m.group(3) == "90"
    # racing line: w = 10 - 7.5 - 0.5 + sagitta 15^2/(8*40); R' = 40 - w + 2w/(1-cos 45deg)
    w = 2.0 + 15.0 ** 2 / (8 * 40.0)
    r_fit = 40.0 - w + 2 * w / (1 - math.cos(math.radians(45)))
    assert float(m.group(4)) > 2 * math.degrees(math.asin(15.0 / (2 * r_fit))) - 0.1


def test_turn_diagnosis_is_not_over_conservative():
    """A 90 deg turn at 60 mm radius (15.2 deg per joint on the centreline) is feasible at
    15 deg on a slightly wider line: no diagnosis, and the search finds a verified path.
    The tube opens into a chamber holding the goal, so the chain's length need not match
    the route to the millimetre."""
    d = {"format": FORMAT, "name": "turn60", "dim": 2, "bend_mode": "sharp", "margin_mm": 0.5,
         "entry": {"position_mm": [0.0, 0.0], "direction": [0.0, 1.0]},
         "channel": [{"inner_diameter_mm": 20.0, "pieces": [
             {"kind": "straight", "length_mm": 10.0},
             {"kind": "arc", "radius_mm": 60.0, "angle_deg": 90.0, "turn": "left"},
             {"kind": "straight", "length_mm": 20.0}]}],
         "chamber": [{"name": "room", "shape": "sphere", "center_mm": [-95.0, 70.0],
                      "radius_mm": 30.0}],
         "goal": {"position_mm": [-95.0, 70.0], "tolerance_mm": 2.0}}
    problem = problem_from_dict(d)
    assert search.diagnose(problem) == []
    independent_check(problem, search.find_path(problem, seed=0))


def test_diagnosis_goal_too_close_to_an_obstacle():
    (reason,) = _reasons("infeasible_goal")
    assert reason == ("the goal lies 3.00 mm from obstacle 'post': the tip's body (radius "
                      "7.5 mm) plus the 0.50 mm margin cannot get within the 2.0 mm tolerance "
                      "of it")


def test_diagnosis_entry_blocked():
    (reason,) = _reasons("infeasible_entry")
    # sphere of 2 mm at (-5, -2) mm: distance from the entry sqrt(29) - 2 = 3.385 mm
    expected = math.sqrt(29.0) - 2.0
    m = re.fullmatch(r"the entry is blocked: the entry point is (\d+\.\d\d) mm from a wall, the "
                     r"15 mm body plus the 0\.50 mm margin needs 8\.00 mm", reason)
    assert m, reason
    assert abs(float(m.group(1)) - expected) <= 0.006


def test_diagnosis_route_longer_than_the_robot():
    (reason,) = _reasons("infeasible_long")
    spec = _load_bad("infeasible_long").robot
    reach = 12 * 15.0 + 11 * 1000 * float(kinematics.joint_gap(spec, math.radians(15.0)))
    assert f"longer than the {reach:.0f} mm the 12-segment robot reaches" in reason
    assert reason.startswith("the route is 300 mm long")


# ----------------------------------------------------------------------------- clearance field
@pytest.mark.parametrize("name", ["c_sharp", "gastric_3d"])
def test_clearance_field_interpolates_the_signed_distance(name):
    """The lazily filled grid agrees with geometry.signed_distance where the search
    uses it without falling back to the exact value (outside the propagator's band)."""
    problem = _load(name)
    f = search.ClearanceField(problem)
    rng = np.random.default_rng(0)
    _, pts, _ = problem.route
    q = pts[rng.integers(0, len(pts), 3000)] + rng.normal(0.0, 0.004, (3000, 3)) * (
        np.array([1.0, 1.0, 0.0]) if problem.dim == 2 else 1.0)
    a = f(q)
    b = geometry.signed_distance(problem, q)
    band = search.FIELD_BAND_2D if problem.dim == 2 else search.FIELD_BAND_3D
    assert np.max(a - b) < band                      # never over-estimates by the band
    assert np.max(np.abs(a - b)) < 2 * f.h           # and is close on the whole
    assert f.evaluated > 0
    far = f(np.array([[10.0, 10.0, 10.0]]))
    assert far[0] == -np.inf


# ----------------------------------------------------------------------------- properties
_C_SHARP = None


def _c_sharp():
    global _C_SHARP
    if _C_SHARP is None:
        _C_SHARP = _load("c_sharp")
    return _C_SHARP


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-20.0, 20.0), min_size=12, max_size=12))
def test_verify_path_flags_exactly_the_joints_above_the_limit(signed_deg):
    """For any planar chain, the bend messages name exactly the joints above 15 deg and
    the tip message appears exactly when the tip is outside the tolerance."""
    problem = _c_sharp()
    k = np.radians(signed_deg)
    bends, dirs = np.abs(k), np.where(k < 0, math.pi, 0.0)
    msgs = search.verify_path(problem, bends, dirs)
    flagged = sorted(int(m.split()[1]) for m in msgs if m.startswith("joint "))
    assert flagged == [i for i, d in enumerate(signed_deg) if abs(d) > 15.0 + 1e-7]
    h0 = math.atan2(problem.entry.direction[1], problem.entry.direction[0])
    tip = kinematics.planar_forward_kinematics(problem.robot, k, entry_heading=h0).tip
    far = np.linalg.norm(tip - problem.goal.position) > problem.goal.tolerance
    assert any(m.startswith("the tip is ") for m in msgs) == far


def _die():
    import os
    import signal

    os.kill(os.getpid(), signal.SIGKILL)


def test_a_dying_search_process_is_a_search_failure_not_a_hang():
    from planner.errors import SearchFailedError

    with pytest.raises(SearchFailedError, match=r"died without a result \(signal 9\)"):
        search._run_isolated(_die)
    # and an exception inside the child comes back as itself
    with pytest.raises(ZeroDivisionError):
        search._run_isolated(divmod, 1, 0)


def test_tip_turns_towards_the_goal_approach_direction():
    """gastric_3d asks for an approach along the far wall's normal; the search reports the
    tip's angle to it (recomputed here from the kinematics) and keeps it small."""
    problem = _load("gastric_3d")
    res = search.find_path(problem, seed=2)
    independent_check(problem, res)
    fk = kinematics.forward_kinematics(problem.robot, res.bends, res.directions,
                                       problem.entry.position, problem.entry.rotation)
    ang = math.degrees(math.acos(float(np.clip(fk.tip_direction @ problem.goal.approach,
                                               -1, 1))))
    assert res.diagnostics["approach_error_deg"] == pytest.approx(ang, abs=1e-9)
    assert ang < 15.0


def _detour_problem():
    """A tube opening into a round chamber with a post on the straight line to the goal:
    the route runs through the post, so following it fails and the body must go round."""
    d = {"format": FORMAT, "name": "detour", "dim": 2, "bend_mode": "sharp", "margin_mm": 0.5,
         "entry": {"position_mm": [0.0, 0.0], "direction": [0.0, 1.0]},
         "channel": [{"inner_diameter_mm": 20.0,
                      "pieces": [{"kind": "straight", "length_mm": 52.0}]}],
         "chamber": [{"name": "room", "shape": "sphere", "center_mm": [0.0, 110.0],
                      "radius_mm": 75.0}],
         "obstacle": [{"name": "post", "shape": "sphere", "center_mm": [0.0, 100.0],
                       "radius_mm": 4.0}],
         "goal": {"position_mm": [0.0, 165.0], "tolerance_mm": 2.0}}
    return problem_from_dict(d)


def test_obstacle_on_the_route_is_avoided():
    """Regression: with the route guide alone no seed reached the goal in 10 s (the guide
    pulls the body back into the post); the unguided attempts that alternate with the
    guided ones go round it."""
    problem = _detour_problem()
    assert search.diagnose(problem) == []
    res = search.find_path(problem, seed=0, time_limit=20.0)
    independent_check(problem, res)
    assert res.diagnostics["guided"] is False
    # the body passes the post: some joint point is beside it, none through it
    pts = res.points[:, :2]
    beside = (np.abs(pts[:, 1] - 0.100) < 0.010) & (np.abs(pts[:, 0]) > 0.004 + 0.0075)
    assert beside.any()
