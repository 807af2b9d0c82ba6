"""Problem files: loading, validation messages, schema, and the shipped problems' geometry."""

from __future__ import annotations

import copy
import hashlib
import json
import math
import re
import tomllib
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import geometry, kinematics
from planner.errors import BadInputError, ProblemFileError
from planner.problem import FORMAT, load_problem, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
PROBLEMS = sorted((ROOT / "problems").glob("*.toml"))
#: malformed files the loader rejects, marked "# expect: <message fragment>" (the
#: "# expect (jsnake plan ..." files are engineer S's valid-but-infeasible problems)
BAD = [p for p in sorted((ROOT / "problems" / "bad").glob("*.toml"))
       if re.search(r"^# expect: ", p.read_text(), re.M)]
SCHEMA = json.loads((ROOT / "planner" / "schema" / "problem.schema.json").read_text())
PAPER = ["c_gentle", "c_sharp", "s_gentle", "s_sharp"]


def _header(path: Path, key: str) -> list[str]:
    return [m.group(1) for m in re.finditer(rf"^# {key}: (.*)$", path.read_text(), re.M)]


def _base2d(**over):
    d = {"format": FORMAT, "name": "t", "dim": 2, "bend_mode": "gentle",
         "entry": {"position_mm": [0.0, 0.0], "direction": [0.0, 1.0]},
         "channel": [{"inner_diameter_mm": 20.0,
                      "pieces": [{"kind": "straight", "length_mm": 30.0}]}],
         "goal": {"at_end": True, "tolerance_mm": 2.0}}
    d.update(over)
    return d


# ----------------------------------------------------------------------------- shipped files
def test_shipped_problems_exist():
    names = {p.stem for p in PROBLEMS}
    assert set(PAPER) | {"spiral_sharp", "gastric_3d", "borescope_3d"} <= names


@pytest.mark.parametrize("path", PROBLEMS, ids=lambda p: p.stem)
def test_shipped_problem_loads_and_is_consistent(path):
    p = load_problem(path)
    assert p.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert p.name == path.stem
    s, pts, tan = p.centreline(ds=0.001)
    assert s[0] == 0.0 and s[-1] == pytest.approx(p.route_length)
    np.testing.assert_allclose(np.linalg.norm(tan, axis=1), 1.0, atol=1e-9)
    # arc length of the resampled polyline matches s (chords of a smooth route)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert seg.sum() == pytest.approx(p.route_length, rel=5e-4)   # polyline corners cut
    np.testing.assert_allclose(pts[0], p.entry.position, atol=1e-12)
    np.testing.assert_allclose(pts[-1], p.goal.position, atol=1e-9)
    assert abs(p.entry.direction @ p.entry.reference) < 1e-12
    if p.dim == 2:
        assert np.all(pts[:, 2] == 0.0)
    # the whole route is inside free space
    assert geometry.signed_distance(p, pts).min() > 0.0


@pytest.mark.parametrize("path", PROBLEMS, ids=lambda p: p.stem)
def test_shipped_problem_validates_against_schema(path):
    jsonschema.validate(tomllib.loads(path.read_text()), SCHEMA,
                        cls=jsonschema.Draft202012Validator)


def test_schema_is_valid_draft_2020_12_and_shipped_as_package_data():
    from planner.problem import schema

    jsonschema.Draft202012Validator.check_schema(SCHEMA)
    assert schema() == SCHEMA


def test_schema_knows_the_same_keys_as_the_loader():
    from planner import problem as P

    props = SCHEMA["properties"]
    assert set(props) == set(P._TOP_KEYS)
    assert set(props["entry"]["properties"]) == set(P._ENTRY_KEYS)
    assert set(props["goal"]["properties"]) == set(P._GOAL_KEYS)
    assert set(props["checkpoint"]["items"]["properties"]) == set(P._CHECKPOINT_KEYS)
    ch = props["channel"]["items"]
    assert set(ch["properties"]) == set(P._CHANNEL_KEYS)
    piece = ch["properties"]["pieces"]["items"]
    assert set(piece["properties"]) == set().union(*P._PIECE_KEYS.values())
    assert set(props["obstacle"]["items"]["properties"]) == set().union(*P._SOLID_KEYS.values())


