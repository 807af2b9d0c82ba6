"""Append-only, fsync'd JSONL execution journal.

One JSON object per line, each written with a single ``write`` (a killed host
loses nothing: the line is in the page cache), and fsync'd: an ``intent`` is on
disk before its command is sent (the driver syncs each batch of intents once,
then sends them); ``ack``/``done``/``sensors`` lines are synced with the next
batch or record that syncs (after a power loss the board's ``last_done_id``
restores any lost ``done``).  A torn last line is ignored on reading; before a
resumed host appends, :meth:`Journal.open_existing` ends a torn line with a newline
and a ``torn`` record, so new records never fuse with it.  Records:

``header``  format, run_id, schedule_sha256, n (commands), port, created
``boot``    boot_id, firmware, protocol (every time the driver (re)identifies)
``intent``  index (schedule index, or null for a host-internal command such as the
            initial Home or a vacuum restore), id (command id), boot_id, op (command JSON)
            -- written BEFORE the command is sent
``ack``     index, id, boot_id  (the board accepted it into its queue)
``done``    index, id, boot_id  (the board reported it complete)
``resync``  last_done_id, next_id, boot_id, reason  (ids above last_done_id are void)
``fault``   reason, message ; ``end`` status ('completed')
``torn``    (no fields) the line before it is a torn write, skipped on reading

:func:`replay` folds a journal into what resume needs: which schedule
indices are done, the id -> index map of live ids, the run id and the last
boot id.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field

from .errors import JournalError

FORMAT = "jsnake-journal/1"


def schedule_sha256(schedule_json: list) -> str:
    """Hash of a schedule's canonical JSON (ties a journal to its schedule)."""
    raw = json.dumps(schedule_json, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(raw).hexdigest()


class Journal:
    """An open journal file (append mode).  Use :meth:`create` or :meth:`open_existing`."""

    def __init__(self, path: str, fd: int):
        self.path = path
        self._fd = fd

    @classmethod
    def create(cls, path: str, *, run_id: int, schedule_sha: str, n: int, port: str) -> Journal:
        """Start a new journal; refuses to overwrite an existing file or a folder."""
        if os.path.isdir(path):
            raise JournalError(f"journal {path} is a folder, not a journal file: give a file "
                               f"name inside it, e.g. --journal {os.path.join(path, 'run.jsonl')}.")
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        except FileExistsError as exc:
            raise JournalError(
                f"journal {path} already exists: pass --resume to continue that execution, "
                "or choose another --journal file.") from exc
        except OSError as exc:
            raise JournalError(f"cannot create journal {path}: {exc.strerror}.") from exc
        j = cls(path, fd)
        j.append("header", format=FORMAT, run_id=run_id, schedule_sha256=schedule_sha, n=n,
                 port=port, created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        return j

    @classmethod
    def open_existing(cls, path: str) -> Journal:
        """Open for appending.  A torn last line (no final newline: the host died inside
        a write) is closed with a newline and marked by a ``torn`` record, so records
        appended now never fuse with it and :func:`read_records` skips exactly it."""
        if os.path.isdir(path):
            raise JournalError(f"journal {path} is a folder, not a journal file: pass the "
                               "journal file of the execution to continue with --journal.")
        try:
            fd = os.open(path, os.O_WRONLY | os.O_APPEND)
            size = os.fstat(fd).st_size
            torn = False
            if size:
                with open(path, "rb") as f:
                    f.seek(size - 1)
                    torn = f.read(1) != b"\n"
        except OSError as exc:
            raise JournalError(f"cannot open journal {path} for --resume: {exc.strerror}.") \
                from exc
        j = cls(path, fd)
        if torn:
            os.write(fd, b"\n")
            j.append("torn")
        return j

    def append(self, rtype: str, sync: bool = True, **fields) -> None:
        """Append one record (one ``write``, so a killed host never leaves half a line
        behind in the page cache) and, with ``sync``, fsync the file."""
        rec = {"type": rtype, "t": round(time.time(), 6), **fields}
        line = (json.dumps(rec, separators=(",", ":")) + "\n").encode()
        os.write(self._fd, line)
        if sync:
            os.fsync(self._fd)

    def sync(self) -> None:
        """fsync everything appended so far."""
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _is_torn_marker(line: bytes) -> bool:
    try:
        rec = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError):
        return False
    return isinstance(rec, dict) and rec.get("type") == "torn"


def _json_type(v) -> str:
    """The JSON name of a decoded value's type ('array', 'string', ...)."""
    return {list: "array", str: "string", bool: "boolean", int: "number", float: "number",
            type(None): "null"}.get(type(v), type(v).__name__)


def read_records(path: str) -> list[dict]:
    """All complete records of a journal (a torn last line is skipped)."""
    try:
        with open(path, "rb") as f:
            lines = f.read().split(b"\n")
    except OSError as exc:
        raise JournalError(f"cannot read journal {path}: {exc.strerror}.") from exc
    out = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            if i >= len(lines) - 2:       # torn final write
                break
            if _is_torn_marker(lines[i + 1]):
                continue                  # torn write closed by Journal.open_existing
            raise JournalError(f"journal {path} line {i + 1} is not JSON ({exc}); the file "
                               "is damaged or not a journal: start a new execution with "
                               "another --journal file.") from exc
        if not isinstance(rec, dict):
            raise JournalError(f"journal {path} line {i + 1}: record {len(out) + 1} is not a "
                               f"JSON object (it is a JSON {_json_type(rec)}); the file is "
                               "damaged or not a jsnake journal: start a new execution with "
                               "another --journal file.")
        out.append(rec)
    if not out or out[0].get("type") != "header" or out[0].get("format") != FORMAT:
        raise JournalError(f"{path} is not a {FORMAT} journal (no header line).")
    return out


@dataclass
class ReplayState:
    """What a journal says about an execution."""

    run_id: int
    schedule_sha256: str
    n: int
    done: set[int] = field(default_factory=set)
    id_to_index: dict[int, int | None] = field(default_factory=dict)
    last_boot_id: int | None = None
    completed: bool = False
    intents: dict[int, int] = field(default_factory=dict)   # index -> times intended

    def next_index(self) -> int:
        i = 0
        while i in self.done:
            i += 1
        return i


def replay(path: str) -> ReplayState:
    """Fold a journal (see the module docstring)."""
    recs = read_records(path)
    h = recs[0]
    st = ReplayState(int(h["run_id"]), str(h["schedule_sha256"]), int(h["n"]))
    for r in recs[1:]:
        t = r.get("type")
        if t == "boot":
            st.last_boot_id = r["boot_id"]
        elif t == "intent":
            st.id_to_index[r["id"]] = r["index"]
            if r["index"] is not None:
                st.intents[r["index"]] = st.intents.get(r["index"], 0) + 1
        elif t == "done":
            if r["index"] is not None:
                st.done.add(r["index"])
        elif t == "resync":
            d = r["last_done_id"]
            st.id_to_index = {k: v for k, v in st.id_to_index.items() if k <= d}
        elif t == "end" and r.get("status") == "completed":
            st.completed = True
    return st
