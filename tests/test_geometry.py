"""Signed distance, normals, clearance and the CasADi tube distance against closed forms."""

from __future__ import annotations

import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner import geometry
from planner.problem import FORMAT, _Ctx, _read_mesh, load_problem, problem_from_dict

ROOT = Path(__file__).resolve().parents[1]
R_TUBE = 0.010


def _problem(pieces, *, dim=3, chambers=(), obstacles=(), goal=None, diameter=20.0,
             entry=None):
    d = {"format": FORMAT, "name": "g", "dim": dim, "bend_mode": "sharp",
         "entry": entry or ({"position_mm": [0, 0, 0], "direction": [0, 0, 1],
                             "reference": [1, 0, 0]} if dim == 3 else
                            {"position_mm": [0, 0], "direction": [0, 1]}),
         "channel": [{"inner_diameter_mm": diameter, "pieces": list(pieces)}],
         "goal": goal or {"at_end": True, "tolerance_mm": 2.0}}
    if chambers:
        d["chamber"] = list(chambers)
    if obstacles:
        d["obstacle"] = list(obstacles)
    return problem_from_dict(d)


STRAIGHT = _problem([{"kind": "straight", "length_mm": 100.0}])
ARC = _problem([{"kind": "arc", "radius_mm": 60.0, "angle_deg": 90.0, "direction_deg": 0.0}])


# ----------------------------------------------------------------------------- closed forms
def test_straight_tube_closed_form():
    rng = np.random.default_rng(1)
    # inside the middle: sd = R - radial distance
    z = rng.uniform(0.0, 0.1, 200)
    rho = rng.uniform(0.0, 0.02, 200)
    a = rng.uniform(0, 2 * math.pi, 200)
    p = np.stack([rho * np.cos(a), rho * np.sin(a), z], axis=1)
    np.testing.assert_allclose(geometry.signed_distance(STRAIGHT, p), R_TUBE - rho, atol=1e-15)
    # beyond the ends: rounded caps, sd = R - distance to the end point
    q = np.array([[0.003, 0.0, -0.004], [0.0, 0.002, 0.105]])
    ends = np.array([[0, 0, 0], [0, 0, 0.1]])
    np.testing.assert_allclose(geometry.signed_distance(STRAIGHT, q),
                               R_TUBE - np.linalg.norm(q - ends, axis=1), atol=1e-15)


def test_arc_tube_closed_form():
    # arc: centre (0.06, 0, 0), in the x-z plane, from the entry (0,0,0) towards +x
    rng = np.random.default_rng(2)
    ang = rng.uniform(0.0, math.pi / 2, 300)
    off_r = rng.uniform(-0.015, 0.015, 300)
    off_y = rng.uniform(-0.015, 0.015, 300)
    c = np.array([0.06, 0.0, 0.0])
    rr = 0.06 + off_r
    p = c + np.stack([-rr * np.cos(ang), off_y, rr * np.sin(ang)], axis=1)
    expect = R_TUBE - np.hypot(off_r, off_y)
    np.testing.assert_allclose(geometry.signed_distance(ARC, p), expect, atol=1e-14)


def test_2d_arc_left_turn_matches_3d():
    p2 = _problem([{"kind": "arc", "radius_mm": 60.0, "angle_deg": 90.0, "turn": "left"}], dim=2)
    # heading +y, left: centre (-0.06, 0); a point at 45 deg, 3 mm outside the centreline
    a = math.pi / 4
    q = np.array([[-0.06 + 0.063 * math.cos(a), 0.063 * math.sin(a)]])
    assert geometry.signed_distance(p2, q)[0] == pytest.approx(R_TUBE - 0.003, abs=1e-15)