@pytest.mark.parametrize("path", PAPER, ids=str)
def test_paper_channel_follows_the_designed_chain(path):
    """The designed bends keep the body inside the tube: the header promises >= 2.0 mm."""
    p = load_problem(ROOT / "problems" / f"{path}.toml")
    assert p.paper["scenario"].replace("-", "_").lower() == path
    bends = p.reference_bends()
    assert bends.shape == (12,)
    theta = p.bend_limit
    assert np.max(np.abs(bends)) == pytest.approx(theta)
    fk = kinematics.planar_forward_kinematics(p.robot, bends, entry_xy=p.entry.position[:2],
                                              entry_heading=math.pi / 2)
    clear = geometry.segment_clearance(p, fk.poles[:, 0], fk.poles[:, 1], p.robot.radius)
    assert clear.min() >= 0.0020
    assert clear.min() <= 0.0025 + 1e-9
    assert np.linalg.norm(fk.tip - p.goal.position) < 5e-5          # at most 0.03 mm off
    # arc radius = chord / (2 tan(theta/2)), chord = segment + rolling-cap gap (header)
    chord = p.robot.segment_length + kinematics.joint_gap(p.robot, theta)
    arcs = [q for q in p.primitives if q.kind == "arc"]
    for a in arcs:
        assert a.R == pytest.approx(chord / (2 * math.tan(theta / 2)), abs=1e-6)
    assert sum(a.phi for a in arcs) == pytest.approx(8 * theta)
    # checkpoints: bottom/middle/top, one segment from the ends and at the middle
    names = [c.name for c in p.checkpoints]
    assert names == ["bottom", "middle", "top"]
    s = [c.s for c in p.checkpoints]
    assert s[0] == pytest.approx(0.015)
    assert s[1] == pytest.approx(p.route_length / 2, abs=1e-5)
    assert s[2] == pytest.approx(p.route_length - 0.015, abs=1e-5)
    for c in p.checkpoints:
        assert c.inner_radius == pytest.approx(0.010)
        assert c.axis @ p.point_at(c.s)[1][0] == pytest.approx(1.0)
    # flush rings do not narrow the tube
    assert geometry.prepare(p).rings == ()


def test_spiral_bends_increase_to_the_maximum():
    p = load_problem(ROOT / "problems" / "spiral_sharp.toml")
    b = np.degrees(p.reference_bends())
    assert np.all(np.diff(b[1:]) > 0) and b[-1] == pytest.approx(15.0)
    fk = kinematics.planar_forward_kinematics(p.robot, p.reference_bends(),
                                              entry_heading=math.pi / 2)
    clear = geometry.segment_clearance(p, fk.poles[:, 0], fk.poles[:, 1], p.robot.radius)
    assert clear.min() > 0.0023
    assert np.linalg.norm(fk.tip - p.goal.position) < 1e-6


@pytest.mark.parametrize("name", ["gastric_3d", "borescope_3d"])
def test_application_problems_are_followable(name):
    """The route discretised into segments is a feasible naive plan (solvability evidence)."""
    p = load_problem(ROOT / "problems" / f"{name}.toml")
    assert p.dim == 3 and p.robot.segment_count > 12
    b = p.reference_bends()
    assert b.shape == (p.robot.segment_count, 2)
    theta = np.linalg.norm(b, axis=1)
    assert theta.max() < p.bend_limit
    fk = kinematics.forward_kinematics(p.robot, theta, np.arctan2(b[:, 1], b[:, 0]),
                                       entry_position=p.entry.position,
                                       entry_rotation=p.entry.rotation)
    clear = geometry.segment_clearance(p, fk.poles[:, 0], fk.poles[:, 1], p.robot.radius)
    assert clear.min() > p.margin
    assert np.linalg.norm(fk.tip - p.goal.position) < p.goal.tolerance
    assert p.goal.approach is not None


def test_docs_example_loads():
    text = (ROOT / "docs" / "problem-format.md").read_text()
    block = re.search(r"```toml\n(.*?)```", text, re.S).group(1)
    p = problem_from_dict(tomllib.loads(block), file="docs example")
    assert p.dim == 3 and len(p.chambers) == 1 and len(p.obstacles) == 1
    assert {q.kind for q in p.channels[0].pieces} == {"straight", "polyline", "arc", "helix"}
    jsonschema.validate(tomllib.loads(block), SCHEMA, cls=jsonschema.Draft202012Validator)


# ----------------------------------------------------------------------------- bad files
@pytest.mark.parametrize("path", BAD, ids=lambda p: p.stem)
def test_bad_problem_rejected_with_clear_message(path):
    expected = _header(path, "expect") + _header(path, "expect2")
    assert expected, f"{path.name} lacks an '# expect:' header"
    with pytest.raises(ProblemFileError) as ei:
        load_problem(path)
    msg = ei.value.message
    assert str(path) in msg
    for frag in expected:
        assert frag in msg
    assert "\n" not in msg and "Traceback" not in msg
    assert isinstance(ei.value, BadInputError) and ei.value.exit_code == 2


@pytest.mark.parametrize("path", [p for p in BAD if _header(p, "schema") == ["fail"]],
                         ids=lambda p: p.stem)
def test_bad_problem_fails_schema_where_expressible(path):
    data = tomllib.loads(path.read_text())
    errors = list(jsonschema.Draft202012Validator(SCHEMA).iter_errors(data))
    assert errors


@pytest.mark.parametrize("path", [p for p in BAD if _header(p, "schema") == ["pass"]],
                         ids=lambda p: p.stem)
