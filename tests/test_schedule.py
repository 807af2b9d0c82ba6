"""Schedules: eq. (1) lengths checked by an independent 3D outlet computation, the
cycle's command order, the world-fixed rails, tendon-only mode and the interlocks
(bad schedules built on purpose)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw import commands as hwc
from planner import kinematics as kin
from planner import schedule as S
from planner import units
from planner.errors import InterlockError
from planner.robot import PROTOTYPE
from planner.schedule import Cycle, check_interlocks, compile_schedule

SPEC = PROTOTYPE
DEG = math.pi / 180


# --------------------------------------------------------------------------- helpers
def outlet_gaps(spec, bends, directions, psi, azimuths):
    """Independent 3D computation of the twin-outlet distance at every joint, m (n, k).

    From the FK frames only: the proximal segment's distal cap is a sphere of radius
    r around C1, the distal segment's proximal cap one around C2 = C1 + 2r n (n the
    bisector of the two axes: rolling caps); an outlet at polar angle psi and azimuth
    c sits at C1 + r Fp (sin psi cos c, sin psi sin c, cos psi) and at
    C2 + r Fd (sin psi cos c, sin psi sin c, -cos psi).  Not eq. (1)."""
    fk = kin.forward_kinematics(spec, bends, directions)
    F = fk.frames
    r = spec.cap_radius
    out = np.zeros((len(bends), len(azimuths)))
    for j in range(len(bends)):
        Fp, Fd = F[j], F[j + 1]
        bis = Fp[:, 2] + Fd[:, 2]
        bis /= np.linalg.norm(bis)
        for k, c in enumerate(azimuths):
            u = np.array([math.sin(psi) * math.cos(c), math.sin(psi) * math.sin(c)])
            o1 = r * Fp @ np.array([u[0], u[1], math.cos(psi)])
            o2 = 2 * r * bis + r * Fd @ np.array([u[0], u[1], -math.cos(psi)])
            out[j, k] = np.linalg.norm(o2 - o1)
    return out, fk


def cycles_for(bvecs, partition, order=(1, 2, 3, 4)):
    """Per-slot bends (magnitudes, directions) and cycles from one bend vector per cycle."""
    th, g, cycles = [], [], []
    for (bx, by), k in zip(bvecs, partition, strict=True):
        t, d = kin.from_bend_vector(np.array([bx, by]))
        th += [float(t)] * k
        g += [float(d)] * k
        cycles.append(Cycle(segments=k, bend=float(t), direction=float(d), fjm_order=order))
    return np.array(th), np.array(g), cycles


def by_cycle(schedule, ci):
    return [c for c in schedule if c.cycle == ci]


def c_shape():
    """A C-shape: 2 straight, 8 x 10 deg left (2D directions 0), 2 straight; 1-2-4-4-1."""
    k = np.array([0, 0] + [10 * DEG] * 8 + [0, 0])
    part = (2, 4, 4, 2)
    th, g = kin.signed_to_bends(k)
    cycles = []
    j = 0
    for n in part:
        cycles.append(Cycle(n, float(th[j]), float(g[j])))
        j += n
    return th, g, cycles


# --------------------------------------------------------------------------- eq. (1) lengths
def test_rolling_cap_frames_are_consistent():
    """The FK used by the independent check is itself the rolling-cap geometry: the cap
    centres of neighbouring segments are 2r apart along the bisector."""
    th = np.array([0.0, 12 * DEG, 15 * DEG, 7 * DEG])
    g = np.array([0.0, 0.3, 2.0, 4.0])
    fk = kin.forward_kinematics(SPEC, th, g)
    r = SPEC.cap_radius
    for j in range(1, len(th)):
        e3p, e3d = fk.frames[j][:, 2], fk.frames[j + 1][:, 2]
        c1 = fk.poles[j - 1, 1] - r * e3p
        c2 = fk.poles[j, 0] + r * e3d
        bis = (e3p + e3d) / np.linalg.norm(e3p + e3d)
        assert np.linalg.norm(c2 - c1) == pytest.approx(2 * r, abs=1e-12)
        assert np.allclose((c2 - c1) / (2 * r), bis, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_tendon_and_fjm_lengths_match_3d_outlets(data):
    parts = data.draw(st.lists(st.integers(1, 3), min_size=1, max_size=4), label="partition")
    bvecs = []
    for _ in parts:
        t = data.draw(st.floats(0.0, 15 * DEG))
        gam = data.draw(st.floats(0.0, 2 * math.pi, exclude_max=True))
        bvecs.append((t * math.cos(gam), t * math.sin(gam)))
    th, g, cycles = cycles_for(bvecs, parts)
    sched = compile_schedule(SPEC, th, g, cycles)
    tg, _ = outlet_gaps(SPEC, th, g, SPEC.tendon_polar, SPEC.tendon_azimuths)
    fg, _ = outlet_gaps(SPEC, th, g, SPEC.fjm_polar, SPEC.fjm_azimuths)
    t0, _ = outlet_gaps(SPEC, [0.0], [0.0], SPEC.tendon_polar, SPEC.tendon_azimuths)
    f0, _ = outlet_gaps(SPEC, [0.0], [0.0], SPEC.fjm_polar, SPEC.fjm_azimuths)
    N, L = SPEC.segment_count, units.m_to_mm(SPEC.segment_length)
    slack = units.m_to_mm(S.TENDON_SLACK)
    m = 0
    for ci, c in enumerate(cycles):
        cmds = by_cycle(sched, ci)
        moves = [x for x in cmds if isinstance(x, hwc.Move)]
        steer = moves[1].axes
        m += c.segments
        pull = -units.m_to_mm((tg[:m] - t0[0]).sum(axis=0))
        head = -units.m_to_mm((tg[m - c.segments:m] - t0[0]).sum(axis=0))
        for t in range(4):
            want = pull[t] - (slack if head[t] <= 1e-9 else 0.0)
            assert steer[f"tendon{t + 1}"] == pytest.approx(want, abs=1e-9)
        depth = N * L + units.m_to_mm((fg[:m] - f0[0]).sum(axis=0))
        first = c.fjm_order[0]
        assert steer[f"fjm{first}"] == pytest.approx(depth[first - 1], abs=1e-9)
        ext = {x.fjm: x.length_mm for x in cmds if isinstance(x, hwc.FjmExtend)}
        assert sorted(ext) == sorted(c.fjm_order[1:])
        for f, v in ext.items():
            assert v == pytest.approx(depth[f - 1], abs=1e-9)


def test_planar_inner_tendon_pull_is_the_printed_special_case():
    """One joint at 15 deg towards tendon 1 (2D left): tendon 1 shortens by
    2r(cos(alpha - theta/2) - cos alpha) (eq. 2's l_tr derived from eq. 1)."""
    th, g, cycles = cycles_for([(15 * DEG, 0.0)], [1])
    sched = compile_schedule(SPEC, th, g, cycles)
    steer = [x for x in by_cycle(sched, 0) if isinstance(x, hwc.Move)][1].axes
    r, a = units.m_to_mm(SPEC.cap_radius), SPEC.tendon_polar
    assert steer["tendon1"] == pytest.approx(2 * r * (math.cos(a - 7.5 * DEG) - math.cos(a)),
                                             abs=1e-12)
    # the outer tendon pays out 2r(cos alpha - cos(alpha + theta/2)) plus the slack
    want = -2 * r * (math.cos(a) - math.cos(a + 7.5 * DEG)) - units.m_to_mm(S.TENDON_SLACK)
    assert steer["tendon3"] == pytest.approx(want, abs=1e-12)


# --------------------------------------------------------------------------- order and rails
def test_cycle_command_order():
    th, g, cycles = c_shape()
    sched = compile_schedule(SPEC, th, g, cycles)
    for ci, c in enumerate(cycles):
        ops = [type(x).__name__ for x in by_cycle(sched, ci)]
        # release, advance, steer, take up the slack, jam; then the other FJMs
        assert ops == (["Release", "Move", "Move", "Move", "Jam"]
                       + ["Release", "FjmExtend", "Jam"] * (SPEC.fjm_count - 1))
        cmds = by_cycle(sched, ci)
        assert cmds[0].fjm == c.fjm_order[0] and cmds[4].fjm == c.fjm_order[0]
        assert [x.fjm for x in cmds[5::3]] == list(c.fjm_order[1:])


def test_jammed_fjms_retract_with_the_base_and_stay_put_in_the_world():
    th, g, cycles = c_shape()
    sched = compile_schedule(SPEC, th, g, cycles)
    L = units.m_to_mm(SPEC.segment_length)
    states = check_interlocks(sched, SPEC)
    table = S.board_table(SPEC)
    prev = hwc.MachineState()
    for cmd, stt in zip(sched, states, strict=True):
        if isinstance(cmd, hwc.Move) and "base" in cmd.axes:
            a, b = prev.positions_mm(table), stt.positions_mm(table)
            db = b["base"] - a["base"]
            assert db == pytest.approx(cmd.cycle is not None and
                                       cycles[cmd.cycle].segments * L, abs=1e-2)
            for k in range(1, 5):
                if prev.jammed[k]:
                    assert (b[f"fjm{k}"] - a[f"fjm{k}"]) + db == pytest.approx(0.0, abs=1e-2)
                else:
                    assert b[f"fjm{k}"] == pytest.approx(a[f"fjm{k}"], abs=1e-9)
        prev = stt
    assert all(states[-1].jammed.values())


def test_tendon_only_mode_schedules_no_fjm_commands():
    th, g, cycles = c_shape()
    sched = compile_schedule(SPEC, th, g, cycles, mode="tdcr")
    assert not any(isinstance(c, (hwc.Jam, hwc.Release, hwc.FjmExtend)) for c in sched)
    for c in sched:
        if isinstance(c, hwc.Move):
            assert not any(a.startswith("fjm") for a in c.axes)
    assert sum(isinstance(c, hwc.Move) for c in sched) == 2 * len(cycles)


def test_duration_counts_jam_switches_and_moves():
    th, g, cycles = c_shape()
    sched = compile_schedule(SPEC, th, g, cycles)
    sw = SPEC.jam_switch_time
    switches = sum(isinstance(c, (hwc.Jam, hwc.Release)) for c in sched)
    assert switches == 4 + 8 * len(cycles)          # start-up jams + 8 per cycle
    moves = sum(c.duration_s for c in sched if isinstance(c, hwc.Move))
    moves += sum(c.duration_s for c in sched if isinstance(c, hwc.FjmExtend))
    assert S.schedule_duration(sched, SPEC) == pytest.approx(switches * sw + moves, rel=1e-12)
    # one slot per cycle: 12 cycles, 8 switches each -> longer
    th1, g1 = th, g
    one = [Cycle(1, float(th1[j]), float(g1[j])) for j in range(len(th1))]
    slow = S.schedule_duration(compile_schedule(SPEC, th1, g1, one), SPEC)
    assert S.schedule_duration(sched, SPEC) < slow


def test_cycle_with_unequal_bends_is_rejected():
    th = np.array([0.0, 10 * DEG])
    g = np.zeros(2)
    with pytest.raises(ValueError, match="shared"):
        compile_schedule(SPEC, th, g, [Cycle(2, 5 * DEG, 0.0)])


# --------------------------------------------------------------------------- interlocks
def good_schedule():
    th, g, cycles = c_shape()
    return compile_schedule(SPEC, th, g, cycles)


def test_good_schedule_passes():
    states = check_interlocks(good_schedule(), SPEC)
    assert len(states) == len(good_schedule())


def test_moving_a_jammed_fjm_is_caught():
    sched = good_schedule()
    i = next(i for i, c in enumerate(sched) if isinstance(c, hwc.Jam) and c.fjm == 2)
    bad = sched[: i + 1] + [hwc.FjmExtend(2, 170.0)] + sched[i + 1:]
    with pytest.raises(InterlockError) as e:
        check_interlocks(bad, SPEC)
    assert e.value.diagnostics["reason"] == "jammed"
    assert e.value.diagnostics["index"] == i + 1


def test_advancing_without_retracting_the_jammed_fjms_is_caught():
    sched = good_schedule()
    i = next(i for i, c in enumerate(sched) if isinstance(c, hwc.Move) and "base" in c.axes)
    bad = list(sched)
    bad[i] = hwc.Move({"base": sched[i].axes["base"]}, sched[i].duration_s, cycle=0)
    with pytest.raises(InterlockError) as e:
        check_interlocks(bad, SPEC)
    assert e.value.diagnostics["reason"] == "jammed"


def test_bend_beyond_15_deg_is_caught():
    th, g, cycles = cycles_for([(20 * DEG, 0.0)], [1])
    with pytest.raises(InterlockError) as e:
        compile_schedule(SPEC, th, g, cycles)
    assert e.value.diagnostics["reason"] == "bend"


def test_over_pulled_tendon_is_caught():
    """2.0 mm of pull over the two joints cycle 0 frees: 1.0 mm per joint, more than any
    bend can shorten a tendon (0.787 mm at 15 deg, eq. 1)."""
    sched = good_schedule()
    i = next(i for i, c in enumerate(sched)
             if isinstance(c, hwc.Move) and "tendon1" in c.axes)
    assert sched[i].cycle == 0 and [c.segments for c in c_shape()[2]][0] == 2
    ax = dict(sched[i].axes)
    ax["tendon1"] = 2.0
    bad = sched[:i] + [hwc.Move(ax, 2.0, cycle=0)] + sched[i + 1:]
    with pytest.raises(InterlockError) as e:
        check_interlocks(bad, SPEC)
    assert e.value.diagnostics["reason"] == "bend"


def test_fjm_travel_beyond_its_range_is_caught():
    sched = good_schedule()
    i = next(i for i, c in enumerate(sched) if isinstance(c, hwc.FjmExtend) and c.cycle == 0)
    bad = list(sched)
    bad[i] = dataclasses.replace(sched[i], length_mm=5000.0, duration_s=1000.0)
    with pytest.raises(InterlockError) as e:
        check_interlocks(bad, SPEC)
    assert e.value.diagnostics["reason"] == "range"


@pytest.mark.parametrize("deg", [0.5, 5.0, 10.0, 14.0, 15.0])
def test_implied_head_bend_inverts_eq1_towards_a_tendon(deg):
    """Bending towards a tendon its shortening is monotone up to 2 alpha: exact inverse."""
    th = np.full(3, deg * DEG)
    g = np.full(3, 0.5 * math.pi)          # towards tendon 2
    dl = S.channel_deltas(SPEC, th, g, "tendon")
    got = S.implied_head_bend(-dl.sum(axis=0), SPEC, joints=3)
    # the shortening is flat at 2 alpha = 15 deg (zero derivative), so the 1e-9 rounding
    # slack of the inverse becomes ~1e-5 rad there
    assert got == pytest.approx(deg * DEG, abs=1e-7 if deg < 14.5 else 5e-5)


def test_implied_head_bend_of_a_diagonal_bend_is_at_most_the_bend():
    """Towards 40 deg two tendons are pulled; a tendon 50 deg off the bend shortens most at
    ~9.7 deg (eq. 1), so pulls of a 14 deg bend are already taut at a smaller bend: the
    implied (smallest) bend is <= the commanded one, and pulls that no bend can reach
    are reported as impossible."""
    th = np.full(2, 14 * DEG)
    g = np.full(2, 40 * DEG)
    pulls = -S.channel_deltas(SPEC, th, g, "tendon").sum(axis=0)
    got = S.implied_head_bend(pulls, SPEC, joints=2)
    assert 0 < got <= 14 * DEG + 1e-12
    assert S.implied_head_bend(pulls * 3, SPEC, joints=2) == math.inf


# --------------------------------------------------------------------------- board-side bend
def _send(d, cid, cmd):
    """One COMMAND over the pty, bypassing every host-side check: 'ack' or the NAK reason."""
    from hw import protocol as P
    pkt = d.request(P.COMMAND, P.encode_command_body(cid, 0, cmd, d.table))
    if pkt.type == P.ACK:
        return "ack"
    assert pkt.type == P.NAK, pkt.type
    return P.decode_nak(pkt.body)[1]


def test_regression_board_table_steer_joints_12_board_accepted_2mm_pull_on_one_head_joint():
    """Bug: board_table set steer_joints = 12, so the board divided the absolute pull by 12
    and accepted 2.0 mm on tendon 1 after a one-segment advance (0.167 mm per joint, a
    ~3 deg bend), although one free head joint can take at most 0.7865 mm (15 deg).  The
    emulated board (real pty, host check bypassed) now refuses it with NAK 'bend', and
    accepts the compiled steering move; the host check refuses it through the same code."""
    from hw.driver import Driver
    from hw.emulator import Emulator

    th, g, cycles = cycles_for([(10 * DEG, 0.0), (10 * DEG, 0.0)], [1, 1])
    sched = compile_schedule(SPEC, th, g, cycles)
    i = next(i for i, c in enumerate(sched)
             if isinstance(c, hwc.Move) and "tendon1" in c.axes)
    steer = sched[i]
    assert steer.cycle == 0 and steer.axes["tendon1"] < 0.79
    bad = hwc.Move({**steer.axes, "tendon1": 2.0}, 1.0, cycle=0)
    with pytest.raises(InterlockError) as e:
        check_interlocks(sched[:i] + [bad] + sched[i + 1:], SPEC)
    assert e.value.diagnostics["reason"] == "bend" and e.value.diagnostics["index"] == i
    table = S.board_table(SPEC)
    assert table.steer_joints == 12 and table["tendon1"].max_mm > 2.0   # travel allows it
    with Emulator(time_scale=0.01, table=table) as emu:
        d = Driver(emu.path)
        d.open()
        try:
            d.begin_run(11, 1)
            for cid, cmd in enumerate(sched[:i], start=1):
                assert _send(d, cid, cmd) == "ack", (cid, cmd)
            assert _send(d, i + 1, bad) == "bend"
            assert _send(d, i + 1, steer) == "ack"
            # two segments' pull on the next one-segment cycle is refused too
            j = next(j for j, c in enumerate(sched) if j > i and isinstance(c, hwc.Move)
                     and "tendon1" in c.axes and c.cycle == 1)
            for cid in range(i + 2, j + 1):
                r = _send(d, cid, sched[cid - 1])
                while r == "busy":
                    r = _send(d, cid, sched[cid - 1])
                assert r == "ack", (cid, r)
            twice = hwc.Move({**sched[j].axes, "tendon1": sched[j].axes["tendon1"] + 0.787},
                             1.0, cycle=1)
            r = _send(d, j + 1, twice)
            while r == "busy":
                r = _send(d, j + 1, twice)
            assert r == "bend"
        finally:
            d.close()


@settings(max_examples=30, deadline=None, derandomize=True)
@given(st.lists(st.tuples(st.integers(1, 3), st.floats(0.0, 360.0)), min_size=2, max_size=4))
def test_s_curves_at_exactly_15_deg_pass_the_board_bend_check(parts):
    """Every cycle at the 15 deg limit in an arbitrary direction (S-curves: previously
    slack tendons are pulled next cycle): the board's per-cycle check accepts them."""
    bvecs = [(15 * DEG * math.cos(math.radians(d)), 15 * DEG * math.sin(math.radians(d)))
             for _, d in parts]
    th, g, cycles = cycles_for(bvecs, [k for k, _ in parts])
    sched = compile_schedule(SPEC, th, g, cycles)      # runs check_interlocks
    assert sum(isinstance(c, hwc.Jam) for c in sched) == 4 + 4 * len(parts)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(st.lists(st.floats(-0.5, 0.5), min_size=4, max_size=4), st.integers(1, 3))
def test_board_bend_inverse_matches_the_planners_independent_inverse(p, joints):
    """hw.commands.implied_bend_deg (closed-form min-norm bend vector) against
    planner.schedule.implied_head_bend (arc-intersection scan + bisection): same bend,
    including past eq. 1's off-axis peak; both inf for contradictory pulls."""
    table = S.board_table(SPEC)
    pulls_mm = {f"tendon{k + 1}": joints * v for k, v in enumerate(p)}
    # both ignore pulls within 1e-9 mm of zero (the planner's 1e-12 m threshold)
    a = hwc.implied_bend_deg(pulls_mm, table, tol_mm=1e-9, joints=joints)
    b = S.implied_head_bend([units.mm_to_m(joints * v) for v in p], SPEC, joints)
    if math.isinf(a) or math.isinf(b):
        # the scan's 1e-9 ratio slack can accept pulls a hair beyond the exact boundary
        near = hwc.implied_bend_deg({k: v - 1e-6 * joints for k, v in pulls_mm.items()},
                                    table, tol_mm=1e-9, joints=joints)
        assert math.isinf(a) == math.isinf(b) or math.isfinite(near), (p, a, b)
        return
    assert a == pytest.approx(units.rad_to_deg(b), abs=2e-3), (p, a, b)
