"""RobotSpec: prototype defaults (docs/conventions.md derivation), file round trip, validation."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.errors import ProblemFileError
from planner.robot import PROTOTYPE, RobotSpec


def test_prototype_matches_paper_section_2():
    # Sec. II: 12 segments, 15 mm diameter, 15 mm long, 180 mm in all; 4 + 4 channels.
    assert PROTOTYPE.segment_count == 12
    assert PROTOTYPE.segment_length == pytest.approx(0.015, abs=1e-15)
    assert PROTOTYPE.diameter == pytest.approx(0.015, abs=1e-15)
    assert PROTOTYPE.length == pytest.approx(0.180, abs=1e-12)
    assert PROTOTYPE.tendon_count == 4 and PROTOTYPE.fjm_count == 4
    # Sec. V-B: 10 deg standard, 15 deg maximum bend.
    assert math.degrees(PROTOTYPE.bend_limit_gentle) == pytest.approx(10.0, abs=1e-12)
    assert math.degrees(PROTOTYPE.bend_limit_max) == pytest.approx(15.0, abs=1e-12)


def test_derived_cap_geometry():
    # docs/conventions.md: contact at the tendon outlet at 15 deg -> alpha = 7.5 deg; the rolling
    # contact point sits at polar angle theta/2, so r sin(theta_max/2) = tendon radial offset.
    r = PROTOTYPE.cap_radius
    assert math.degrees(PROTOTYPE.tendon_polar) == pytest.approx(7.5, abs=1e-12)
    assert math.degrees(PROTOTYPE.fjm_polar) == pytest.approx(5.0, abs=1e-12)
    assert PROTOTYPE.tendon_radial == pytest.approx(0.006, abs=1e-15)
    assert r * math.sin(0.5 * PROTOTYPE.bend_limit_max) == pytest.approx(0.006, abs=1e-15)
    assert r == pytest.approx(0.0459678, abs=1e-7)
    # Every channel inside the 7.5 mm outer radius, FJM channels clear of each other.
    assert PROTOTYPE.fjm_radial + PROTOTYPE.fjm_channel_diameter / 2 < PROTOTYPE.radius
    assert PROTOTYPE.fjm_radial * math.sqrt(2) > PROTOTYPE.fjm_channel_diameter


def test_mm_dict_round_trip_is_exact_for_prototype():
    assert RobotSpec.from_mm_dict(PROTOTYPE.to_mm_dict()) == PROTOTYPE


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 300), seg=st.floats(5.0, 40.0), r=st.floats(40.0, 53.0))
def test_mm_dict_round_trip_random(n, seg, r):
    spec = RobotSpec.from_mm_dict({"segment_count": n, "segment_length_mm": seg,
                                   "cap_radius_mm": r})
    back = RobotSpec.from_mm_dict(spec.to_mm_dict())
    assert back.segment_count == n
    assert back.segment_length == pytest.approx(seg / 1000, rel=1e-12)
    assert back.cap_radius == pytest.approx(r / 1000, rel=1e-12)


def test_unknown_key_names_field():
    with pytest.raises(ProblemFileError) as e:
        RobotSpec.from_mm_dict({"segment_lenght_mm": 15}, file="p.toml")
    assert e.value.field == "robot.segment_lenght_mm"
    assert "p.toml" in e.value.message and "segment_length_mm" in e.value.message


@pytest.mark.parametrize("data, field", [
    ({"segment_count": 2.5}, "robot.segment_count"),
    ({"segment_count": True}, "robot.segment_count"),
    ({"diameter_mm": "15"}, "robot.diameter_mm"),
    ({"diameter_mm": -15}, "robot.diameter_mm"),
    ({"bend_limit_max_deg": 45}, "robot.bend_limit_max_deg"),
    ({"bend_limit_gentle_deg": 20}, "robot.bend_limit_gentle_deg"),
    ({"cap_radius_mm": 80}, "robot.cap_radius_mm"),
    ({"fjm_diameter_mm": 5}, "robot.fjm_diameter_mm"),
    ({"fjm_azimuths_deg": [45, "x"]}, "robot.fjm_azimuths_deg"),
])
def test_bad_values_name_field(data, field):
    with pytest.raises(ProblemFileError) as e:
        RobotSpec.from_mm_dict(data, file="bad.toml")
    assert e.value.field == field
    assert "expected" in e.value.message


def test_bend_limit_by_mode():
    assert PROTOTYPE.bend_limit("gentle") == PROTOTYPE.bend_limit_gentle
    assert PROTOTYPE.bend_limit("sharp") == PROTOTYPE.bend_limit_max
    with pytest.raises(ValueError):
        PROTOTYPE.bend_limit("medium")


@pytest.mark.parametrize("data, field, fragment", [
    ({"fjm_azimuths_deg": [45, float("nan"), 225, 315]}, "robot.fjm_azimuths_deg",
     "finite numbers"),
    ({"tendon_azimuths_deg": [0, float("inf")]}, "robot.tendon_azimuths_deg", "finite numbers"),
    ({"cap_radius_mm": 10 ** 400}, "robot.cap_radius_mm", "an integer of 401 digits"),
    ({"tendon_azimuths_deg": [0, 10 ** 400]}, "robot.tendon_azimuths_deg", "finite numbers"),
    ({"segment_count": 10 ** 400}, "robot.segment_count", "an integer of 401 digits"),
    ({"segment_count": 0}, "robot.segment_count", "between 1 and 1000000"),
])
def test_regression_non_finite_and_huge_values(data, field, fragment):
    """Bugs: NaN/inf channel azimuths were accepted (only their type was checked), and a
    400-digit integer raised OverflowError in math.isfinite (a traceback)."""
    with pytest.raises(ProblemFileError) as e:
        RobotSpec.from_mm_dict(data, file="bad.toml")
    assert e.value.field == field
    assert fragment in e.value.message and len(e.value.message) < 300