@pytest.mark.parametrize("chamber, inside_pt, expect", [
    ({"shape": "sphere", "center_mm": [0, 0, 140], "radius_mm": 30.0}, [0.0, 0.02, 0.14], 0.010),
    ({"shape": "box", "center_mm": [0, 0, 140], "size_mm": [60, 50, 80]}, [0.01, 0.0, 0.15],
     0.020),
    ({"shape": "cylinder", "center_mm": [0, 0, 140], "radius_mm": 25.0, "length_mm": 60.0,
      "axis": [0, 0, 1]}, [0.0, 0.0, 0.165], 0.005),
])
def test_chamber_closed_form(chamber, inside_pt, expect):
    p = _problem([{"kind": "straight", "length_mm": 100.0}], chambers=[chamber],
                 goal={"position_mm": [0, 0, 140], "tolerance_mm": 2.0})
    assert geometry.signed_distance(p, inside_pt)[0] == pytest.approx(expect, abs=1e-15)
    # union: in the tube far from the chamber, the tube decides
    assert geometry.signed_distance(p, [0.004, 0, 0.03])[0] == pytest.approx(0.006, abs=1e-15)


def test_rotated_box_chamber():
    ch = {"shape": "box", "center_mm": [0, 0, 140], "size_mm": [60, 20, 80],
          "axis": [0, 1, 0], "reference": [0, 0, 1]}   # local x = world z, local z = world y
    p = _problem([{"kind": "straight", "length_mm": 100.0}], chambers=[ch],
                 goal={"position_mm": [0, 0, 140], "tolerance_mm": 2.0})
    # half sizes: 30 mm along world z, 10 mm along world x, 40 mm along world y
    assert geometry.signed_distance(p, [0.0, 0.0, 0.165])[0] == pytest.approx(0.005, abs=1e-15)
    assert geometry.signed_distance(p, [0.007, 0.0, 0.140])[0] == pytest.approx(0.003, abs=1e-15)


@pytest.mark.parametrize("obstacle, point, expect", [
    ({"shape": "sphere", "center_mm": [0, 0, 50], "radius_mm": 3.0}, [0.0, 0.005, 0.05], 0.002),
    ({"shape": "box", "center_mm": [0, 0, 50], "size_mm": [4, 4, 4]}, [0.0, 0.0055, 0.05],
     0.0035),
    ({"shape": "capsule", "a_mm": [-20, 0, 50], "b_mm": [20, 0, 50], "radius_mm": 2.0},
     [0.0, 0.006, 0.05], 0.004),
    ({"shape": "cylinder", "center_mm": [0, 0, 50], "radius_mm": 2.0, "length_mm": 10.0,
      "axis": [1, 0, 0]}, [0.0, 0.0, 0.044], 0.004),
    ({"shape": "prism", "polygon_mm": [[-3, -3], [3, -3], [3, 3], [-3, 3]],
      "z_range_mm": [45, 55]}, [0.0, 0.0, 0.058], 0.003),
    ({"shape": "prism", "polygon_mm": [[-3, -3], [3, -3], [3, 3], [-3, 3]],
      "z_range_mm": [45, 55]}, [0.005, 0.0, 0.05], 0.002),
])
def test_obstacle_closed_form(obstacle, point, expect):
    p = _problem([{"kind": "straight", "length_mm": 100.0}], obstacles=[obstacle])
    assert geometry.signed_distance(p, point)[0] == pytest.approx(expect, abs=1e-15)
    # inside the obstacle: negative
    centre = [0.0, 0.0, 0.05]
    assert geometry.signed_distance(p, centre)[0] < 0


def test_prism_concave_polygon_sign():
    # an L-shaped outline: the notch (inside the bounding box) is outside the polygon
    poly = [[0, 0], [6, 0], [6, 2], [2, 2], [2, 6], [0, 6]]
    p = _problem([{"kind": "straight", "length_mm": 100.0}],
                 obstacles=[{"shape": "prism", "polygon_mm": poly, "z_range_mm": [40, 60]}])
    sd = geometry.signed_distance(p, [[0.004, 0.004, 0.05], [0.001, 0.001, 0.05]])
    assert sd[0] == pytest.approx(0.002, abs=1e-15)       # notch: 2 mm from both inner edges
    assert sd[1] == pytest.approx(-0.001, abs=1e-15)      # inside the L