def test_bad_problem_beyond_the_schema_passes_it(path):
    """These need the loader (geometry, robot fit): documents the schema's limits."""
    jsonschema.validate(tomllib.loads(path.read_text()), SCHEMA,
                        cls=jsonschema.Draft202012Validator)


def test_missing_file_message(tmp_path):
    with pytest.raises(ProblemFileError, match="no such problem file"):
        load_problem(tmp_path / "nope.toml")


def test_directory_is_not_a_problem(tmp_path):
    with pytest.raises(ProblemFileError, match="is a directory"):
        load_problem(tmp_path)


@pytest.mark.parametrize("mutate, field, fragment", [
    (lambda d: d["channel"][0]["pieces"][0].update(length_mm=-5.0),
     "channel[0].pieces[0].length_mm", "expected a positive number"),
    (lambda d: d.update(margin_mm="1"), "margin_mm", "(string)"),
    (lambda d: d["entry"].update(direction=[0.0, 0.0]), "entry.direction", "non-zero"),
    (lambda d: d["goal"].pop("tolerance_mm"), "goal.tolerance_mm", "missing field"),
    (lambda d: d["goal"].update(at_end=False), "goal.position_mm", "missing field"),
    (lambda d: d.update(channel=[]), "channel", "at least 1"),
    (lambda d: d["channel"][0].update(pieces=[]), "channel[0].pieces", "non-empty"),
    (lambda d: d.update(bend_mode="medium"), "bend_mode", 'one of "gentle", "sharp"'),
    (lambda d: d["channel"][0]["pieces"][0].update(end_inner_diameter_mm=12.0),
     "channel[0].pieces[0].end_inner_diameter_mm", "robot diameter"),
    (lambda d: d.update(robot={"diameter_mm": 25.0}), "channel[0].inner_diameter_mm",
     "robot diameter 25 mm"),
    (lambda d: d["channel"][0]["pieces"].append({"kind": "arc", "radius_mm": 5.0,
                                                 "angle_deg": 20.0, "turn": "left"}),
     "channel[0].pieces[1].radius_mm", "inner radius"),
    (lambda d: d.update(checkpoint=[{"name": "a", "s_mm": 1.0, "inner_diameter_mm": 20.0},
                                    {"name": "a", "s_mm": 2.0, "inner_diameter_mm": 20.0}]),
     "checkpoint[1].name", "not used by another"),
    (lambda d: d.update(checkpoint=[{"name": "a", "inner_diameter_mm": 20.0}]),
     "checkpoint[0]", "exactly one of s_mm"),
    (lambda d: d.update(chamber=[{"shape": "capsule"}]), "chamber[0].shape", "one of"),
    (lambda d: d.update(obstacle=[{"shape": "sphere", "center_mm": [0.0, 10.0],
                                   "radius_mm": 3.0, "colour": "red"}]),
     "obstacle[0].colour", "unknown field"),
    (lambda d: d.update(reference={"signed_bends_deg": [20.0] * 12}),
     "reference.signed_bends_deg", "within +-15"),
    (lambda d: d["entry"].update(reference=[1.0, 0.0]), "entry.reference", "left normal"),
    (lambda d: d.update(paper={"scenario": 3}), "paper.scenario", "a string"),
    (lambda d: d.update(gravity=[0.0, 0.0, -9.81]), "gravity", "out-of-plane gravity"),
    (lambda d: d["channel"][0]["pieces"].append(
        {"kind": "polyline", "points_mm": [[0, 40], [0, 50], [0, 50]]}),
     "channel[0].pieces[1].points_mm[2]", "a repeat of the previous point"),
    (lambda d: d["channel"][0]["pieces"].append({"kind": "polyline", "points_mm": [[0, 30]]}),
     "channel[0].pieces[1].points_mm", "a single point at the current end"),
])
def test_dict_validation_messages(mutate, field, fragment):
    d = _base2d()
    mutate(d)
    with pytest.raises(ProblemFileError) as ei:
        problem_from_dict(d, file="x.toml")
    assert ei.value.field == field
    assert f"'{field}'" in ei.value.message
    assert fragment in ei.value.message
    assert ei.value.message.startswith("x.toml: ")


def test_3d_reference_must_be_perpendicular():
    d = _base2d(dim=3)
    d["entry"] = {"position_mm": [0, 0, 0], "direction": [0, 0, 1], "reference": [0, 1, 1]}
    with pytest.raises(ProblemFileError, match="perpendicular to entry.direction"):
        problem_from_dict(d)


@settings(max_examples=60, deadline=None)
@given(st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12))
def test_any_unknown_top_level_key_is_rejected(key):
    from planner.problem import _TOP_KEYS

    if key in _TOP_KEYS:
        return
    d = _base2d()
    d[key] = 1
    with pytest.raises(ProblemFileError) as ei:
        problem_from_dict(d)
    assert f"unknown field '{key}'" in ei.value.message


