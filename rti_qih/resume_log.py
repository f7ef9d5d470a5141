"""Append-only result file of a long computation over numbered points: the ``--resume FILE`` of
``rti-qih region``.

Format (JSON Lines): line 1 is the header, a JSON object that identifies the computation (the
caller's problem and grid); every further line is one finished point, a JSON object with at least
the key ``"i"`` (the point's index, 0 <= i < header["points"]).  Records are appended as results
arrive, each written whole and flushed to the operating system at once, so a process killed at
any moment (SIGKILL included) leaves every recorded point in the file; only a record whose write
was cut short is lost: a last line without its newline is removed when the file is opened again
(the one change to existing bytes), and that point is computed again.

Opening a file whose header differs from the caller's raises ValueError naming what differs, so
results of another problem or grid are never mixed in.
"""
from __future__ import annotations

import json
import os
from pathlib import Path


class ResumeLog:
    """The result file at ``path`` for the computation described by ``header`` (a JSON-ready dict
    with an int ``"points"``).  ``done`` maps each recorded index to its record (dict).  Use as a
    context manager; :meth:`record` appends one point."""

    def __init__(self, path, header: dict):
        self.path = Path(path)
        self.header = json.loads(json.dumps(header))  # the form it takes in the file
        self.points = int(self.header["points"])
        self.done: dict[int, dict] = {}
        self._file = None
        if not self.path.parent.is_dir():
            raise ValueError(f"resume: directory {str(self.path.parent)!r} does not exist")
        try:
            data = self.path.read_bytes() if self.path.exists() else b""
        except OSError as exc:
            raise ValueError(f"resume: cannot read {str(self.path)!r}: {exc.strerror or exc}") from None
        complete = data[: data.rfind(b"\n") + 1]
        lines = complete.decode("utf-8", errors="replace").splitlines()
        if lines:
            self._check_header(lines[0])
            for k, line in enumerate(lines[1:], start=2):
                self._read_record(line, k)
        try:
            if len(complete) < len(data):  # a record cut short by a kill: removed, computed again
                os.truncate(self.path, len(complete))
            self._file = open(self.path, "a", encoding="utf-8")
        except OSError as exc:
            raise ValueError(f"resume: cannot write {str(self.path)!r}: {exc.strerror or exc}") from None
        if not lines:
            self._write(self.header)

    def _check_header(self, line: str) -> None:
        try:
            found = json.loads(line)
        except json.JSONDecodeError:
            found = None
        if not isinstance(found, dict) or found.get("format") != self.header.get("format"):
            raise ValueError(f"resume: {str(self.path)!r} is not a result file of this computation "
                             f"(expected a first line with format {self.header.get('format')!r})")
        if found != self.header:
            diffs = [f"{key} {found.get(key)!r} in the file, {self.header.get(key)!r} here"
                     for key in list(self.header) + [k for k in found if k not in self.header]
                     if found.get(key) != self.header.get(key)]
            raise ValueError(f"resume: {str(self.path)!r} holds a different grid or problem ({'; '.join(diffs)}); "
                             f"pass the arguments it was started with or a new file")

    def _read_record(self, line: str, lineno: int) -> None:
        try:
            rec = json.loads(line)
            i = rec["i"]
        except (json.JSONDecodeError, TypeError, KeyError):
            raise ValueError(f"resume: line {lineno} of {str(self.path)!r} is not a point record: {line[:80]!r}") from None
        if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < self.points:
            raise ValueError(f"resume: line {lineno} of {str(self.path)!r}: index {i!r} outside 0..{self.points - 1}")
        if i in self.done and self.done[i] != rec:
            raise ValueError(f"resume: line {lineno} of {str(self.path)!r}: point {i} recorded twice with different results")
        self.done[i] = rec

    def _write(self, obj: dict) -> None:
        self._file.write(json.dumps(obj, allow_nan=False) + "\n")
        self._file.flush()

    def record(self, rec: dict) -> None:
        """Append one point's record (a dict with ``"i"``) and flush it."""
        self._write(rec)
        self.done[int(rec["i"])] = json.loads(json.dumps(rec))

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> "ResumeLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