@pytest.fixture(scope="module")
def box_mesh_file(tmp_path_factory):
    """A 4 x 6 x 8 mm box (centre (0, 0, 50) mm) as an ASCII STL, from the shipped generator."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_meshes",
                                                  ROOT / "problems" / "meshes" / "make_meshes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path = tmp_path_factory.mktemp("mesh") / "box.stl"
    mod.write_stl(path, "box", mod.box([0.0, 0.0, 50.0], [1, 0, 0], [0, 1, 0], [0, 0, 1],
                                       (2.0, 3.0, 4.0)))
    return path


def test_mesh_box_equals_analytic_box(box_mesh_file):
    rng = np.random.default_rng(3)
    pm = _problem([{"kind": "straight", "length_mm": 100.0}],
                  obstacles=[{"shape": "mesh", "file": str(box_mesh_file)}])
    pb = _problem([{"kind": "straight", "length_mm": 100.0}],
                  obstacles=[{"shape": "box", "center_mm": [0, 0, 50], "size_mm": [4, 6, 8]}])
    q = np.array([0, 0, 0.05]) + rng.uniform(-0.009, 0.009, (400, 3))
    np.testing.assert_allclose(geometry.signed_distance(pm, q), geometry.signed_distance(pb, q),
                               atol=1e-14)


def test_mesh_sdf_matches_winding_number_reference():
    """Pseudo-normal sign and distances agree with brute force + winding number (non-convex)."""
    tris = _read_mesh(_Ctx("t", None), "f", ROOT / "problems" / "meshes" / "vanes_demo.stl")
    tris = tris * 1e-3
    m = geometry.MeshSDF(tris)
    rng = np.random.default_rng(4)
    lo, hi = tris.reshape(-1, 3).min(0) - 0.004, tris.reshape(-1, 3).max(0) + 0.004
    q = lo + rng.random((1500, 3)) * (hi - lo)
    ref = geometry._mesh_sdf(tris, q)
    assert (ref < 0).sum() > 50                     # the sample really probes the inside
    np.testing.assert_allclose(m(q), ref, atol=1e-15)


def test_open_mesh_is_rejected():
    tris = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], dtype=float)
    with pytest.raises(ValueError, match="not closed"):
        geometry.MeshSDF(tris)


def test_flush_ring_ignored_narrow_ring_is_material():
    d_ring = {"name": "r", "s_mm": 50.0, "inner_diameter_mm": 16.0, "thickness_mm": 4.0}
    base = {"format": FORMAT, "name": "g", "dim": 3, "bend_mode": "sharp",
            "entry": {"position_mm": [0, 0, 0], "direction": [0, 0, 1]},
            "channel": [{"inner_diameter_mm": 20.0,
                         "pieces": [{"kind": "straight", "length_mm": 100.0}]}],
            "goal": {"at_end": True, "tolerance_mm": 2.0}, "checkpoint": [d_ring]}
    p = problem_from_dict(base)
    assert len(geometry.prepare(p).rings) == 1
    sd = geometry.signed_distance(p, [[0.0, 0.0, 0.05], [0.0, 0.0, 0.053], [0.0, 0.0, 0.06]])
    np.testing.assert_allclose(sd, [0.008, math.hypot(0.008, 0.001), 0.010], atol=1e-15)
    d_ring["inner_diameter_mm"] = 20.0
    assert geometry.prepare(problem_from_dict(base)).rings == ()


# ----------------------------------------------------------------------------- normals
def test_nearest_boundary_straight_tube():
    rng = np.random.default_rng(5)
    a = rng.uniform(0, 2 * math.pi, 50)
    rho = rng.uniform(0.001, 0.009, 50)
    z = rng.uniform(0.02, 0.08, 50)
    p = np.stack([rho * np.cos(a), rho * np.sin(a), z], axis=1)
    closest, normal, dist = geometry.nearest_boundary(STRAIGHT, p)
    radial = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
    np.testing.assert_allclose(normal, -radial, atol=1e-7)          # into the free space
    np.testing.assert_allclose(dist, R_TUBE - rho, atol=1e-15)
    np.testing.assert_allclose(closest, np.stack([R_TUBE * np.cos(a), R_TUBE * np.sin(a), z], 1),
                               atol=1e-9)


def test_nearest_boundary_sphere_obstacle_normal_points_away():
    p = _problem([{"kind": "straight", "length_mm": 100.0}],
                 obstacles=[{"shape": "sphere", "center_mm": [0, 0, 50], "radius_mm": 3.0}])
    closest, normal, dist = geometry.nearest_boundary(p, [[0.0, 0.0045, 0.05]])
    np.testing.assert_allclose(normal[0], [0, 1, 0], atol=1e-7)
    np.testing.assert_allclose(closest[0], [0, 0.003, 0.05], atol=1e-9)
    assert dist[0] == pytest.approx(0.0015, abs=1e-15)


def test_nearest_boundary_2d_normals_stay_in_plane():
    p = load_problem(ROOT / "problems" / "c_gentle.toml")
    _, pts, _ = p.centreline(ds=0.005)
    _, normal, _ = geometry.nearest_boundary(p, pts + [0.002, 0.001, 0.0])
    assert np.all(normal[:, 2] == 0.0)
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-9)


# ----------------------------------------------------------------------------- clearance
def test_segment_clearance_parallel_and_tilted_capsules():
    a = np.array([[0.003, 0.0, 0.02], [0.0, 0.0, 0.02]])
    b = np.array([[0.003, 0.0, 0.05], [0.004, 0.0, 0.05]])
    clear = geometry.segment_clearance(STRAIGHT, a, b, 0.0075)
    # parallel at 3 mm: 10 - 3 - 7.5; tilted: worst at the end 4 mm off axis
    np.testing.assert_allclose(clear, [-0.0005, 0.010 - 0.004 - 0.0075], atol=1e-15)


def test_segment_clearance_finds_interior_minimum_within_tolerance():
    """A capsule passing near a sphere obstacle: the closest approach is mid-segment."""
    p = _problem([{"kind": "straight", "length_mm": 100.0}],
                 obstacles=[{"shape": "sphere", "center_mm": [8.0, 0, 50.0], "radius_mm": 1.0}])
    a = np.array([[0.0, 0.0, 0.0413]])
    b = np.array([[0.0, 0.0, 0.0563]])          # 15 mm long, sphere 8 mm off its axis
    exact = min(0.008 - 0.001, R_TUBE) - 0.0075  # = -0.0005 (the tube wall is at 10 mm)
    clear = geometry.segment_clearance(p, a, b, 0.0075)[0]
    assert exact - 1e-15 <= clear <= exact + 3e-5


def test_chain_clearance_closed_form():
    """Consecutive points as capsules (closed form, not the implementation again): a chain
    3 mm off the axis of the 10 mm tube has clearance 10 - 3 - 7.5 = -0.5 mm per capsule;
    a zigzag between x = +2 mm and x = -2 mm is worst at its vertices, 0.5 mm."""
    z = np.linspace(0.01, 0.09, 6)
    off = np.stack([np.full(6, 0.003), np.zeros(6), z], axis=1)
    np.testing.assert_allclose(geometry.chain_clearance(STRAIGHT, off, 0.0075),
                               np.full(5, -0.0005), atol=1e-15)
    zig = np.stack([0.002 * (-1.0) ** np.arange(6), np.zeros(6), z], axis=1)
    clear = geometry.chain_clearance(STRAIGHT, zig, 0.0075)
    assert clear.shape == (5,)
    np.testing.assert_allclose(clear, np.full(5, 0.0005), atol=1e-15)


# ----------------------------------------------------------------------------- pieces / CasADi
def test_nearest_piece_on_the_c_channel():
    p = load_problem(ROOT / "problems" / "c_gentle.toml")
    kinds = [q.kind for q in geometry.prepare(p).pieces]
    assert kinds == ["segment", "arc", "segment"]
    pts, _ = p.point_at([0.010, 0.090, 0.175])
    np.testing.assert_array_equal(geometry.nearest_piece(p, pts), [0, 1, 2])


def _casadi_fn(problem, k):
    x = ca.SX.sym("x", 3)
    e = geometry.casadi_tube_distance(problem, x, k)
    return ca.Function("f", [x], [e, ca.gradient(e, x)])


def _assert_casadi_matches_numpy(p, t, rng):
    """Every piece of ``p``: CasADi distance == numpy per-piece distance (1e-12 m) at points
    within 4 mm (normal offsets) of the centreline at fractions ``t`` of the piece."""
    cache = geometry.prepare(p)
    for k, pr in enumerate(cache.pieces):
        f = _casadi_fn(p, k)
        centre, tan, _ = pr.at(t)
        off = rng.normal(size=(len(t), 3)) * 0.004
        off -= (off * tan).sum(1, keepdims=True) * tan          # stay within the piece's range
        if p.dim == 2:
            off[:, 2] = 0.0
        q = centre + off
        ref = cache.piece_distances(q)[:, k]
        got = np.array([float(f(qq)[0]) for qq in q])
        np.testing.assert_allclose(got, ref, atol=1e-12, err_msg=f"piece {k} ({pr.kind})")


@pytest.mark.parametrize("name", ["c_sharp", "s_gentle", "gastric_3d"])
def test_casadi_tube_distance_matches_numpy(name):
    p = load_problem(ROOT / "problems" / f"{name}.toml")
    rng = np.random.default_rng(6)
    _assert_casadi_matches_numpy(p, rng.uniform(0.02, 0.98, 8), rng)


def test_casadi_distance_smooth_on_the_centreline():
    f = _casadi_fn(ARC, 0)
    val, grad = f([0.06 - 0.06 * math.cos(0.3), 0.0, 0.06 * math.sin(0.3)])
    assert float(val) == pytest.approx(R_TUBE, abs=1e-8)
    assert np.all(np.isfinite(np.array(grad)))
    # away from the axis the gradient is the unit normal towards the centreline
    _, g2 = f([0.06 - 0.065 * math.cos(0.3), 0.0, 0.065 * math.sin(0.3)])
    np.testing.assert_allclose(np.array(g2).ravel(), [math.cos(0.3), 0, -math.sin(0.3)],
                               atol=1e-9)


def test_casadi_piece_index_checked():
    x = ca.SX.sym("x", 3)
    with pytest.raises(IndexError):
        geometry.casadi_tube_distance(STRAIGHT, x, 5)


# ----------------------------------------------------------------------------- properties
GASTRIC = load_problem(ROOT / "problems" / "gastric_3d.toml")
BORESCOPE = load_problem(ROOT / "problems" / "borescope_3d.toml")


@settings(max_examples=80, deadline=None)
@given(st.floats(0.0, 1.0), st.tuples(*[st.floats(-0.02, 0.02)] * 3),
       st.tuples(*[st.floats(-0.003, 0.003)] * 3), st.booleans())
def test_signed_distance_is_1_lipschitz(frac, off, step, which):
    p = GASTRIC if which else BORESCOPE
    base, _ = p.point_at(frac * p.route_length)
    a = base[0] + np.array(off)
    b = a + np.array(step)
    sa, sb = geometry.signed_distance(p, np.stack([a, b]))
    assert abs(sa - sb) <= np.linalg.norm(b - a) + 1e-12


@settings(max_examples=50, deadline=None)
@given(st.floats(-math.pi, math.pi), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05),
       st.lists(st.tuples(st.floats(-0.04, 0.04), st.floats(-0.02, 0.12)), min_size=1,
                max_size=5))
def test_2d_rigid_motion_invariance(heading, tx, ty, pts):
    """Moving the entry moves the whole tube: sd(g p; g problem) = sd(p; problem)."""
    pieces = [{"kind": "straight", "length_mm": 30.0},
              {"kind": "arc", "radius_mm": 50.0, "angle_deg": 60.0, "turn": "right"},
              {"kind": "straight", "length_mm": 20.0}]
    p0 = _problem(pieces, dim=2)
    c, s = math.cos(heading), math.sin(heading)
    # the base problem heads +y; rotate by `heading` about z and translate
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    d = rot @ np.array([0, 1.0, 0])
    p1 = _problem(pieces, dim=2, entry={"position_mm": [tx * 1e3, ty * 1e3],
                                        "direction": [float(d[0]), float(d[1])]})
    q = np.array([[x, y, 0.0] for x, y in pts])
    moved = q @ rot.T + np.array([tx, ty, 0.0])
    np.testing.assert_allclose(geometry.signed_distance(p1, moved),
                               geometry.signed_distance(p0, q), atol=1e-12)


def test_cache_is_memoised_and_accepted_everywhere():
    c1 = geometry.prepare(GASTRIC)
    assert geometry.prepare(GASTRIC) is c1 and geometry.prepare(c1) is c1
    q = GASTRIC.route[1][::50]
    np.testing.assert_array_equal(geometry.signed_distance(c1, q),
                                  geometry.signed_distance(GASTRIC, q))


def test_regression_tapered_tube_was_not_1_lipschitz():
    """Bug (hypothesis): in gastric_3d's 22 -> 27 mm taper, sd changed by 1.9557 mm over a
    1.9531 mm step, because r(s) - rho ignores the cone's slope.  Now the wall distance of
    a cone of slope k is (r(z) - rho) cos(atan k), closed form."""
    p = _problem([{"kind": "straight", "length_mm": 30.0, "end_inner_diameter_mm": 30.0}])
    k = 0.005 / 0.030
    z = np.linspace(0.002, 0.028, 14)
    rho = np.linspace(0.0, 0.009, 14)
    q = np.stack([rho, np.zeros_like(rho), z], axis=1)
    expect = (0.010 + k * z - rho) / math.sqrt(1 + k * k)
    np.testing.assert_allclose(geometry.signed_distance(p, q), expect, atol=1e-15)
    a = np.array([0.05203097, -0.02587057, 0.26494825])
    b = a - np.array([0.001953125, 0.0, 0.0])
    sa, sb = geometry.signed_distance(GASTRIC, np.stack([a, b]))
    assert abs(sa - sb) <= 0.001953125 + 1e-12


def _u_turn_with_ring(inner_diameter_mm=17.0):
    d = {"format": FORMAT, "name": "u", "dim": 2, "bend_mode": "sharp",
         "entry": {"position_mm": [0.0, 0.0], "direction": [0.0, 1.0]},
         "channel": [{"inner_diameter_mm": 20.0, "pieces": [
             {"kind": "straight", "length_mm": 100.0},
             {"kind": "arc", "radius_mm": 40.0, "angle_deg": 180.0, "turn": "right"},
             {"kind": "straight", "length_mm": 100.0}]}],
         "checkpoint": [{"name": "mid", "s_mm": 50.0, "inner_diameter_mm": inner_diameter_mm,
                         "thickness_mm": 3.0}],
         "goal": {"at_end": True, "tolerance_mm": 2.0}}
    return problem_from_dict(d)


def test_regression_ring_plane_blocked_the_return_leg_of_a_u_turn():
    """Bug: a checkpoint ring narrower than its tube was an unbounded annulus, so its
    plane made every other part of the route it crossed material.  In a U-turn (legs
    80 mm apart, 20 mm tube, a 17 mm ring at s = 50 mm on the first leg) the return leg's
    centreline at the ring's height had signed distance -1.5 mm instead of +10 mm."""
    p = _u_turn_with_ring()
    assert len(geometry.prepare(p).rings) == 1
    sd = geometry.signed_distance(p, [[0.080, 0.050, 0.0]])
    assert sd[0] == pytest.approx(0.010, abs=1e-12)


