"""File helpers shared by the CLI edges: atomic writes and early checks of user paths.

Writes go to a temporary file in the target's directory, then ``os.replace`` (so a
reader never sees half a file and a failed write leaves the old file untouched).
The ``check_*`` helpers turn a bad path into a one-paragraph
:class:`~planner.errors.BadInputError` naming the flag and the path *before* any
expensive work starts.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from pathlib import Path

from .errors import BadInputError

__all__ = ["atomic_path", "file_mode", "atomic_write_bytes", "atomic_write_text",
           "atomic_write_json", "check_output_file", "check_output_dir", "check_input_file",
           "non_finite_field", "sniff_kind"]


def file_mode() -> int:
    """The mode a plain ``open(path, 'w')`` gives a new file (0666 minus the umask)."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path, *, suffix: str = ".tmp"):
    """Context manager for writers that want a file *name* (matplotlib, Pillow).

    Yields a fresh temporary path in ``path``'s folder (created if missing); when the
    block ends normally the temporary file gets the ordinary file mode and is renamed
    onto ``path``; on any exception (Ctrl-C included) it is removed and an existing
    ``path`` is left as it was.
    """
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    directory.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=directory)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, file_mode())       # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_path`, fsync'd before the
    rename).  Returns the Path."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    return Path(path)


def atomic_write_text(path, text: str) -> Path:
    """:func:`atomic_write_bytes` of ``text`` encoded as UTF-8."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path, data, *, indent: int = 2) -> Path:
    """:func:`atomic_write_text` of ``json.dumps(data)`` (NaN/inf refused: ValueError)."""
    return atomic_write_text(path, json.dumps(data, indent=indent, allow_nan=False) + "\n")


def _parent_problem(parent: Path) -> str | None:
    """Why files cannot be created in ``parent`` (None if they can, or it can be made)."""
    p = parent
    while not p.exists():           # the first existing ancestor decides
        if p == p.parent:
            return None
        p = p.parent
    if not p.is_dir():
        return f"'{p}' is a file, not a folder"
    if not os.access(p, os.W_OK | os.X_OK):
        return f"the folder '{p}' is not writable"
    return None


def check_output_file(path, flag: str, *, suffixes: tuple[str, ...] | None = None,
                      what: str = "file") -> Path:
    """Check an output file path before any work: the right suffix, not a folder, in a
    folder that exists or can be created and is writable.  Raises BadInputError naming
    ``flag`` (e.g. ``"-o"``) and the path; returns the Path."""
    path = Path(path)
    if suffixes and path.suffix.lower() not in suffixes:
        raise BadInputError(f"{flag} {path}: the {what} must end in "
                            f"{', '.join(suffixes[:-1])}{' or ' if len(suffixes) > 1 else ''}"
                            f"{suffixes[-1]}; give a file name such as "
                            f"'{path.stem or 'out'}{suffixes[0]}'.")
    if path.is_dir():
        raise BadInputError(f"{flag} {path}: is a folder; give a file name inside it, "
                            f"e.g. {flag} {path / ('out' + (suffixes or ('',))[0])}.")
    why = _parent_problem(path.parent if str(path.parent) else Path("."))
    if why:
        raise BadInputError(f"{flag} {path}: cannot write the {what} there: {why}. "
                            f"Choose another {flag} path.")
    return path


def check_output_dir(path, flag: str) -> Path:
    """Check an output folder before any work: not a file, and creatable/writable."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise BadInputError(f"{flag} {path}: is a file, not a folder; give a folder "
                            f"(it is created if missing), e.g. {flag} {path.with_suffix('')}"
                            f"{'-out' if not path.suffix else ''}.")
    why = _parent_problem(path)
    if why:
        raise BadInputError(f"{flag} {path}: cannot create outputs there: {why}. "
                            f"Choose another {flag} folder.")
    return path


def check_input_file(path, what: str, *, hint: str = "", error=BadInputError,
                     text: bool = True) -> Path:
    """Check that an input file exists, is a regular, readable file and (``text``) is
    UTF-8 text; raises ``error`` (a BadInputError class, called with the message and
    ``file=``) naming ``what`` (e.g. "plan file") and the path.  ``hint`` (what to do)
    is appended to the message.  Returns the Path."""
    path = Path(path)
    tail = f" {hint}" if hint else ""
    if not path.exists():
        raise error(f"{what} '{path}' does not exist.{tail}", file=str(path))
    if path.is_dir():
        raise error(f"{what} '{path}' is a folder, not a file; give the file "
                    f"inside it.{tail}", file=str(path))
    try:
        head = path.read_bytes() if text else b""
    except OSError as exc:
        raise error(f"{what} '{path}' cannot be read ({exc.strerror}); check its "
                    "permissions.", file=str(path)) from None
    if text:
        try:
            head.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise error(f"{what} '{path}' is not a text (UTF-8) file (byte {exc.start} is "
                        f"0x{head[exc.start]:02x}): it is binary or corrupt.{tail}",
                        file=str(path)) from None
    return path


def json_safe(o):
    """JSON-safe copy of ``o`` for strict JSON output: dict keys -> str, tuples -> lists,
    numpy arrays and scalars -> Python, NaN/inf -> None."""
    import numpy as np

    if isinstance(o, dict):
        return {str(k): json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    if isinstance(o, np.ndarray):
        return json_safe(o.tolist())
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def non_finite_field(data, prefix: str = "") -> str | None:
    """The dotted path of the first NaN/inf number in a JSON-like value, or None."""
    if isinstance(data, float) and not math.isfinite(data):
        return prefix or "(top level)"
    if isinstance(data, dict):
        for k, v in data.items():
            f = non_finite_field(v, f"{prefix}.{k}" if prefix else str(k))
            if f:
                return f
    elif isinstance(data, list):
        for i, v in enumerate(data):
            f = non_finite_field(v, f"{prefix}[{i}]")
            if f:
                return f
    return None


def sniff_kind(path) -> str | None:
    """'plan', 'problem' or None: what kind of jsnake file ``path`` looks like, from its
    first 4 KiB (the ``format`` string), so that a plan given where a problem is expected
    (or the reverse) is named as such.  Never raises."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096).decode("utf-8", "replace")
    except OSError:
        return None
    if "jsnake-plan/" in head:
        return "plan"
    if "jsnake-problem/" in head:
        return "problem"
    return None
