"""Parameters of the quasi-static wall-force model (versioned, package data).

The fitted values live in ``planner/data/mechanics_params.json`` (written by
``jsnake calibrate``, see ``docs/calibration.md``); every term and its source is
described in ``docs/mechanics.md``.  All values are SI (N, m, rad, s, kg).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from importlib import resources

from ..errors import BadInputError

PARAMS_FORMAT = "jsnake-mechanics-params/1"

#: Parameters ``jsnake calibrate`` fits (the uncertain ones, docs/mechanics.md).
FITTED = ("k_body", "k_jammed", "fjm_friction_per_rad", "fjm_offset_friction",
          "steer_error", "paper_rig_clearance", "k_tendon", "tendon_max_tension",
          "jammed_lock_fraction")


@dataclass(frozen=True)
class MechanicsParams:
    """Model parameters (SI).  Defaults: the start of ``jsnake calibrate`` (the result of
    an earlier calibration run, rounded); the packaged file holds the fitted values.

    k_body : N m/rad, rotational stiffness of one joint of the bare body (rolling caps,
        membrane, slack tendons); rest shape straight.  Fitted.
    k_jammed : N m/rad, rotational stiffness one jammed FJM adds to each joint it spans
        (rest = the joint angle it was jammed at).  Fitted.
    stiffness_ratio : jammed / released bending stiffness of an FJM itself (Sec. IV-A,
        "3400 %" -> 35).
    jammed_lock_fraction : share of ``k_jammed`` that comes from the jammed FJM locking its
        passage length between the channel outlets (eq. 1, Fig. 5 A: the lengths inside
        the segments are fixed) -- a vented FJM slides freely in its channel, so it keeps
        only ``(1 - jammed_lock_fraction) k_jammed / stiffness_ratio``.  Fitted.
    fjm_channel_play : m, diametral play of an FJM in its channel (4.5 mm channel, 4 mm
        FJM, Sec. II; fixed, not fitted): a rail that enters a segment's channel by only
        ``l`` (m) lets the segment tilt freely by ``(c/2)/l - (c/2)/L`` rad more than a
        full overlap does (``c`` this play, ``L`` the segment length).
    fjm_friction_base : N, sliding friction of one FJM through one straight joint passage.
    fjm_friction_per_rad : N/rad, growth of that friction with the joint bend. Fitted.
    fjm_offset_friction : N/m, friction per metre of FJM passage length (eq. 1) beyond
        its value at the gentle 10 deg bend ("the increased offset introduces additional
        friction", Sec. V-B).  Fitted.
    offset_smoothing : m, smoothing width of the max(0, .) in the offset term.
    steer_error : fraction by which the tendon steering under-bends the head joints
        (achieved = (1 - e) * commanded).  Fitted.
    tendon_coupling : fraction of the tendon tension that acts at the joints it passes
        (1 = a tendon anchored in the tip segment, one tension through every deployed
        joint; fixed, not fitted: the tension of a frictionless tendon is uniform).
    paper_rig_clearance : m, radial width the pathway of the paper's test rig has beyond
        its 20 mm checkpoint rings (problems with a ``[paper]`` table only; 0 = a 20 mm tube
        with flush rings).  The paper gives no drawing: fitted.
    mu_wall : Coulomb friction coefficient body-wall while the body advances (printed
        plastic on plastic ~0.3, assumed; lagged dead loads).
    k_tendon : N/m, axial stiffness of a length-controlled tendon and its drive (tendon,
        pulley, motor; not given in the paper: fitted, start 5e4 N/m = a 0.5 mm steel or
        braided tendon of ~0.3 m).
    k_contact : N/m, penalty stiffness of wall/ring contact.
    contact_smoothing : m, smoothing length of the penalty's positive part.
    segment_mass : kg per segment (used only if the problem enables gravity).
    nt_threshold : N, a mean force below this is reported as no touch (0).
    substeps_per_segment : quasi-static sub-steps per segment of base advance.
    extend_substeps : sub-steps per segment of an FJM extension (the body does not move).
    base_speed, fjm_speed : m/s, advance and extension speeds (time weights of the mean).
    steer_time : s, duration of a tendon steering step.
    switch_time : s, jam/release time (~2 s, Sec. VI).
    version : str; provenance : dict (how and when the values were obtained).
    """

    k_body: float = 0.0002
    k_jammed: float = 1.0
    stiffness_ratio: float = 35.0
    jammed_lock_fraction: float = 0.3
    fjm_channel_play: float = 0.0005
    fjm_friction_base: float = 0.0
    fjm_friction_per_rad: float = 0.543
    fjm_offset_friction: float = 7.45
    offset_smoothing: float = 2e-5
    steer_error: float = 0.1
    tendon_coupling: float = 1.0
    paper_rig_clearance: float = 0.0042
    mu_wall: float = 0.3
    k_tendon: float = 59200.0
    tendon_max_tension: float = 3.0
    k_contact: float = 4000.0
    contact_smoothing: float = 5e-5
    segment_mass: float = 0.0025
    nt_threshold: float = 0.005
    substeps_per_segment: int = 6
    extend_substeps: int = 1
    base_speed: float = 0.005
    fjm_speed: float = 0.005
    steer_time: float = 1.0
    switch_time: float = 2.0
    version: str = "0-default"
    provenance: dict = field(default_factory=dict, compare=False)

    @property
    def k_released(self) -> float:
        """N m/rad, stiffness of a released (vented) FJM per joint: the FJM's own bending
        share of ``k_jammed`` over the 3400 % ratio, ``(1 - lock) k_jammed / ratio``."""
        return (1.0 - self.jammed_lock_fraction) * self.k_jammed / self.stiffness_ratio

    def with_values(self, **kw) -> MechanicsParams:
        return replace(self, **kw)

    def to_json(self) -> dict:
        d = asdict(self)
        d["format"] = PARAMS_FORMAT
        return d

    @classmethod
    def from_json(cls, data: dict, *, file: str = "mechanics params") -> MechanicsParams:
        if not isinstance(data, dict):
            raise BadInputError(f"{file}: expected a JSON object of mechanics parameters.")
        fmt = data.get("format", PARAMS_FORMAT)
        if fmt != PARAMS_FORMAT:
            raise BadInputError(f"{file}: format {fmt!r} is not {PARAMS_FORMAT!r}; "
                                "regenerate it with `jsnake calibrate`.")
        known = {f.name: f for f in fields(cls)}
        kw = {}
        for key, value in data.items():
            if key == "format":
                continue
            if key not in known:
                raise BadInputError(f"{file}: unknown mechanics parameter '{key}'. Known: "
                                    f"{', '.join(sorted(known))}.")
            if key in ("version",):
                kw[key] = str(value)
            elif key == "provenance":
                kw[key] = dict(value)
            elif key in ("substeps_per_segment", "extend_substeps"):
                kw[key] = int(value)
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float)) \
                        or not math.isfinite(value):
                    raise BadInputError(f"{file}: parameter '{key}' is {value!r}, expected a "
                                        "finite number (SI units).")
                kw[key] = float(value)
        lock = kw.get("jammed_lock_fraction", 0.0)
        if not 0.0 <= lock < 1.0:
            raise BadInputError(f"{file}: parameter 'jammed_lock_fraction' is {lock!r}, expected "
                                "0 <= value < 1 (the share of k_jammed a vented FJM loses).")
        for key in ("tendon_max_tension", "k_jammed", "stiffness_ratio"):
            if key in kw and not kw[key] > 0.0:
                raise BadInputError(f"{file}: parameter '{key}' is {kw[key]!r}, expected a "
                                    "positive number (SI units).")
        return cls(**kw)


def default_params_path():
    """The packaged parameter file (``planner/data/mechanics_params.json``)."""
    return resources.files("planner").joinpath("data/mechanics_params.json")


def load_params(path=None) -> MechanicsParams:
    """Load the versioned parameters (default: the packaged, calibrated file).

    Falls back to the built-in defaults (version "0-default") if the packaged
    file does not exist yet; a given ``path`` that is missing or malformed raises
    :class:`~planner.errors.BadInputError`.
    """
    if path is None:
        res = default_params_path()
        if not res.is_file():
            return MechanicsParams()
        return MechanicsParams.from_json(json.loads(res.read_text()), file=str(res))
    try:
        with open(path) as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise BadInputError(f"{path}: mechanics parameter file not found.") from None
    except json.JSONDecodeError as exc:
        raise BadInputError(f"{path}: not valid JSON ({exc}).") from None
    return MechanicsParams.from_json(data, file=str(path))