def test_ring_is_a_bounded_annulus_closed_form():
    """The ring is material from its inner radius out to RING_WALL beyond the tube wall;
    in the ring's plane: free radius 8.5 mm, ring material from 8.5 to 12 mm."""
    p = _u_turn_with_ring()
    ring = geometry.prepare(p).rings[0]
    assert ring.outer_radius == pytest.approx(R_TUBE + geometry.RING_WALL, abs=1e-12)
    x = np.array([0.0, 0.004, 0.009, 0.0105, 0.0125, 0.013])
    pts = np.stack([x, np.full_like(x, 0.050), np.zeros_like(x)], axis=1)
    ring_sd = geometry._solid_sdf(ring, pts)
    np.testing.assert_allclose(ring_sd, [0.0085, 0.0045, -0.0005, -0.0015, 0.0005, 0.001],
                               atol=1e-12)
    # with the tube: free inside the ring's bore, material beyond it
    np.testing.assert_allclose(geometry.signed_distance(p, pts),
                               [0.0085, 0.0045, -0.0005, -0.0015, -0.0025, -0.003], atol=1e-12)


def _tapered_problem(angle_deg):
    return _problem([{"kind": "straight", "length_mm": 40.0, "inner_diameter_mm": 20.0,
                      "end_inner_diameter_mm": 16.0},
                     {"kind": "arc", "radius_mm": 40.0, "angle_deg": angle_deg,
                      "direction_deg": 90.0, "end_inner_diameter_mm": 24.0}],
                    diameter=20.0)


