"""MuJoCo twin (planner/twin.py): model geometry, statics, numerical hygiene.

Real MuJoCo throughout (no mocks).  Replays are kept short (a few cycles, coarse
settings) so the file runs in well under a minute.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")

from planner import twin  # noqa: E402
from planner.errors import BadInputError  # noqa: E402
from planner.kinematics import planar_forward_kinematics  # noqa: E402
from planner.problem import load_problem, problem_from_dict  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def c_gentle():
    return load_problem(ROOT / "problems" / "c_gentle.toml")


@pytest.fixture(scope="module")
def s_sharp():
    return load_problem(ROOT / "problems" / "s_sharp.toml")


def _straight_problem(ring_s_mm=13.5, segments=2):
    """A 20 mm straight tube along +y with one 3 mm ring, for the statics test."""
    data = {
        "format": "jsnake-problem/1", "name": "straight_ring", "dim": 2,
        "bend_mode": "gentle", "margin_mm": 0.5, "robot": {"segment_count": segments},
        "entry": {"position_mm": [0.0, 0.0], "direction": [0.0, 1.0]},
        "channel": [{"name": "tube", "inner_diameter_mm": 20.0,
                     "pieces": [{"kind": "straight", "length_mm": 60.0}]}],
        "checkpoint": [{"name": "ring", "s_mm": ring_s_mm, "inner_diameter_mm": 20.0}],
        "goal": {"at_end": True, "tolerance_mm": 2.0},
    }
    return problem_from_dict(data, file="<test straight_ring>")


# ---------------------------------------------------------------------------- the extra
def test_missing_mujoco_is_bad_input_naming_the_extra(monkeypatch, c_gentle):
    monkeypatch.setitem(sys.modules, "mujoco", None)     # "import mujoco" now fails
    with pytest.raises(BadInputError, match=r"jammingsnake-planner\[twin\]"):
        twin.simulate(c_gentle, mode="tdcr")
    assert twin.available() is False


# ---------------------------------------------------------------------------- geometry
def test_rolling_joints_reproduce_the_kinematics_chain(c_gentle):
    """With every joint at its designed bend the MuJoCo chain's poles are the
    rolling-cap forward kinematics of planner.kinematics (an independent
    implementation): exact rolling, not a hinge at the pole."""
    import mujoco
    sim = twin.make_sim(c_gentle)
    N, L = sim.N, sim.L
    kappa = np.asarray(c_gentle.reference_bends(), float)
    assert len(kappa) == N and kappa[0] == 0.0      # joint 0 has no rolling gap in K's FK
    sim.d.qpos[sim.slide_q] = N * L                  # fully deployed
    for j in range(N):                               # body joint j sits at path joint N-1-j
        sim.d.qpos[sim.qa[j]] = sim.d.qpos[sim.qb[j]] = 0.5 * kappa[N - 1 - j]
    mujoco.mj_forward(sim.m, sim.d)
    prox, dist = sim.poles()
    fk = planar_forward_kinematics(c_gentle.robot, kappa, entry_xy=(0.0, 0.0),
                                   entry_heading=0.5 * math.pi)
    ours = np.vstack([prox[::-1, :2], dist[:1, :2]])
    assert np.max(np.abs(ours - fk.points[:, :2])) < 1e-9


def test_rings_narrow_the_pathway_with_a_funnel_and_no_end_face(c_gentle):
    """Every ring is a narrowing of its tube's wall chords: at the ring's inner radius
    over its thickness, opening at ``ring_funnel_angle`` to the widened pathway wall of
    the paper rig (no end face the head could meet head-on, as the quasi-static ring,
    a lateral-only sample); plain wall boxes only outside the funnel."""
    import mujoco
    sim = twin.make_sim(c_gentle)
    m, st = sim.m, sim.st
    extra = sim.mech.paper_rig_clearance
    assert extra > 0.0                                # a [paper] problem: rig widened
    for ri, cp in enumerate(c_gentle.checkpoints):
        ids = np.nonzero(sim.geom_ring == ri)[0]
        ax = np.asarray(cp.axis, float)
        h = 0.5 * cp.thickness
        reach = extra / math.tan(st.ring_funnel_angle)
        lat, along = [], []
        for g in ids:
            face = sim.d.geom_xpos[g] - m.geom_size[g][1] * sim.d.geom_xmat[g].reshape(3, 3)[:, 1]
            rel = face - cp.position
            al = float(rel @ ax)
            along.append(al)
            lat.append(float(np.linalg.norm(rel - al * ax)))
        lat, along = np.array(lat), np.array(along)
        inside = np.abs(along) <= h
        assert inside.sum() >= 2, cp.name                 # both sides inside the thickness
        assert np.allclose(lat[inside], cp.inner_radius, atol=5e-5), cp.name
        assert lat.min() >= cp.inner_radius - 5e-5
        # (on the arc the outer wall is longer than the centreline by (R + y) / R <= 1.4)
        assert np.abs(along).max() <= 1.4 * (h + reach) + st.wall_spacing
        # the funnel opens back to the pathway wall (lateral offsets from the ring axis
        # line: the middle ring sits on the arc, so allow the arc's sagitta)
        assert lat.max() == pytest.approx(cp.inner_radius + extra, abs=3e-3), cp.name
        assert lat.max() > cp.inner_radius + 0.5 * extra, cp.name   # it does open
        for g in range(m.ngeom):
            name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
            if name.startswith("w"):
                rel = sim.d.geom_xpos[g] - cp.position
                assert not (abs(rel @ ax) < h + 0.5 * reach
                            and np.linalg.norm(rel - (rel @ ax) * ax) < 0.03), (cp.name, name)


# ---------------------------------------------------------------------------- statics
def test_ring_force_balances_the_jammed_joint_spring():
    """Virtual work at a static state: the spring torque of the jammed head joint equals
    the generalised force of the measured contact forces (normal and friction) on the
    head, with the lever from the rolling-cap geometry (analytic).  Checks the force
    extraction (sign, magnitude, frame) and the spring set-up (2K per hinge)."""
    import mujoco
    prob = _straight_problem()
    # a head with small (1.5 mm) front corners, so that its side at 13.5 mm reaches the
    # ring at 14 deg (the default 4.5 mm corners start at 10.5 mm): this test checks the
    # force extraction and the springs, not the nose shape
    sim = twin.make_sim(prob, settings=twin.TwinSettings(nose_corner=0.2))
    for f in sim.fjms:
        f.inserted = False
    sim.update_springs()
    sim.advance(1)                                   # head deployed, straight
    q_rest = math.radians(14.0)                      # below the 15 deg cap-contact limit
    f = sim.fjms[0]
    f.inserted, f.jammed, f.ext = True, True, 0.0
    f.rail_v, f.rail_q = np.array([0.0, 1.0, 2.0]), np.array([0.0, q_rest, 0.0])
    sim.update_springs()
    sim.settle(0.6)
    d, m = sim.d, sim.m
    q = float(sim.joint_angles()[0])
    kb, kj = sim.mech.k_body, sim.mech.k_jammed
    r = prob.robot.cap_radius
    head = int(sim.body_seg[0])
    parent = d.xmat[int(sim.body_seg[1])].reshape(3, 3)
    phi0 = math.atan2(parent[1, 0], parent[0, 0])    # heading of the segment behind

    def perp(x):
        return np.array([-math.sin(x), math.cos(x)])

    P = d.xpos[head][:2]                             # head's proximal pole
    gen = 0.0
    ring_force = 0.0
    buf = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        b1, b2 = m.geom_bodyid[c.geom[0]], m.geom_bodyid[c.geom[1]]
        if head not in (b1, b2):
            continue
        mujoco.mj_contactForce(m, d, i, buf)        # (normal, tangent1, tangent2) in frame
        f_world = np.asarray(c.frame).reshape(3, 3).T @ buf[:3]   # on geom2, from geom1
        f_on_head = (f_world if b2 == head else -f_world)[:2]
        # rolling caps: P(q) = C1 + 2r e(phi0 + q/2) - r e(phi0 + q); a head point p:
        # dp/dq = r perp(phi0 + q/2) - r perp(phi0 + q) + J (p - P)
        p = np.asarray(c.pos)[:2]
        dp = r * perp(phi0 + 0.5 * q) - r * perp(phi0 + q) + np.array([-(p - P)[1],
                                                                       (p - P)[0]])
        gen += float(f_on_head @ dp)
        if sim.geom_ring[c.geom[0]] >= 0 or sim.geom_ring[c.geom[1]] >= 0:
            ring_force += buf[0]
    assert ring_force > 0.01                         # the head really presses on the ring
    spring = kj * (q_rest - q) - kb * q             # jammed FJM + the body (rest straight)
    assert spring > 0.0
    assert gen == pytest.approx(-spring, rel=0.02)


# ---------------------------------------------------------------------------- filtering
def test_moving_average_filter_is_centred_and_keeps_the_mean():
    recs = []
    for k in range(101):
        F = np.zeros((1, 2))
        F[0, 0] = 1.0 if k == 50 else 0.0
        F[0, 1] = 0.3
        recs.append(twin.TwinRecord(0.001 * k, "x", 1, 1.0, F, None, None, None, None,
                                    0.0, 0.0, 0.0))
    out = twin.filter_records(recs, window=0.005)     # 5 samples
    assert out[:, 0, 0].max() == pytest.approx(0.2)
    assert list(np.nonzero(out[:, 0, 0] > 1e-12)[0]) == [48, 49, 50, 51, 52]   # centred
    assert out[:, 0, 0].sum() == pytest.approx(1.0)
    assert np.allclose(out[:, 0, 1], 0.3)


# ---------------------------------------------------------------------------- hygiene
def test_instability_warning_fails_the_replay(c_gentle):
    """A 20 ms step with explicit springs (no backward-Euler damping) blows up in cycle
    1: MuJoCo's warning counters (autoreset disabled, so the bad state is not hidden by
    a reset) fail the replay, with no forces."""
    st = twin.TwinSettings(timestep=0.02, sample_every=1, implicit_springs=False)
    cyc = twin.default_cycles(c_gentle.reference_bends())[:2]
    res = twin.simulate(c_gentle, mode="fjm", cycles=cyc, settings=st)
    assert res.status == "unstable"
    assert res.forces == {}
    assert any(k.startswith("mjWARN_") for k in res.diagnostics.get("warnings", {}))


@pytest.fixture(scope="module")
def short_replays(c_gentle):
    """C-Gentle, FJM ES1, the first 8 cycles (the tip is past the middle ring)."""
    cyc = twin.default_cycles(c_gentle.reference_bends())[:8]
    return (twin.simulate(c_gentle, mode="fjm", cycles=cyc),)


def test_forces_hold_when_the_time_step_is_halved(short_replays, c_gentle):
    """C-Gentle FJM ES1, 8 cycles (the head passes the middle ring) at dt and dt / 2."""
    full = short_replays[0]
    cyc = twin.default_cycles(c_gentle.reference_bends())[:8]
    half = twin.simulate(c_gentle, mode="fjm", cycles=cyc, settings=twin.TwinSettings().halved())
    assert full.status == half.status == "ok"
    assert np.max(np.abs(np.subtract(full.diagnostics["final_bends_deg"],
                                     half.diagnostics["final_bends_deg"]))) < 0.2
    a, b = full.forces_mn(), half.forces_mn()
    touched = 0
    for cp, row in a.items():
        assert [v is None for v in row.values()] == [v is None for v in b[cp].values()]
        # per checkpoint, the peak over the phases: a state whose tip stops within a
        # fraction of a millimetre of a ring may fall on either side of a phase boundary
        va = max((v for v in row.values() if v is not None), default=0.0)
        vb = max((v for v in b[cp].values() if v is not None), default=0.0)
        touched += va > 0
        assert abs(va - vb) <= max(10.0, 0.3 * max(va, vb)), (cp, va, vb)
    assert touched >= 1


def test_force_table_has_the_paper_shape(short_replays, c_gentle):
    res = short_replays[0]
    js = res.to_json()
    assert js["mode"] == "fjm" and js["strategy"] == "ES1" and js["engine"] == "mujoco"
    tab = js["forces_mN"]
    assert list(tab) == [cp.name for cp in c_gentle.checkpoints]
    for row in tab.values():
        assert list(row) == ["phase1", "phase2", "phase3"]
        assert all(v is None or v >= 0 for v in row.values())
    # 8 slots deployed: the tip never reached the top ring -> no segment passed it
    assert all(v is None for v in tab["top"].values())
    assert tab["bottom"]["phase1"] is not None      # the head passes it in the first cycle
    assert res.diagnostics["max_penetration_mm"] < 1.0


def test_head_nose_does_not_catch_on_the_ring_edge_regression(short_replays):
    """Bug: a sharp-edged (cylinder) head nose and straight tangent ring boxes let the
    head catch the middle ring's end face in cycle 6 of C-Gentle: 2.65 mm penetration,
    109 N on the ring, the base stalled at 6.36 slots.  Rounded nose + ring boxes on
    the wall chords / rounded ring lips: the head slides past (8 cycles replayed).  (It
    may still press a protruding ring lip briefly -- 2.4 N for 40 ms in cycle 7 with the
    calibrated 1 mm rig clearance -- but never locks.)  Again with M2's refit (8.5 mm rig
    clearance, the rings protrude 8.5 mm): the flat front's 1.5 mm corners caught the
    middle ring's lip in cycle 7 (ring1r on the nose, 2.7 N; base 6.47 of 7 slots,
    "stalled"); now 4.5 mm corners and round 10 mm lips."""
    res = short_replays[0]
    assert res.status == "ok"
    assert res.diagnostics["max_penetration_mm"] < 1.0
    assert res.metrics["peak_ring_force_n"] < 5.0


def test_sharp_steer_balances_the_eq1_tendon_arm_regression(s_sharp):
    """Bug: with spatial tendons and a soft rolling constraint the head stalled at
    12.25 deg of a 14.25 deg target whatever the tension: near q = 2 alpha (15 deg) the
    tendon's moment arm vanishes and the tension closed the outlet gap through the
    constraint's softness.  Now the eq. (1) arm is applied as a torque on both hinges:
    the head's bend is the analytic equilibrium of the length-controlled tendon
    (T = k_tendon sp(sum c (l(q) - l(0)) + pull)) and every deployed joint balances
    K_i (Q_i - q_i) + c T r sin(alpha - q_i / 2) = 0 (no wall touches them in cycle 3)."""
    # the plain eq. (1) length (no servo on the head angle: that is checked below)
    sim = twin.make_sim(s_sharp, settings=twin.TwinSettings(steer_servo=False))
    cyc = twin.default_cycles(s_sharp.reference_bends())
    twin.run_cycles(sim, cyc[:2], "fjm")
    sim.release(0)
    sim.advance(1, rails=[1, 2, 3])
    sim.steer(cyc[2].bend, 1)
    assert sim.T > 0.0
    _forces, wall = sim.contact_forces()
    assert wall < 1e-3
    q = sim.joint_angles()
    spec, m = s_sharp.robot, sim.m
    # analytic: the head alone, the other joints as measured
    c = sim._coupling()
    r, alpha, kt = spec.cap_radius, spec.tendon_polar, sim.mech.k_tendon

    def passage(x):
        return 2 * r * (1 - np.cos(alpha - np.asarray(x) / 2))

    others = float(np.sum((c * (passage(q) - passage(0.0)))[1:]))
    rest0 = 2.0 * m.qpos_spring[sim.qa[0]]

    def residual(x):
        tension = kt * max(others + c[0] * (passage(x) - passage(0.0)) + sim.tendon_pull, 0.0)
        return sim.K[0] * (rest0 - x) + c[0] * tension * r * math.sin(alpha - 0.5 * x)

    lo, hi = 0.0, 2 * alpha
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if residual(mid) > 0 else (lo, mid)
    assert math.degrees(q[0]) == pytest.approx(math.degrees(lo), abs=0.05)
    assert q[0] > math.radians(5.0)                  # the head did bend
    rest = 2.0 * m.qpos_spring[sim.qa]               # Q_j (rest of the combined springs)
    for j in np.nonzero(sim.deployed_mask())[0]:
        spring = sim.K[j] * (rest[j] - q[j])
        tendon = c[j] * sim.T * spec.cap_radius * math.sin(spec.tendon_polar - 0.5 * q[j])
        assert spring + tendon == pytest.approx(0.0, abs=0.02 * abs(tendon) + 1e-7), j


# ---------------------------------------------------------------------------- emulator hook
def test_emulator_sensor_model_follows_the_compiled_schedule(short_replays, c_gentle):
    """The hook replays the twin once and maps board states (base, vacuum, FJM depths)
    onto it: stepping a board state through the real compiled schedule gives readings
    for every ring that rise and fall with the recorded ring forces."""
    from hw.commands import MachineState, apply_command
    from planner.schedule import board_table, compile_schedule
    res = short_replays[0]
    ref = np.asarray(c_gentle.reference_bends(), float)[:8]
    bends, dirs = np.abs(ref), np.where(ref >= 0, 0.0, math.pi)
    cycles = twin.default_cycles(ref)
    sched = compile_schedule(c_gentle.robot, bends, dirs, cycles)
    model = twin.emulator_sensor_model(c_gentle, result=res)
    table = board_table(c_gentle.robot)
    state = MachineState()
    readings = []
    for cmd in sched:
        state = apply_command(state, cmd, table)
        board = {"positions_mm": state.positions_mm(table), "jammed": dict(state.jammed)}
        r = model(board, 0.0)
        assert set(r) == {cp.name for cp in c_gentle.checkpoints}
        assert all(v >= 0.0 for v in r.values())
        readings.append((board["positions_mm"]["base"], r))
    # the base reaches 8 slots and the readings followed it there
    assert readings[-1][0] == pytest.approx(8 * 15.0, abs=0.01)
    assert model._last > 0.9 * len(res.records) - 200
    assert max(r["top"] for _, r in readings) == 0.0            # never reached


# ---------------------------------------------------------------------------- M2 model
def test_tendon_only_fjms_ride_vented_as_in_the_mechanics_model(c_gentle):
    """Tendon-only (Sec. V-B, docs/mechanics.md): the four FJMs stay vented and ride
    along, so every deployed joint has k_body + 4 k_jammed / ratio towards straight
    (before: the twin dropped them, k_body alone, 60x softer); the motor keeps holding
    the tendon while the base advances, and FJM friction is one value for all FJMs."""
    sim = twin.make_sim(c_gentle)
    cyc = twin.default_cycles(c_gentle.reference_bends())[:3]
    twin.run_cycles(sim, cyc, "tdcr")
    mech = sim.mech
    dep = sim.deployed_mask()
    assert dep.sum() == 3
    assert np.allclose(sim.K[dep], mech.k_body + 4 * mech.k_released)
    assert not any(f.jammed for f in sim.fjms) and all(f.inserted for f in sim.fjms)
    assert sim.steer_on and sim.T > 0.0          # the 10 deg head of cycle 3 is held
    pull = sim.tendon_pull
    sim.advance(1)                                # the base advances: length kept
    assert sim.steer_on and sim.tendon_pull == pull and sim.T > 0.0
    from planner.mechanics.ftl import fjm_friction_mean
    b = np.radians([5.0, 12.0, 15.0])
    assert np.allclose(twin.fjm_friction_force(c_gentle.robot, mech, b),
                       fjm_friction_mean(c_gentle.robot, mech, b), rtol=1e-12)


def test_full_c_gentle_replay_passes_the_protruding_ring_lips_regression(c_gentle):
    """Bug (M2's refit, paper_rig_clearance 8.5 mm: the rings protrude 8.5 mm from the
    pathway walls): the body's front caught the middle ring's 3 mm lip in cycle 7 of
    every C-Gentle replay (tendon-only: base stalled 8 mm short, then the tension
    saturated at 50 N and the base ended 72 mm short in cycle 12).  Round 10 mm lips
    (the quasi-static ring is a lateral-only sample) and 4.5 mm head corners: the whole
    12-cycle replay passes."""
    res = twin.simulate(c_gentle, mode="tdcr")
    assert res.status == "ok", res.diagnostics
    assert res.forces_mn()["middle"]["phase2"] > 0.0     # it does press the middle ring


def test_s_sharp_tendon_only_replay_neither_stalls_nor_saturates_regression(s_sharp):
    """Bug (bench twin, session-1 M2 parameters, k_jammed 0.21): S-Sharp tendon-only
    stalled -- the explicit
    length-held tension T = k_tendon sp(x) rang between slack and its 50 N cap (the mode
    k_tendon r^2 / I is ~(1500 rad/s)^2 at a 1 ms step), the head met the 8.5 mm ring
    lips head-on, and the entry joint, locked with only 0.3 N m/rad, deployed bent
    1.6 deg (a 0.18 mm jump of the tendon stretch): penetration 10.7 mm, 84 N on the top
    ring, base shortfalls in cycles 8-12.  Now the tendon is a MuJoCo limit constraint of
    stiffness k_tendon, rings are funnels, the stub is stiff: the replay completes."""
    res = twin.simulate(s_sharp, mode="tdcr")
    assert res.status == "ok", res.diagnostics.get("error")
    assert not res.diagnostics["tendon_saturated"]
    assert res.diagnostics["max_tension_n"] < 10.0
    assert res.diagnostics["max_penetration_mm"] < 1.0
    assert res.metrics["peak_ring_force_n"] < 5.0
    assert res.forces_mn()["middle"]["phase2"] > 0.0      # it does press the middle ring


def test_fjm_steer_servo_reaches_the_command_under_the_tension_cap(c_gentle):
    """The quasi-static model's M3 drive (docs/mechanics.md "tendon drive"): in FJM mode
    the motor corrects the eq. (1) pull until the head reaches (1 - e) x the command,
    the tension capped at tendon_max_tension.  C-Gentle cycle 3 (10 deg, reachable):
    the twin's head ends within 0.2 deg of the command with the tension below the cap
    (the plain eq. (1) pull leaves it short: the jammed rails absorb part of it)."""
    cyc = twin.default_cycles(c_gentle.reference_bends())
    heads = {}
    for servo in (True, False):
        sim = twin.make_sim(c_gentle, settings=twin.TwinSettings(steer_servo=servo))
        twin.run_cycles(sim, cyc[:2], "fjm")
        sim.release(0)
        sim.advance(1, rails=[1, 2, 3])
        sim.steer(cyc[2].bend, 1)
        heads[servo] = float(sim.joint_angles()[0])
        e = float(sim.mech.steer_error)
        if servo:
            assert sim.T <= 1.01 * sim.mech.tendon_max_tension
    cmd = (1.0 - e) * cyc[2].bend
    assert math.degrees(abs(heads[True] - cmd)) < 0.2
    assert abs(heads[False] - cmd) > abs(heads[True] - cmd)


# ------------------------------------------------------------------- M3 terms mirrored
def test_rail_tip_holds_its_joint_only_beyond_the_channel_play_dead_band(c_gentle):
    """docs/mechanics.md "rail tip play" (M3): a jammed FJM whose tip lies inside joint
    0's distal segment (overlap 0.4 L) holds that joint only beyond the dead band
    ``(c/2)/(0.4 L) - (c/2)/L`` (c = fjm_channel_play), with stiffness 0.4 k_jammed
    (C1-smoothed over 1e-3 rad); a fully spanned joint keeps the plain spring."""
    sim = twin.make_sim(c_gentle)
    mech, L = sim.mech, sim.L
    f = sim.fjms[0]
    f.inserted, f.jammed, f.set, f.ext = True, True, 1.0, -0.6   # tip 0.6 slots back
    q0 = math.radians(3.0)
    f.rail_v, f.rail_q = np.array([-1.0, 0.0, 10.0]), np.array([0.0, q0, q0])
    sim.update_springs()
    half = 0.5 * mech.fjm_channel_play
    band = half / (0.4 * L) - half / L
    assert sim.Kt[0] == pytest.approx(0.4 * mech.k_jammed, rel=1e-12)
    assert sim.Dt[0] == pytest.approx(band, rel=1e-12)
    assert sim.Kt[1] == 0.0                          # joint 1: full overlap (w = 1)
    assert sim.K[1] - sim.K[2] == pytest.approx(0.0, abs=1e-12)
    # joint 0's linear spring has no k_jammed share (the body and the other FJMs only)
    assert sim.K[0] < sim.K[1] - 0.5 * mech.k_jammed
    Qt = float(sim.Qt[0])
    q = np.full(sim.N, Qt)
    q[0] = Qt + 0.5 * band                           # inside the band: free
    assert sim._rail_tip_torque(q)[0] == 0.0
    for dx in (0.01, -0.02):                         # beyond it: the spring, offset by band
        q[0] = Qt + math.copysign(band, dx) + dx
        expect = -sim.Kt[0] * (dx - math.copysign(0.5e-3, dx))
        assert sim._rail_tip_torque(q)[0] == pytest.approx(expect, rel=1e-9)


def test_fjm_string_friction_sums_to_its_axial_force_on_a_bent_body(c_gentle):
    """docs/mechanics.md "Friction of the FJMs" (M3): a sliding FJM is a string in its
    channel, an internal force pair: whatever the bends, the loads it puts on the body
    sum to its axial force at the entry, ``direction * sum_j m_j`` along the base axis
    (the base takes it).  The M2 loads (friction along each segment) do not on a bent
    body: cos of the headings (analytic)."""
    import mujoco
    res = {}
    for string in (True, False):
        sim = twin.make_sim(c_gentle, settings=twin.TwinSettings(fjm_string=string))
        sim.base_target = 5 * sim.L                   # joints 0..4 deployed
        bends = np.radians([12.0, -8.0, 10.0, 6.0, 9.0])
        sim.d.qpos[sim.qa[:5]] = 0.5 * bends
        sim.d.qpos[sim.qb[:5]] = 0.5 * bends
        mujoco.mj_forward(sim.m, sim.d)
        f = sim.fjms[1]
        f.ext = -0.5                                  # spans joint 0 by half a slot
        sim.sliders = [(1, -1.0)]                     # a jammed rail: the body advances
        sim.fric_scale = 1.0
        out = np.zeros(sim.m.nv)
        sim._friction_into(out)
        slide = sim.m.jnt_dofadr[mujoco.mj_name2id(sim.m, mujoco.mjtObj.mjOBJ_JOINT,
                                                   "slide")]
        span = np.clip(np.arange(sim.N) + 1.0 + f.ext, 0.0, 1.0) * sim.deployed_mask()
        q = sim.joint_angles()
        mag = span * twin.fjm_friction_force(c_gentle.robot, sim.mech, np.abs(q))
        res[string] = (float(out[slide]), -float(np.sum(mag)), mag, q)
    got, expect, mag, q = res[True]
    assert expect < -0.01
    assert got == pytest.approx(expect, rel=1e-9)
    got2, _e, mag, q = res[False]
    heading = np.cumsum(q[::-1])[::-1]                # heading of segment j vs the entry
    assert got2 == pytest.approx(-float(np.sum(mag * np.cos(heading))), rel=1e-9)
    assert abs(got2 - expect) > 1e-3 * abs(expect)
