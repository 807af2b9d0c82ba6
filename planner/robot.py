"""The robot spec: a frozen description of a JammingSnake-type FTL robot.

Defaults are the paper's prototype (Sec. II): 12 segments of 15 mm length and
15 mm diameter, 4 tendon channels (1 mm) and 4 FJM channels (4.5 mm) at 90 deg
intervals, 10 deg standard and 15 deg maximum joint bend.  The paper gives no
numbers for the cap radius r and the outlet polar angles alpha (tendon) and
beta (FJM); their derivation is in ``docs/conventions.md`` ("Deriving r, alpha
and beta"): alpha = 15/2 deg, beta = 10/2 deg, r = rho_t / sin(alpha) with the
tendon channel centre at rho_t = 6 mm from the axis.

All fields are SI (m, rad).  ``to_mm_dict`` / ``from_mm_dict`` are the file
edge (mm, deg), used by problem files (``[robot]``) and plan files (``robot``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

from . import units
from .errors import ProblemFileError

_DEG = math.pi / 180.0
#: Tendon channel centre distance from the segment axis (m): 7.5 mm outer
#: radius minus a 0.5 mm channel radius minus a 1 mm wall.
DEFAULT_TENDON_RADIAL_M = 0.006
DEFAULT_ALPHA_RAD = 7.5 * _DEG
DEFAULT_BETA_RAD = 5.0 * _DEG


@dataclass(frozen=True)
class RobotSpec:
    """Geometry and limits of the robot (SI units).

    Attributes
    ----------
    segment_count : number of rigid segments (12).
    segment_length : pole-to-pole length of one segment, m (0.015).
    diameter : outer diameter of a segment, m (0.015).
    cap_radius : radius r of the spherical end caps that roll on each other, m.
    tendon_polar : alpha, polar angle of the tendon outlets on the cap, rad.
    fjm_polar : beta, polar angle of the FJM channel outlets on the cap, rad.
    tendon_azimuths : azimuth of each tendon channel in the segment frame, rad
        (measured from the frame's e1 axis about e3, the segment axis).
    fjm_azimuths : azimuth of each FJM channel, rad (FJM k is index k-1).
    tendon_channel_diameter, fjm_channel_diameter : m.
    fjm_diameter : outer diameter of an FJM, m (4 mm, the 4 mm inner diameter
        modules of the authors' earlier study fit the 4.5 mm channels).
    bend_limit_gentle : standard ("gentle") joint bend, rad (10 deg).
    bend_limit_max : maximum ("sharp") joint bend, rad (15 deg).  The hardware
        layer never commands more than this.
    jam_switch_time : time to jam or release an FJM, s (about 2 s, Sec. VI).
    stiffness_ratio : jammed / released FJM bending stiffness (3400 % variation,
        i.e. about 35x, Sec. IV-A).
    """

    segment_count: int = 12
    segment_length: float = 0.015
    diameter: float = 0.015
    cap_radius: float = DEFAULT_TENDON_RADIAL_M / math.sin(DEFAULT_ALPHA_RAD)
    tendon_polar: float = DEFAULT_ALPHA_RAD
    fjm_polar: float = DEFAULT_BETA_RAD
    tendon_azimuths: tuple[float, ...] = (0.0, 0.5 * math.pi, math.pi, 1.5 * math.pi)
    fjm_azimuths: tuple[float, ...] = (0.25 * math.pi, 0.75 * math.pi, 1.25 * math.pi,
                                       1.75 * math.pi)
    tendon_channel_diameter: float = 0.001
    fjm_channel_diameter: float = 0.0045
    fjm_diameter: float = 0.004
    bend_limit_gentle: float = 10.0 * _DEG
    bend_limit_max: float = 15.0 * _DEG
    jam_switch_time: float = 2.0
    stiffness_ratio: float = 35.0

    # ---- derived quantities -------------------------------------------------
    @property
    def radius(self) -> float:
        """Outer radius of the body, m."""
        return 0.5 * self.diameter

    @property
    def length(self) -> float:
        """Straight length of the whole robot, m."""
        return self.segment_count * self.segment_length

    @property
    def fjm_count(self) -> int:
        return len(self.fjm_azimuths)

    @property
    def tendon_count(self) -> int:
        return len(self.tendon_azimuths)

    @property
    def tendon_radial(self) -> float:
        """Distance of a tendon outlet from the segment axis, m (r sin alpha)."""
        return self.cap_radius * math.sin(self.tendon_polar)

    @property
    def fjm_radial(self) -> float:
        """Distance of an FJM channel centre from the segment axis, m (r sin beta)."""
        return self.cap_radius * math.sin(self.fjm_polar)

    def bend_limit(self, mode: str) -> float:
        """Joint bend limit in rad for ``mode`` 'gentle' (10 deg) or 'sharp' (15 deg)."""
        if mode == "gentle":
            return self.bend_limit_gentle
        if mode == "sharp":
            return self.bend_limit_max
        raise ValueError(f"bend mode must be 'gentle' or 'sharp', not {mode!r}")

    def with_segments(self, n: int) -> RobotSpec:
        """A copy with ``n`` segments (for long paths and benchmarks)."""
        return replace(self, segment_count=int(n))

    # ---- file edge (mm, deg) -----------------------------------------------
    def to_mm_dict(self) -> dict:
        """Every parameter in file units (mm, deg) with unit-suffixed keys."""
        out = {}
        for f in fields(self):
            key, kind = _FILE_KEYS[f.name]
            out[key] = _to_file(getattr(self, f.name), kind)
        return out

    @classmethod
    def from_mm_dict(cls, data: dict, *, file: str | None = None,
                     prefix: str = "robot") -> RobotSpec:
        """Build a spec from file units, starting from the prototype defaults.

        Unknown keys and wrong types raise :class:`ProblemFileError` naming
        ``file`` and the field path ``prefix.key``.
        """
        by_key = {key: (name, kind) for name, (key, kind) in _FILE_KEYS.items()}
        kwargs = {}
        for key, value in data.items():
            if key not in by_key:
                raise ProblemFileError(
                    f"{file or 'input'}: unknown field '{prefix}.{key}'. Known robot fields: "
                    f"{', '.join(sorted(by_key))}.", file=file, field=f"{prefix}.{key}")
            name, kind = by_key[key]
            kwargs[name] = _from_file(value, kind, file=file, field=f"{prefix}.{key}")
        spec = cls(**kwargs)
        spec.validate(file=file, prefix=prefix)
        return spec

    def validate(self, *, file: str | None = None, prefix: str = "robot") -> None:
        """Check physical consistency; raise :class:`ProblemFileError` if broken."""
        def bad(key, found, expected):
            raise ProblemFileError(
                f"{file or 'input'}: field '{prefix}.{key}' is {found}, expected {expected}.",
                file=file, field=f"{prefix}.{key}")
        if self.segment_count < 1:
            bad("segment_count", self.segment_count, "an integer >= 1")
        for name in ("segment_length", "diameter", "cap_radius", "tendon_channel_diameter",
                     "fjm_channel_diameter", "fjm_diameter", "jam_switch_time"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                key, kind = _FILE_KEYS[name]
                bad(key, _to_file(v, kind), "a positive number")
        if not 0 < self.bend_limit_max <= 30 * _DEG:
            bad("bend_limit_max_deg", round(units.rad_to_deg(self.bend_limit_max), 6),
                "a bend limit between 0 and 30 deg")
        if not 0 < self.bend_limit_gentle <= self.bend_limit_max:
            bad("bend_limit_gentle_deg", round(units.rad_to_deg(self.bend_limit_gentle), 6),
                f"between 0 and bend_limit_max_deg ({units.rad_to_deg(self.bend_limit_max):g} deg)")
        if not 0 < self.tendon_polar < 0.5 * math.pi:
            bad("tendon_polar_deg", units.rad_to_deg(self.tendon_polar), "between 0 and 90 deg")
        if not 0 < self.fjm_polar < 0.5 * math.pi:
            bad("fjm_polar_deg", units.rad_to_deg(self.fjm_polar), "between 0 and 90 deg")
        if self.tendon_radial + 0.5 * self.tendon_channel_diameter > self.radius:
            bad("cap_radius_mm", round(units.m_to_mm(self.cap_radius), 6),
                "small enough that the tendon channels (r sin alpha) lie inside the body")
        if self.fjm_radial + 0.5 * self.fjm_channel_diameter > self.radius:
            bad("fjm_polar_deg", round(units.rad_to_deg(self.fjm_polar), 6),
                "small enough that the FJM channels (r sin beta + channel radius) lie inside "
                "the body")
        if self.cap_radius * math.sin(0.5 * self.bend_limit_max) > self.radius:
            bad("cap_radius_mm", round(units.m_to_mm(self.cap_radius), 6),
                "small enough that the rolling contact at the maximum bend (r sin(theta/2)) "
                "stays on the cap")
        if self.fjm_diameter > self.fjm_channel_diameter:
            bad("fjm_diameter_mm", units.m_to_mm(self.fjm_diameter),
                "no larger than the FJM channel diameter")
        if len(self.fjm_azimuths) < 1 or len(self.tendon_azimuths) < 1:
            bad("fjm_azimuths_deg", list(self.fjm_azimuths), "at least one azimuth")
        if self.stiffness_ratio < 1:
            bad("stiffness_ratio", self.stiffness_ratio, "a number >= 1")

    def as_si_dict(self) -> dict:
        return asdict(self)


# field name -> (file key, kind); kinds: int, m (mm in files), rad (deg), rads, s, ratio
_FILE_KEYS: dict[str, tuple[str, str]] = {
    "segment_count": ("segment_count", "int"),
    "segment_length": ("segment_length_mm", "m"),
    "diameter": ("diameter_mm", "m"),
    "cap_radius": ("cap_radius_mm", "m"),
    "tendon_polar": ("tendon_polar_deg", "rad"),
    "fjm_polar": ("fjm_polar_deg", "rad"),
    "tendon_azimuths": ("tendon_azimuths_deg", "rads"),
    "fjm_azimuths": ("fjm_azimuths_deg", "rads"),
    "tendon_channel_diameter": ("tendon_channel_diameter_mm", "m"),
    "fjm_channel_diameter": ("fjm_channel_diameter_mm", "m"),
    "fjm_diameter": ("fjm_diameter_mm", "m"),
    "bend_limit_gentle": ("bend_limit_gentle_deg", "rad"),
    "bend_limit_max": ("bend_limit_max_deg", "rad"),
    "jam_switch_time": ("jam_switch_time_s", "s"),
    "stiffness_ratio": ("stiffness_ratio", "ratio"),
}


def _to_file(v, kind):
    if kind == "m":
        return float(units.m_to_mm(v))
    if kind == "rad":
        return float(units.rad_to_deg(v))
    if kind == "rads":
        return [float(units.rad_to_deg(x)) for x in v]
    if kind == "int":
        return int(v)
    return float(v)


def _is_number(v) -> bool:
    """True for a finite int or float (not a bool).  Guards ``math.isfinite`` against
    TOML integers too large for a float (``1000...0`` with 400 digits raised
    OverflowError, a traceback instead of a message)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _show(v) -> str:
    """A short description of a value found in a file: repr (truncated to 60 characters)
    and its TOML type name, e.g. ``'15' (string)``."""
    tname = {"dict": "table", "list": "array", "str": "string", "int": "integer",
             "float": "float", "bool": "boolean"}.get(type(v).__name__, type(v).__name__)
    if isinstance(v, dict):
        text = "{" + ", ".join(map(str, list(v)[:4])) + (", ..." if len(v) > 4 else "") + "}"
    elif isinstance(v, int) and not isinstance(v, bool) and abs(v) > 10 ** 15:
        text = f"{float(v):.3e}" if _is_number(v) else f"an integer of {len(str(abs(v)))} digits"
    else:
        text = repr(v)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{text} ({tname})"


def _from_file(v, kind, *, file, field):
    def bad(expected):
        raise ProblemFileError(
            f"{file or 'input'}: field '{field}' is {_show(v)}, expected {expected}. "
            "See docs/conventions.md for what each robot parameter means.",
            file=file, field=field)
    if kind == "int":
        if isinstance(v, bool) or not isinstance(v, int):
            bad("an integer")
        if not 0 < v <= 10 ** 6:
            bad("an integer between 1 and 1000000")
        return v
    if kind == "rads":
        if not isinstance(v, list) or not all(_is_number(x) for x in v):
            bad("a list of finite numbers (degrees)")
        return tuple(units.deg_to_rad(float(x)) for x in v)
    if not _is_number(v):
        bad("a finite number")
    if kind == "m":
        return units.mm_to_m(float(v))
    if kind == "rad":
        return units.deg_to_rad(float(v))
    return float(v)


PROTOTYPE = RobotSpec()