@pytest.mark.parametrize("angle_deg", [120.0, 270.0])
def test_casadi_tapered_pieces_match_numpy(angle_deg):
    """Tapered straight and arc pieces (the shipped problems have none): CasADi equals the
    numpy per-piece distance to 1e-12 m wherever the projection falls inside the piece."""
    p = _tapered_problem(angle_deg)
    pieces = geometry.prepare(p).pieces
    assert [pr.kind for pr in pieces] == ["segment", "arc"]
    assert all(pr.r0 != pr.r1 for pr in pieces)
    _assert_casadi_matches_numpy(p, np.linspace(0.02, 0.98, 25), np.random.default_rng(12))


def test_regression_casadi_arc_taper_wrapped_beyond_180_deg():
    """Bug: the CasADi arc parameter was atan2(y, x) / phi, which wraps to a negative angle
    beyond 180 deg, so on a 270 deg arc tapering from 8 to 12 mm radius the centreline
    point at 200 deg got radius 8 mm (clamped t = 0) instead of 10.963 mm."""
    p = _tapered_problem(270.0)
    pr = geometry.prepare(p).pieces[1]
    centre, _, rad = pr.at([200.0 / 270.0])
    assert rad[0] == pytest.approx(0.008 + 200.0 / 270.0 * 0.004, abs=1e-15)
    val = float(_casadi_fn(p, 1)(centre[0])[0])
    cosa = 1.0 / math.sqrt(1.0 + (0.004 / pr.length) ** 2)
    assert val == pytest.approx(rad[0] * cosa, abs=1e-9)


