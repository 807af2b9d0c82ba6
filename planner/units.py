"""Unit conversions between the SI core and the mm/deg/mN edges.

Everything inside the planner is SI (m, rad, N, s).  Files, the CLI and plots
speak mm, degrees and mN.  Convert only at those edges, and only with these
helpers, so that a grep for ``units.`` finds every crossing.
"""

from __future__ import annotations

import math

import numpy as np

MM_PER_M = 1000.0
MN_PER_N = 1000.0


def _scale(x, k, divide=False):
    """``x * k`` (or ``x / k``) for Python scalars (stays a float) or array-likes (a float
    ndarray).  Dividing by 1000 rather than multiplying by 0.001 keeps mm -> m -> mm exact."""
    if not isinstance(x, (int, float)):
        x = np.asarray(x, dtype=float)
    return x / k if divide else x * k


def mm_to_m(x):
    """Millimetres -> metres (scalars or numpy arrays)."""
    return _scale(x, MM_PER_M, divide=True)


def m_to_mm(x):
    """Metres -> millimetres (scalars or numpy arrays)."""
    return _scale(x, MM_PER_M)


def deg_to_rad(x):
    """Degrees -> radians (scalars or numpy arrays)."""
    return np.deg2rad(x) if not isinstance(x, (int, float)) else math.radians(x)


def rad_to_deg(x):
    """Radians -> degrees (scalars or numpy arrays)."""
    return np.rad2deg(x) if not isinstance(x, (int, float)) else math.degrees(x)


def n_to_mn(x):
    """Newtons -> millinewtons (scalars or numpy arrays)."""
    return _scale(x, MN_PER_N)


def mn_to_n(x):
    """Millinewtons -> newtons (scalars or numpy arrays)."""
    return _scale(x, MN_PER_N, divide=True)