# ----------------------------------------------------------------------------- piece geometry
def test_arc_end_point_closed_form():
    R, ang = 0.050, math.radians(70)
    d = _base2d()
    d["channel"][0]["pieces"] = [{"kind": "arc", "radius_mm": 50.0, "angle_deg": 70.0,
                                  "turn": "left"}]
    p = problem_from_dict(d)
    # heading +y, left turn: centre at (-R, 0)
    np.testing.assert_allclose(p.goal.position, [-R + R * math.cos(ang), R * math.sin(ang), 0],
                               atol=1e-12)
    assert p.route_length == pytest.approx(R * ang)
    np.testing.assert_allclose(p.route[2][-1], [-math.sin(ang), math.cos(ang), 0], atol=1e-9)


def test_3d_arc_direction_convention():
    """direction_deg 0 turns towards the reference u, 90 towards d x u."""
    for gdeg, expect in ((0.0, [1.0, 0.0]), (90.0, [0.0, 1.0])):
        d = _base2d(dim=3)
        d["entry"] = {"position_mm": [0, 0, 0], "direction": [0, 0, 1], "reference": [1, 0, 0]}
        d["channel"][0]["pieces"] = [{"kind": "arc", "radius_mm": 40.0, "angle_deg": 90.0,
                                      "direction_deg": gdeg}]
        p = problem_from_dict(d)
        np.testing.assert_allclose(p.goal.position, [0.04 * expect[0], 0.04 * expect[1], 0.04],
                                   atol=1e-12)


def test_helix_closed_form():
    R, pitch, turns = 0.090, 0.160, 0.75
    d = _base2d(dim=3)
    d["entry"] = {"position_mm": [0, 0, 0], "direction": [0, 0, 1], "reference": [1, 0, 0]}
    d["channel"][0]["pieces"] = [{"kind": "helix", "radius_mm": 90.0, "pitch_mm": 160.0,
                                  "angle_deg": 360 * turns, "direction_deg": 0.0}]
    p = problem_from_dict(d)
    ch = p.channels[0]
    c = pitch / (2 * math.pi)
    # all vertices on the cylinder of radius R about the helix axis
    lam = math.atan2(pitch, 2 * math.pi * R)
    b = np.cross([1.0, 0, 0], [0, 0, 1.0])                  # right-handed: m x t
    axis = math.sin(lam) * np.array([0, 0, 1.0]) + math.cos(lam) * b
    centre = np.array([R, 0, 0])
    verts = np.array([q.a for q in ch.primitives] + [ch.primitives[-1].b])   # helix samples
    rel = verts - centre
    radial = rel - (rel @ axis)[:, None] * axis
    np.testing.assert_allclose(np.linalg.norm(radial, axis=1), R, atol=1e-12)
    # advance along the axis = pitch * turns; length = angle * sqrt(R^2 + c^2) (chords: 2 deg)
    assert (ch.points[-1] - ch.points[0]) @ axis == pytest.approx(pitch * turns, abs=1e-12)
    n = len(ch.primitives)
    dphi = 2 * math.pi * turns / n
    assert dphi <= math.radians(2.0) + 1e-12
    chords = n * math.hypot(2 * R * math.sin(dphi / 2), c * dphi)
    assert ch.length == pytest.approx(chords, rel=1e-12)
    assert ch.length == pytest.approx(2 * math.pi * turns * math.hypot(R, c), rel=1e-4)
    # starts along the entry direction, up to half a sampling chord's turn (kappa h / 2)
    kappa = R / (R * R + c * c)
    h = ch.primitives[0].length
    assert math.acos(ch.tangents[0][2]) == pytest.approx(kappa * h / 2, rel=1e-3)


def test_polyline_fillet_length_closed_form():
    d = _base2d()
    d["channel"][0]["pieces"] = [{"kind": "polyline", "points_mm": [[0, 100], [100, 200]],
                                  "corner_radius_mm": 60.0}]
    p = problem_from_dict(d)
    R, phi = 0.060, math.pi / 4
    T = R * math.tan(phi / 2)
    exact = 0.100 + math.hypot(0.1, 0.1) - 2 * T + R * phi
    assert p.route_length == pytest.approx(exact, abs=1e-12)
    kinds = [q.kind for q in p.primitives]
    assert kinds == ["segment", "arc", "segment"]
    np.testing.assert_allclose(p.goal.position, [0.1, 0.2, 0.0], atol=1e-12)


def test_taper_interpolates_radius():
    d = _base2d()
    d["channel"][0]["pieces"] = [{"kind": "straight", "length_mm": 40.0,
                                  "end_inner_diameter_mm": 30.0}]
    p = problem_from_dict(d)
    ch = p.channels[0]
    np.testing.assert_allclose(ch.radius, 0.010 + 0.005 * ch.s / 0.040, atol=1e-12)