def test_tube_chamber_seam_closed_form():
    """A 20 mm tube (z = 0..100 mm) opening into a sphere chamber (centre z = 120 mm,
    radius 25 mm; the tube wall meets it at z = 120 - sqrt(525) = 97.087 mm).  Union =
    max of the two signed distances, exact at these points (closed forms in mm):
    on the axis at z = 97 the tube wall (10) is nearer than the sphere's far side;
    at rho = 9.9, z = 98 the sphere wall beside the mouth is nearest, 25 - |(9.9, 22)|;
    in material beside the seam (rho = 11, z = 96) the nearest free point is on the tube,
    -(11 - 10) = -1; inside the chamber past the mouth, the sphere alone decides."""
    p = _problem([{"kind": "straight", "length_mm": 100.0}],
                 chambers=[{"shape": "sphere", "center_mm": [0, 0, 120], "radius_mm": 25.0}],
                 goal={"position_mm": [0, 0, 120], "tolerance_mm": 2.0})
    q = np.array([[0.0, 0.0, 0.097], [0.0099, 0.0, 0.098], [0.011, 0.0, 0.096],
                  [0.0, 0.015, 0.125]])
    want = [0.010, 0.025 - math.hypot(0.0099, 0.022), -0.001,
            0.025 - math.hypot(0.015, 0.005)]
    np.testing.assert_allclose(geometry.signed_distance(p, q), want, atol=1e-15)


def test_regression_empty_chain_clearance_raised():
    """Bug: chain_clearance of a single point (no capsules) raised "cannot reshape array of
    size 0"; now it is an empty (0,) array, and mismatched ends are a clear ValueError."""
    assert geometry.chain_clearance(STRAIGHT, np.zeros((1, 3)), 0.0075).shape == (0,)
    assert geometry.segment_clearance(STRAIGHT, np.zeros((0, 3)), np.zeros((0, 3)),
                                      0.0075).shape == (0,)
    assert geometry.signed_distance(STRAIGHT, np.zeros((0, 3))).shape == (0,)
    with pytest.raises(ValueError, match="same shape"):
        geometry.segment_clearance(STRAIGHT, np.zeros((2, 3)), np.zeros((3, 3)), 0.0075)
