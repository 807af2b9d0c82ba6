"""Environment switches (``JSNAKE_*``), read with one rule (README, "Environment switches")."""

from __future__ import annotations

import os

_OFF = ("", "0", "false", "no", "off")


def env_flag(name: str) -> bool:
    """True if environment variable ``name`` is set to something other than "", "0",
    "false", "no" or "off" (case-insensitive)."""
    return os.environ.get(name, "").strip().lower() not in _OFF


def env_int(name: str, default: int) -> int:
    """The non-negative integer in environment variable ``name``, else ``default``."""
    v = os.environ.get(name, "").strip()
    return int(v) if v.isdigit() else default