def test_second_channel_start_and_goal_connector():
    d = _base2d()
    d["channel"].append({"inner_diameter_mm": 20.0, "start_mm": [0.0, 40.0],
                         "pieces": [{"kind": "straight", "length_mm": 20.0}]})
    d["goal"] = {"position_mm": [0.0, 65.0], "tolerance_mm": 1.0}
    p = problem_from_dict(d)
    # 30 mm channel, 10 mm connector, 20 mm channel, 5 mm to the goal
    assert p.route_length == pytest.approx(0.065)
    assert p.channels[1].s[0] == pytest.approx(0.040)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["straight", "left", "right"]),
                          st.floats(5.0, 60.0), st.floats(15.0, 120.0), st.floats(5.0, 90.0)),
                min_size=1, max_size=6))
def test_2d_pieces_compose_like_a_turtle(pieces):
    """Route end pose = composition of planar rigid motions of the pieces (closed form)."""
    d = _base2d()
    d["channel"][0]["pieces"] = []
    x, y, h, length = 0.0, 0.0, math.pi / 2, 0.0
    for kind, L, R, ang in pieces:
        if kind == "straight":
            d["channel"][0]["pieces"].append({"kind": "straight", "length_mm": L})
            x += L * math.cos(h)
            y += L * math.sin(h)
            length += L
        else:
            sgn = 1.0 if kind == "left" else -1.0
            d["channel"][0]["pieces"].append({"kind": "arc", "radius_mm": R, "angle_deg": ang,
                                              "turn": kind})
            a = math.radians(ang)
            cx, cy = x - sgn * R * math.sin(h), y + sgn * R * math.cos(h)
            h += sgn * a
            x, y = cx + sgn * R * math.sin(h), cy - sgn * R * math.cos(h)
            length += R * a
    d["channel"][0]["inner_diameter_mm"] = 16.0
    p = problem_from_dict(d)
    np.testing.assert_allclose(p.goal.position * 1000, [x, y, 0.0], atol=1e-8)
    assert p.route_length * 1000 == pytest.approx(length, rel=1e-12)
    np.testing.assert_allclose(p.route[2][-1][:2], [math.cos(h), math.sin(h)], atol=1e-9)


def test_reference_bends_discretisation_of_an_arc():
    """Without [reference], an arc of radius R gives chord bends 2 asin(L / 2R)."""
    d = _base2d()
    d["channel"][0]["pieces"] = [{"kind": "arc", "radius_mm": 100.0, "angle_deg": 170.0,
                                  "turn": "right"}]
    p = problem_from_dict(d)
    b = p.reference_bends()
    expect = 2 * math.asin(0.015 / (2 * 0.100))
    assert b[0] == pytest.approx(-expect / 2, abs=2e-5)       # entry tangent -> first chord
    np.testing.assert_allclose(b[1:], -expect, atol=2e-5)


def test_problem_is_frozen_and_dict_is_not_mutated():
    d = _base2d()
    snapshot = copy.deepcopy(d)
    p = problem_from_dict(d)
    assert d == snapshot
    with pytest.raises(AttributeError):
        p.name = "other"
    assert p.bend_limit == pytest.approx(math.radians(10))


def test_regression_2d_right_turn_lifted_out_of_plane():
    """Bug: a 2D right turn (gamma = pi) left sin(pi) = 1.2e-16 in the turn vector's z, so
    s_gentle's route rose to z = 5.47e-18 m after its right arc.  2D stays exactly z = 0."""
    p = load_problem(ROOT / "problems" / "s_gentle.toml")
    assert np.all(p.route[1][:, 2] == 0.0)
    for q in p.primitives:
        if q.kind == "arc":
            assert q.center[2] == 0.0 and q.u[2] == 0.0 and q.v[2] == 0.0


def test_regression_piece_kind_as_table_raised_typeerror():
    """Bug (found by fuzzing): kind = {} raised TypeError "unhashable type: 'dict'"."""
    for bad in ({}, [1]):
        d = _base2d()
        d["channel"][0]["pieces"][0]["kind"] = bad
        with pytest.raises(ProblemFileError, match=r"'channel\[0\]\.pieces\[0\]\.kind' is"):
            problem_from_dict(d)
        d = _base2d(obstacle=[{"shape": bad}])
        with pytest.raises(ProblemFileError, match=r"'obstacle\[0\]\.shape' is"):
            problem_from_dict(d)


def test_regression_huge_length_is_rejected_not_sampled():
    """Bug (found by fuzzing): length_mm = 1e308 made the sampler allocate until OOM-killed."""
    d = _base2d()
    d["channel"][0]["pieces"][0]["length_mm"] = 1e308
    with pytest.raises(ProblemFileError, match="up to 10000"):
        problem_from_dict(d)


_SHIPPED_DATA = [tomllib.loads(p.read_text()) for p in PROBLEMS]
_VALUES = ["x", "", -1, 0, 0.5, -2.5, 1e12, True, [], [1], [1, 2], [1, 2, 3, 4], {},
           {"a": 1}, [[1, 2]], [["a"]], 2, 3, "left", "arc", [0, 0, 0], [0, 0],
           10 ** 400, -10 ** 400, math.nan, math.inf, [math.nan, 0.0, 0.0], [10 ** 400, 0, 0],
           [0.0, math.nan], "../outside.stl", "/etc/passwd"]


