"""hw.commands: vocabulary, JSON I/O, validation and the board's interlocks."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw.commands import (
    AXES,
    BEND_TOL_MM,
    PROTOTYPE_AXES,
    AxisTable,
    Dwell,
    FjmExtend,
    Home,
    Jam,
    MachineState,
    Move,
    Release,
    TendonPull,
    bend_allowed,
    check_command,
    check_schedule,
    command_from_json,
    example_ftl_schedule,
    implied_bend_deg,
    schedule_from_json,
    schedule_to_json,
    steered_joints,
    tendon_bend_margin_mm,
    tendon_passage_mm,
    tendon_pulls_for_bend,
)
from hw.errors import InterlockViolation, ScheduleError

T = PROTOTYPE_AXES


def test_hw_imports_without_planner():
    import subprocess
    import sys
    code = ("import sys; sys.modules['planner'] = None\n"
            "import hw.commands, hw.protocol, hw.emulator, hw.driver, hw.journal\n"
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def _eq1(theta, dgamma, psi, r):
    """Eq. (1) of the paper as printed (the closed form in hw.commands must equal it)."""
    phi = math.atan(math.tan(psi) * math.cos(dgamma))
    return 2 * r * (1 - math.cos(psi) / math.cos(phi) * math.cos(phi - theta / 2))


@settings(max_examples=100, deadline=None)
@given(st.floats(0, 15), st.floats(0, 360))
def test_tendon_passage_matches_eq1(bend, twist):
    got = tendon_passage_mm(bend, twist, T)
    want = _eq1(math.radians(bend), math.radians(twist), math.radians(T.tendon_polar_deg),
                T.cap_radius_mm)
    assert got == pytest.approx(want, abs=1e-12)


def test_inner_tendon_pull_at_15deg_is_full_straight_gap():
    # at theta = 2 alpha the contact point reaches the inner tendon outlet: the passage
    # vanishes, so the pull equals the straight gap 2r(1 - cos alpha) (0.787 mm)
    pulls = tendon_pulls_for_bend(15.0, 0.0, T)
    gap = 2 * T.cap_radius_mm * (1 - math.cos(math.radians(7.5)))
    assert pulls["tendon1"] == pytest.approx(gap, rel=1e-12)
    assert gap == pytest.approx(0.7865, abs=1e-4)
    assert pulls["tendon2"] == pytest.approx(pulls["tendon4"], abs=1e-12)  # symmetry
    assert pulls["tendon3"] < 0


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.floats(0.5, 14.9), st.floats(0, 360))
def test_bend_within_limit_accepted_and_implied_bend_not_larger(bend, direction):
    pulls = tendon_pulls_for_bend(bend, direction, T)
    # golden-section accuracy ~1e-6 mm, far inside the board's 1.25e-3 mm step tolerance
    assert tendon_bend_margin_mm(pulls, T) >= -2e-5
    # the pulled tendons alone are satisfiable with at most the commanded bend
    assert implied_bend_deg(pulls, T) <= bend + 2e-3   # search accuracy ~1e-3 deg


@settings(max_examples=80, deadline=None, derandomize=True)
@given(st.floats(0, 0.79), st.floats(0, 0.79), st.integers(0, 3))
def test_board_refuses_exactly_the_pulls_that_need_more_than_15deg(p1, p2, k):
    # two adjacent tendons pulled, the other two paid out
    a1, a2 = f"tendon{k + 1}", f"tendon{(k + 1) % 4 + 1}"
    pulls = {a: -1.5 for a in ("tendon1", "tendon2", "tendon3", "tendon4")}
    pulls[a1], pulls[a2] = p1, p2
    pulls = {a: T[a].to_mm(T[a].to_steps(v)) for a, v in pulls.items()}   # what the board sees
    # the board accepts pulls within half a micro-step (1.25 um) of reachable ones
    need = implied_bend_deg(pulls, T, tol_mm=0.5 / T["tendon1"].steps_per_mm)
    margin = tendon_bend_margin_mm(pulls, T, iters=36)
    if abs(need - 15.0) < 0.05 or abs(margin + 0.5 / T["tendon1"].steps_per_mm) < 3e-5:
        return          # too close to the boundary for the step-rounding tolerance
    bad = check_command(MachineState(), Move(pulls, 5.0), T)
    if need > 15.0:
        assert bad is not None and bad[0] == "bend", (pulls, need)
        assert "beyond the 15 deg limit" in bad[1]
    else:
        assert bad is None, (pulls, need, bad)


def test_single_tendon_pull_limit_exact_numbers():
    # tendon 1 alone: 0.78 mm (< 0.7865) is fine, 0.80 mm is beyond any bend <= 15 deg
    s = MachineState()
    assert check_command(s, TendonPull(1, 0.78), T) is None
    bad = check_command(s, TendonPull(1, 0.80), T)
    assert bad is not None and bad[0] == "bend"
    # implied bend of a 0.5 mm single pull: solve 2r(cos(a - t/2) - cos a) = 0.5
    r, a = T.cap_radius_mm, math.radians(7.5)
    want = math.degrees(2 * (a - math.acos(math.cos(a) + 0.5 / (2 * r))))
    assert implied_bend_deg({"tendon1": 0.5}, T) == pytest.approx(want, abs=1e-4)


def test_moving_a_jammed_fjm_is_refused():
    s = MachineState()
    s.jammed[2] = True
    bad = check_command(s, FjmExtend(2, 10.0), T)
    assert bad is not None and bad[0] == "jammed"
    # a base advance drags jammed FJMs unless they retract by the same amount
    s.positions["fjm2"] = T["fjm2"].to_steps(50.0)
    bad = check_command(s, Move({"base": 10.0}, 2.0), T)
    assert bad is not None and bad[0] == "jammed"
    assert check_command(s, Move({"base": 10.0, "fjm2": 40.0}, 2.0), T) is None
    assert check_command(s, Move({"base": 10.0, "fjm2": 40.1}, 2.0), T)[0] == "jammed"
    # released FJMs may move
    assert check_command(s, FjmExtend(1, 10.0), T) is None


def test_speed_and_range_limits():
    s = MachineState()
    assert check_command(s, Move({"base": 10.0}, 0.9), T)[0] == "speed"   # 10 mm/s limit
    assert check_command(s, Move({"base": 10.0}, 1.0), T) is None
    assert check_command(s, Move({"base": 301.0}, 100.0), T)[0] == "range"
    assert check_command(s, FjmExtend(1, 200.5), T)[0] == "range"
    assert check_command(s, TendonPull(3, -4.5), T)[0] == "range"


def test_not_homed_refuses_motion_but_allows_home_and_vacuum():
    s = MachineState(homed=False)
    assert check_command(s, FjmExtend(1, 1.0), T)[0] == "not_homed"
    assert check_command(s, Home(), T) is None
    assert check_command(s, Jam(1), T) is None


@pytest.mark.parametrize("obj,field", [
    ({"op": "jam", "fjm": 5}, "schedule[1].fjm"),
    ({"op": "jam"}, "schedule[1].fjm"),
    ({"op": "move", "axes": {"fjm5": 1.0}, "duration_s": 1.0}, "schedule[1].axes.fjm5"),
    ({"op": "move", "axes": {"base": "x"}, "duration_s": 1.0}, "schedule[1].axes.base"),
    ({"op": "move", "axes": {"base": 1.0}, "duration_s": -1}, "schedule[1].duration_s"),
    ({"op": "dwell", "seconds": float("nan")}, "schedule[1].seconds"),
    ({"op": "fly"}, "schedule[1].op"),
    ({"op": "home", "speed": 3}, "schedule[1].speed"),
    ({"op": "tendon_pull", "tendon": 0, "length_mm": 0.1}, "schedule[1].tendon"),
    ({"op": "release", "fjm": True}, "schedule[1].fjm"),
])
def test_validation_errors_name_the_field(obj, field):
    with pytest.raises(ScheduleError) as ei:
        schedule_from_json([{"op": "home"}, obj])
    assert ei.value.field == field
    assert field in ei.value.message


def test_plan_dict_and_errors():
    s = schedule_from_json({"schedule": [{"op": "home"}, {"op": "dwell", "seconds": 1}]})
    assert s == [Home(), Dwell(1.0)]
    with pytest.raises(ScheduleError, match="no 'schedule' key"):
        schedule_from_json({"format": "x"})
    with pytest.raises(ScheduleError, match="expected a list"):
        schedule_from_json("nope")


_cmds = st.one_of(
    st.builds(Jam, st.integers(1, 4)), st.builds(Release, st.integers(1, 4)),
    st.builds(Dwell, st.floats(0, 3600)), st.just(Home()),
    st.builds(TendonPull, st.integers(1, 4), st.floats(-4, 2),
              st.one_of(st.none(), st.floats(0, 10))),
    st.builds(FjmExtend, st.integers(1, 4), st.floats(0, 200),
              st.one_of(st.none(), st.floats(0, 10)), st.one_of(st.none(), st.integers(0, 9))),
    st.builds(Move, st.dictionaries(st.sampled_from(AXES), st.floats(-5, 300), min_size=1),
              st.floats(0, 100)),
)


@settings(max_examples=150, deadline=None)
@given(st.lists(_cmds, max_size=12))
def test_json_roundtrip(cmds):
    import json
    text = json.dumps(schedule_to_json(cmds))
    back = schedule_from_json(json.loads(text))
    assert back == cmds
    for c in back:
        assert isinstance(c.describe(), str) and c.describe()


def test_example_schedule_passes_interlocks_and_ends_jammed():
    s = example_ftl_schedule(3)
    states = check_schedule(s)
    assert all(states[-1].jammed.values())
    assert states[-1].positions["base"] == T["base"].to_steps(45.0)


def test_check_schedule_names_the_step():
    s = [FjmExtend(1, 10.0), Jam(1), FjmExtend(1, 20.0)]
    with pytest.raises(InterlockViolation) as ei:
        check_schedule(s)
    assert ei.value.field == "schedule[2]"
    assert "jammed" in ei.value.message


def test_axis_table_json_roundtrip_and_validation():
    t = AxisTable.from_json(T.to_json())
    assert t == T
    with pytest.raises(ValueError):
        AxisTable(axes=T.axes[:-1])
    assert command_from_json({"op": "dwell", "seconds": 2}) == Dwell(2.0)


def test_regression_implied_bend_of_exact_15deg_pull_was_inf():
    # bug: the 15 deg pull of the inner tendon (0.786522 mm = the whole straight gap) is
    # reachable only at exactly 15 deg, and the bisection's zero tolerance reported inf
    pulls = tendon_pulls_for_bend(15.0, 0.0, T)
    # the pull 2r(cos(alpha - theta/2) - cos(alpha)) is flat at theta = 2 alpha (second
    # derivative -r/2), so the 1e-6 mm tolerance is worth sqrt(4e-6 / r) rad = 0.017 deg
    assert implied_bend_deg(pulls, T) == pytest.approx(15.0, abs=0.02)
    assert check_command(MachineState(), Move(pulls, 5.0), T) is None


def test_regression_sub_half_step_pull_rounds_to_zero_on_the_board():
    # found by hypothesis: tendon2 = 0.001 mm is 0.4 micro-steps and rounds to 0, so the
    # board sees {0.75, 0, -1.5, -1.5} mm (feasible: 11.77 deg), not a contradiction
    pulls = {"tendon1": 0.75, "tendon2": 0.001, "tendon3": -1.5, "tendon4": -1.5}
    assert check_command(MachineState(), Move(pulls, 5.0), T) is None
    assert implied_bend_deg(pulls, T) == math.inf        # the unrounded pulls contradict
    assert T["tendon2"].to_steps(0.001) == 0
    rounded = {a: T[a].to_mm(T[a].to_steps(v)) for a, v in pulls.items()}
    assert implied_bend_deg(rounded, T) == pytest.approx(11.7699, abs=1e-3)


# ------------------------------------------------------------------ bend rule, per cycle
T3 = AxisTable(steer_joints=3, segment_length_mm=15.0,
               axes=tuple(a if a.kind != "tendon" else
                          type(a)(a.name, -10.0, 10.0, a.max_speed_mm_s, a.steps_per_mm)
                          for a in PROTOTYPE_AXES.axes))
GAP = 2 * T.cap_radius_mm * (1 - math.cos(math.radians(7.5)))     # 0.786522 mm per joint


def _run(cmds, table):
    """check_command + apply_command over ``cmds``; the first refusal or None."""
    from hw.commands import apply_command
    s = MachineState()
    for c in cmds:
        bad = check_command(s, c, table)
        if bad is not None:
            return bad, s
        s = apply_command(s, c, table)
    return None, s


def test_regression_steer_joints_12_let_one_head_joint_take_a_12_joint_pull():
    """Bug: board_table set steer_joints = 12 and the board divided every absolute pull by
    12, so 2.0 mm on tendon 1 after a one-segment advance (2.54x the 0.7865 mm a single
    joint can take at 15 deg) was accepted (0.167 mm per joint).  Now the pulls since the
    last re-referencing jam are shared only by the joints the base advanced since."""
    start = [Home(), FjmExtend(1, 100.0), FjmExtend(2, 100.0), Jam(1), Jam(2), Release(1)]
    adv1 = Move({"base": 15.0, "fjm2": 85.0}, 2.0)
    bad, s = _run([*start, adv1, Move({"tendon1": 2.0}, 1.0)], T3)
    assert bad is not None and bad[0] == "bend" and "1 steered head joint" in bad[1]
    assert steered_joints(s, s.positions["base"], T3) == 1
    # 0.78 mm (one joint at < 15 deg) is fine
    assert _run([*start, adv1, Move({"tendon1": 0.78}, 1.0)], T3)[0] is None
    # after a two-segment advance two joints share the pull: 2 x 0.78 ok, 2.0 refused
    adv2 = Move({"base": 30.0, "fjm2": 70.0}, 3.0)
    assert _run([*start, adv2, Move({"tendon1": 1.56}, 1.0)], T3)[0] is None
    assert _run([*start, adv2, Move({"tendon1": 2.0}, 1.0)], T3)[0][0] == "bend"
    # the cap: a 4-segment advance still counts as steer_joints = 3 joints
    adv4 = Move({"base": 60.0, "fjm2": 40.0}, 6.0)
    assert _run([*start, adv4, Move({"tendon1": 3 * 0.78}, 1.0)], T3)[0] is None
    assert _run([*start, adv4, Move({"tendon1": 4 * 0.78}, 1.0)], T3)[0][0] == "bend"


def test_bend_counts_from_the_last_jam_after_an_advance_and_cannot_be_stacked():
    start = [Home(), FjmExtend(1, 100.0), FjmExtend(2, 100.0), Jam(1), Jam(2), Release(1),
             Move({"base": 15.0, "fjm2": 85.0}, 2.0), Move({"tendon1": 0.78}, 1.0), Jam(1)]
    bad, s = _run(start, T3)
    assert bad is None and s.tendon_ref["tendon1"] == T3["tendon1"].to_steps(0.78)
    assert s.base_ref == T3["base"].to_steps(15.0)
    # next cycle: one more segment, another 0.78 mm on top of the held shape: ok
    nxt = [Release(2), FjmExtend(2, 100.0), Jam(2), Release(1),
           Move({"base": 30.0, "fjm2": 85.0}, 2.0)]
    assert _run([*start, *nxt, Move({"tendon1": 1.56}, 1.0)], T3)[0] is None
    assert _run([*start, *nxt, Move({"tendon1": 1.60}, 1.0)], T3)[0][0] == "bend"
    # release-pull-jam-release-pull without an advance: the second jam does not
    # re-reference, so the two pulls add up on the same head joint and are refused
    stack = [Release(1), Move({"tendon1": 1.56}, 1.0)]
    bad, _ = _run([*start, *stack], T3)
    assert bad is not None and bad[0] == "bend"


def test_regression_margin_undershoot_exact_15deg_accepted_15_01deg_refused():
    """Bug report: the nested golden-section margin undershot (reported ~5e-4 mm) at
    exactly 15 deg, so a legitimate 15 deg head bend could be refused.  The test is now
    closed form (min-norm bend vector, no search) with a 1e-6 mm slack."""
    for d in (0.0, 17.0, 45.0, 90.0, 133.0, 200.0, 270.0, 359.0):
        p = tendon_pulls_for_bend(15.0, d, T, joints=1)
        assert bend_allowed(p, T, 1, BEND_TOL_MM), d
        assert tendon_bend_margin_mm(p, T) >= -1e-9, d
        p3 = tendon_pulls_for_bend(15.0, d, T3, joints=3)
        assert bend_allowed(p3, T3, 3, BEND_TOL_MM), d
    # towards a tendon the margin is exactly 0 at 15 deg (the whole 0.786522 mm gap)
    p = tendon_pulls_for_bend(15.0, 0.0, T)
    assert p["tendon1"] == pytest.approx(GAP, abs=1e-12)
    assert abs(tendon_bend_margin_mm(p, T)) < 1e-9
    # on the board (rounded to 2.5 um steps, one step of slack): 315 steps accepted
    assert check_command(MachineState(), TendonPull(1, 0.7875), T) is None
    assert check_command(MachineState(), TendonPull(1, 0.79), T)[0] == "bend"   # 316 steps
    # 15.01 deg: with alpha = 7.5 deg eq. 1 peaks at theta = 2 alpha = 15 deg, so its
    # pulls are reachable at a smaller bend; with alpha = 10 deg (monotone to 20 deg)
    # they are refused and 15 deg is accepted
    T10 = AxisTable(tendon_polar_deg=10.0)
    assert bend_allowed(tendon_pulls_for_bend(15.0, 0.0, T10), T10, 1, BEND_TOL_MM)
    assert not bend_allowed(tendon_pulls_for_bend(15.01, 0.0, T10), T10, 1, BEND_TOL_MM)
    assert implied_bend_deg(tendon_pulls_for_bend(15.01, 0.0, T10), T10) == \
        pytest.approx(15.01, abs=1e-4)
    assert not bend_allowed(tendon_pulls_for_bend(15.01, 90.0, T10), T10, 1, BEND_TOL_MM)
    # (towards 30 deg tendon 2, 60 deg off, is past its eq. 1 peak at 10 deg: the same
    # pulls are taut at a smaller bend, which is what the head does)
    assert implied_bend_deg(tendon_pulls_for_bend(15.01, 30.0, T10), T10) < 15.0
    assert implied_bend_deg(tendon_pulls_for_bend(15.01, 0.0, T), T) < 15.0


def test_diagonal_pulls_past_the_eq1_peak_invert_to_the_smaller_bend():
    """Eq. 1 is not monotone off-axis: towards 45 deg, tendons 1 and 2 (45 deg off)
    shorten most at tan(theta/2) = tan(alpha) cos(45 deg), theta = 10.64 deg.  Pulls of
    a 15 deg diagonal bend are therefore already taut at the smaller root theta' of
    f(theta') = f(15 deg): the board reports that (the head stops there: safe), and
    pulls beyond the peak's are impossible and refused."""
    a = math.radians(7.5)
    peak = 2 * math.degrees(math.atan(math.tan(a) * math.cos(math.radians(45))))
    assert peak == pytest.approx(10.64, abs=0.01)
    r = T.cap_radius_mm
    R = math.hypot(math.cos(a), math.sin(a) * math.cos(math.radians(45)))
    phi = math.atan2(math.sin(a) * math.cos(math.radians(45)), math.cos(a))
    for bend in (12.0, 15.0, 18.0):
        p = tendon_pulls_for_bend(bend, 45.0, T)
        q = p["tendon1"] / (2 * r)
        # on the diagonal 2r(R cos(h - phi) - cos a) = q: smaller root
        want = 2 * math.degrees(phi - math.acos((q + math.cos(a)) / R))
        got = implied_bend_deg(p, T, tol_mm=0.0)
        assert got == pytest.approx(want, abs=1e-7) and got < peak
        assert check_command(MachineState(), Move(p, 5.0), T) is None
    top = tendon_pulls_for_bend(peak, 45.0, T)
    over = {k: (v + 0.01 if v > 0 else v) for k, v in top.items()}
    assert implied_bend_deg(over, T, tol_mm=0.0) == math.inf
    bad = check_command(MachineState(), Move(over, 5.0), T)
    assert bad is not None and bad[0] == "bend" and "impossible" in bad[1]


def test_axis_table_with_segment_length_roundtrips_over_identify():
    from hw import protocol as P
    ident = P.Identity(1, (1, 0, 0), 5, 16, 500, 1.0, T3)
    _, back = P.decode_identify(P.encode_identify(9, ident))
    assert back.table.segment_length_mm == 15.0 and back.table.steer_joints == 3
    assert AxisTable.from_json(T3.to_json()) == T3