def _leaf_paths(d, path=()):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _leaf_paths(v, path + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _leaf_paths(v, path + (i,))
    if path:
        yield path


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 10 ** 6), st.integers(0, 10 ** 6), st.sampled_from(_VALUES + [None]))
def test_any_single_corruption_gives_a_clear_error_or_a_problem(i, j, value):
    """Never a traceback: corrupting (or deleting, None) one field of a shipped problem
    either still loads or raises ProblemFileError with a one-line message."""
    d = copy.deepcopy(_SHIPPED_DATA[i % len(_SHIPPED_DATA)])
    paths = list(_leaf_paths(d))
    path = paths[j % len(paths)]
    node = d
    for k in path[:-1]:
        node = node[k]
    if value is None and isinstance(node, dict):
        del node[path[-1]]
    else:
        node[path[-1]] = copy.deepcopy(value)
    try:
        problem_from_dict(d, file="corrupt.toml", base_dir=ROOT / "problems")
    except ProblemFileError as exc:
        assert exc.message.startswith("corrupt.toml") and "\n" not in exc.message


# ----------------------------------------------------------------------------- nasty inputs
HUGE = 10 ** 400          # a valid TOML integer that does not fit in a float


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(margin_mm=HUGE), "margin_mm"),
    (lambda d: d["channel"][0]["pieces"][0].update(length_mm=HUGE),
     "channel[0].pieces[0].length_mm"),
    (lambda d: d["entry"].update(position_mm=[HUGE, 0.0]), "entry.position_mm"),
    (lambda d: d.update(gravity=[0.0, -HUGE]), "gravity"),
    (lambda d: d.update(robot={"cap_radius_mm": HUGE}), "robot.cap_radius_mm"),
    (lambda d: d.update(robot={"segment_count": HUGE}), "robot.segment_count"),
    (lambda d: d.update(reference={"signed_bends_deg": [HUGE] + [0] * 11}),
     "reference.signed_bends_deg"),
    (lambda d: d.update(checkpoint=[{"name": "a", "s_mm": HUGE, "inner_diameter_mm": 20.0}]),
     "checkpoint[0].s_mm"),
])
def test_regression_huge_integer_raised_overflowerror(mutate, field):
    """Bug: a 400-digit TOML integer reached math.isfinite / float() and raised
    "OverflowError: int too large to convert to float" (a traceback, exit code 1)."""
    d = _base2d()
    mutate(d)
    with pytest.raises(ProblemFileError) as ei:
        problem_from_dict(d, file="x.toml")
    assert ei.value.field == field
    assert len(ei.value.message) < 400 and "\n" not in ei.value.message
    if field in ("margin_mm", "robot.cap_radius_mm", "robot.segment_count"):
        assert "is an integer of 401 digits (integer)" in ei.value.message


@pytest.mark.parametrize("ref, fragment", [
    ({"signed_bends_deg": [math.nan] + [0.0] * 11}, "(finite, within +-360"),
    ({"signed_bends_deg": [math.inf] + [0.0] * 11}, "(finite, within +-360"),
])
def test_regression_nan_reference_bends_were_accepted(ref, fragment):
    """Bug: [reference] values were type-checked but not range-checked for NaN (every
    comparison with NaN is false, so the +-15 deg limit let it through)."""
    d = _base2d(reference=ref)
    with pytest.raises(ProblemFileError) as ei:
        problem_from_dict(d, file="x.toml")
    assert ei.value.field == "reference.signed_bends_deg" and fragment in ei.value.message


def test_regression_nan_3d_reference_bends_were_accepted():
    d = _base2d(dim=3, reference={"bends_deg": [math.nan] + [0.0] * 11,
                                  "directions_deg": [0.0] * 12})
    d["entry"] = {"position_mm": [0, 0, 0], "direction": [0, 1, 0]}
    with pytest.raises(ProblemFileError, match=r"\(finite, within \+-360"):
        problem_from_dict(d, file="x.toml")


def test_gravity_message_asks_for_an_acceleration_not_a_position():
    """Regression: gravity = "down" said "expected a position in mm"."""
    with pytest.raises(ProblemFileError) as ei:
        problem_from_dict(_base2d(gravity="down"), file="x.toml")
    assert "m/s^2" in ei.value.message and "position" not in ei.value.message


def test_every_message_says_what_to_do():
    """Messages without specific advice end with a pointer to the format description."""
    with pytest.raises(ProblemFileError) as ei:
        problem_from_dict(_base2d(margin_mm=-1.0), file="x.toml")
    msg = ei.value.message
    assert msg.startswith("x.toml: field 'margin_mm' is -1.0, expected a number >= 0")
    assert msg.endswith("docs/problem-format.md).") and "\n" not in msg


def _mesh_problem(tmp_path, mesh_file):
    """A 3D problem file in tmp_path/prob with a mesh obstacle ``file = mesh_file``."""
    d = tmp_path / "prob"
    (d / "meshes").mkdir(parents=True, exist_ok=True)
    text = (f'format = "{FORMAT}"\nname = "m"\ndim = 3\nbend_mode = "sharp"\n'
            'entry = {position_mm = [0, 0, 0], direction = [0, 0, 1]}\n'
            'channel = [{inner_diameter_mm = 20.0, pieces = [{kind = "straight", '
            'length_mm = 100.0}]}]\n'
            f'obstacle = [{{shape = "mesh", file = "{mesh_file}"}}]\n'
            'goal = {at_end = true, tolerance_mm = 2.0}\n')
    (d / "p.toml").write_text(text)
    return d / "p.toml"


def _box_stl(path, lo=(30.0, 30.0, 30.0), hi=(40.0, 40.0, 40.0)):
    import itertools

    c = np.array(list(itertools.product(*zip(lo, hi, strict=True))))
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    lines = ["solid box"]
    for q in quads:
        for tri in ((q[0], q[1], q[2]), (q[0], q[2], q[3])):
            lines += ["facet normal 0 0 0", "outer loop"]
            lines += [f"vertex {c[i][0]} {c[i][1]} {c[i][2]}" for i in tri]
            lines += ["endloop", "endfacet"]
    path.write_text("\n".join(lines + ["endsolid box"]) + "\n")


def test_mesh_beside_the_problem_file_loads(tmp_path):
    f = _mesh_problem(tmp_path, "meshes/box.stl")
    _box_stl(f.parent / "meshes" / "box.stl", lo=(-3.0, -3.0, 40.0), hi=(3.0, 3.0, 50.0))
    p = load_problem(f)
    assert p.obstacles[0].kind == "mesh" and p.obstacles[0].triangles.shape == (12, 3, 3)
    # a 6 mm cube on the tube axis: its centre is 3 mm deep in material, 1 mm in front of
    # it the free space is 1 mm deep
    np.testing.assert_allclose(geometry.signed_distance(p, [[0, 0, 0.045], [0, 0, 0.039]]),
                               [-0.003, 0.001], atol=1e-12)


@pytest.mark.parametrize("where", ["../outside.stl", "meshes/../../outside.stl", "ABS"])
def test_mesh_path_outside_the_problem_directory_is_rejected(tmp_path, where):
    outside = tmp_path / "outside.stl"
    _box_stl(outside)
    f = _mesh_problem(tmp_path, str(outside) if where == "ABS" else where)
    with pytest.raises(ProblemFileError) as ei:
        load_problem(f)
    msg = ei.value.message
    assert ei.value.field == "obstacle[0].file"
    assert "stays inside its directory" in msg and "self-contained" in msg
    # the schema says so too where a pattern can (a leading "/" or "..")
    data = tomllib.loads(f.read_text())
    errors = list(jsonschema.Draft202012Validator(SCHEMA).iter_errors(data))
    assert bool(errors) == (not where.startswith("meshes/"))


@pytest.mark.parametrize("setup, fragment", [
    (lambda m: (m / "loop.stl").symlink_to(m / "loop.stl"), "broken or looping symlink"),
    (lambda m: (m / "loop.stl").mkdir(), "not a regular file"),
    (lambda m: (m / "loop.stl").write_text("solid x\nvertex 0 0\nendsolid\n"),
     "bad vertex line 'vertex 0 0'"),
    (lambda m: (m / "loop.stl").write_text("solid x\nvertex 0 nan 0\nendsolid\n"),
     "bad vertex line"),
    (lambda m: (m / "loop.stl").write_bytes(b"\x80\x81binary stl" * 10), "not a readable text"),
])
def test_bad_mesh_files_give_one_line_messages(tmp_path, setup, fragment):
    f = _mesh_problem(tmp_path, "meshes/loop.stl")
    setup(f.parent / "meshes")
    with pytest.raises(ProblemFileError) as ei:
        load_problem(f)
    assert ei.value.field == "obstacle[0].file"
    assert fragment in ei.value.message and "\n" not in ei.value.message


def test_obj_face_index_out_of_range_is_a_message(tmp_path):
    f = _mesh_problem(tmp_path, "meshes/t.obj")
    (f.parent / "meshes" / "t.obj").write_text(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 9\nf -7 1 2\nf 1 2 3\n")
    with pytest.raises(ProblemFileError, match="face index out of range"):
        load_problem(f)


def test_regression_device_as_problem_file_was_read_forever():
    """Bug: load_problem('/dev/zero') called read_bytes() on an endless device (memory
    exhaustion); now anything that is not a regular file is refused before reading."""
    with pytest.raises(ProblemFileError, match="not a regular file"):
        load_problem("/dev/zero")


def test_fifo_is_refused_without_blocking(tmp_path):
    import os

    fifo = tmp_path / "p.toml"
    os.mkfifo(fifo)
    with pytest.raises(ProblemFileError, match="not a regular file"):
        load_problem(fifo)


def test_oversized_problem_file_is_refused(tmp_path, monkeypatch):
    from planner import problem as P

    f = tmp_path / "big.toml"
    f.write_text("# " + "x" * 2000 + "\n")
    monkeypatch.setattr(P, "MAX_FILE_BYTES", 1000)
    with pytest.raises(ProblemFileError,
                       match=r"is 0.002 MB, expected a problem file of at most 0.001 MB"):
        load_problem(f)


@pytest.mark.parametrize("content, fragment", [
    (b"", "missing field 'format'"),
    (bytes(range(256)) * 4, "not a text (UTF-8) file"),
    (b"format = \n", "not valid TOML"),
    (b"format = 'jsnake-problem/1'\nformat = 'x'\n", "not valid TOML"),
])
def test_garbage_files_give_one_line_messages(tmp_path, content, fragment):
    f = tmp_path / "g.toml"
    f.write_bytes(content)
    with pytest.raises(ProblemFileError) as ei:
        load_problem(f)
    assert fragment in ei.value.message and ei.value.message.startswith(str(f))


def test_symlink_loop_problem_file(tmp_path):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.symlink_to(b)
    b.symlink_to(a)
    with pytest.raises(ProblemFileError, match="cannot read the problem file .*Check the path"):
        load_problem(a)


def test_oversized_mesh_file_is_refused(tmp_path, monkeypatch):
    from planner import problem as P

    f = _mesh_problem(tmp_path, "meshes/box.stl")
    _box_stl(f.parent / "meshes" / "box.stl", lo=(-3.0, -3.0, 40.0), hi=(3.0, 3.0, 50.0))
    monkeypatch.setattr(P, "MAX_MESH_BYTES", 1000)
    with pytest.raises(ProblemFileError, match=r"a mesh file of at most 0.001 MB\. .*decimate"):
        load_problem(f)


@pytest.mark.parametrize("piece, field", [
    ({"kind": "arc", "radius_mm": 12.0, "angle_deg": 30.0, "turn": "left",
      "end_inner_diameter_mm": 26.0}, "channel[0].pieces[1].radius_mm"),
    ({"kind": "polyline", "points_mm": [[0, 60], [40, 100]], "corner_radius_mm": 8.0},
     "channel[0].pieces[1].corner_radius_mm"),
])
def test_regression_tube_folding_pieces_were_accepted(piece, field):
    """Bugs: an arc was checked against its start radius only (radius 12 mm, tube widening
    from 20 to 26 mm: folded at the end), and polyline fillets were not checked at all (an
    8 mm fillet in a 20 mm tube)."""
    d = _base2d()
    d["channel"][0]["pieces"].append(piece)
    with pytest.raises(ProblemFileError) as ei:
        problem_from_dict(d, file="x.toml")
    assert ei.value.field == field and "folds the tube" in ei.value.message


def test_helix_tighter_than_the_tube_is_rejected_pitch_counts():
    """A helix's centreline curvature radius is (R^2 + c^2)/R, c = pitch/(2 pi): radius
    5 mm with no pitch folds a 20 mm tube (5 < 10), radius 5 mm with pitch 60 mm does not
    (c = 9.549 mm: (25 + 91.19)/5 = 23.24 mm >= 10)."""
    def helix(pitch):
        d = _base2d(dim=3)
        d["entry"] = {"position_mm": [0, 0, 0], "direction": [0, 0, 1]}
        d["channel"][0]["pieces"].append({"kind": "helix", "radius_mm": 5.0, "pitch_mm": pitch,
                                          "angle_deg": 90.0, "direction_deg": 0.0})
        return problem_from_dict(d, file="x.toml")

    with pytest.raises(ProblemFileError, match=r"curves with radius 5 mm\). A tighter"):
        helix(0.0)
    assert helix(60.0).channels[0].pieces[1].kind == "helix"


def test_mesh_scale_that_blows_the_mesh_up_is_named(tmp_path):
    """scale = 1e10 (metres vs mm confusion, times a typo) made a mesh 4e11 mm across; with
    1e300 the message blamed 'degenerate triangles'.  Now 'scale' itself is named."""
    f = _mesh_problem(tmp_path, "meshes/box.stl")
    _box_stl(f.parent / "meshes" / "box.stl", lo=(-3.0, -3.0, 40.0), hi=(3.0, 3.0, 50.0))
    for scale in ("1e10", "1e300"):
        f.write_text(f.read_text().replace('file = "meshes/box.stl"',
                                           f'file = "meshes/box.stl", scale = {scale}'))
        with pytest.raises(ProblemFileError) as ei:
            load_problem(f)
        assert ei.value.field == "obstacle[0].scale" and "within +-10000 mm" in ei.value.message
        f.write_text(f.read_text().replace(f", scale = {scale}", ""))
