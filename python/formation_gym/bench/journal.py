"""The journal of a bench run: its rows on disk as episodes finish, so that an interrupted run
loses no finished episode and ``resume`` continues it.

``OUT/journal.jsonl`` holds a header line (what identifies the run: families, controllers,
episodes, seed, version, number of jobs), then one line per finished episode,
``{"job": index, "row": {...}}``, in finishing order. A line is appended whole and flushed at
once; a line cut short by a crash has no newline and is dropped when the journal is read (its
episode runs again). Every ``CHECKPOINT_S`` seconds and when the run stops, the journal is
synced to disk and ``OUT/rows.csv`` is rewritten atomically with the rows finished so far, in
job order, so a partial ``rows.csv`` is always a valid CSV. Rows go through JSON exactly (floats
in shortest round-trip form), so a resumed run writes the same bytes as an uninterrupted one.
``BenchResult.write`` removes the journal once the reports are written.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import time
from typing import Any

from formation_gym.bench.reports import atomic_write, rows_csv
from formation_gym.errors import OptionsError

__all__ = ["JOURNAL", "CHECKPOINT_S", "Journal", "check_out", "remove"]

JOURNAL = "journal.jsonl"
#: Version of the journal's format (in its header).
FORMAT = 1
#: Seconds between checkpoints (journal synced, rows.csv rewritten).
CHECKPOINT_S = 10.0


def check_out(out: str) -> None:
    """Creates the folder ``out`` if needed and checks that a file can be written in it.

    Raises:
        OSError: ``out`` cannot be created or written to (the message names it and says why).
    """
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, f".write-test.{os.getpid()}.{secrets.token_hex(4)}")
        with open(probe, "w", encoding="utf-8") as f:
            f.write("ok")
        os.unlink(probe)
    except OSError as e:
        raise type(e)(f"out: cannot write to {out!r}: {e.strerror or e}") from None


def remove(out: str) -> None:
    """Removes the journal of ``out``, if any (its run is complete and reported)."""
    with contextlib.suppress(FileNotFoundError):
        os.unlink(os.path.join(out, JOURNAL))


def _read(path: str) -> tuple[dict | None, dict[int, dict]]:
    """The header and the rows (by job index) of a journal; a torn last line is dropped."""
    with open(path, "rb") as f:
        data = f.read()
    lines = data.split(b"\n")[:-1]  # the part after the last newline is torn or empty
    if not lines:
        return None, {}
    try:
        header = json.loads(lines[0])
    except ValueError:
        header = None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise OptionsError(f"out: {path} is not a bench journal (format {FORMAT}); remove it or choose another out")
    rows: dict[int, dict] = {}
    for line in lines[1:]:
        try:
            rec = json.loads(line)
            rows[int(rec["job"])] = rec["row"]
        except (ValueError, KeyError, TypeError):
            continue  # a damaged line: its episode runs again
    return header, rows


class Journal:
    """The journal of one run in ``out`` (see the module's docstring), open for appending.

    Args:
        out: the run's output folder (created; checked writable before anything runs).
        run: what identifies the run (JSON-serialisable); ``resume`` needs the same.
        total: number of jobs in the run.
        resume: continue the run journaled in ``out``; without it, a journal holding
            finished episodes of an unfinished run is an error (they would be lost).

    Raises:
        OSError: ``out`` is not writable.
        OptionsError: ``out`` holds an unfinished run and ``resume`` is off, or the journal to
            resume is of another run (the message names what differs).
    """

    def __init__(self, out: str, run: dict[str, Any], total: int, *, resume: bool) -> None:
        check_out(out)
        self.out = out
        self.path = os.path.join(out, JOURNAL)
        self.header: dict[str, Any] = {"format": FORMAT, "jobs": total, "run": run}
        self.rows: dict[int, dict] = {}
        if os.path.exists(self.path):
            header, rows = _read(self.path)
            if header is not None and rows:
                done = len(rows)
                if not resume and done < header.get("jobs", 0):
                    raise OptionsError(
                        f"out: {out!r} holds an unfinished run ({done} of {header.get('jobs')} episodes done); "
                        "resume it (--resume), or choose another out"
                    )
                if resume:
                    self._check_same_run(header)
                    self.rows = rows
        # Rewrite it whole (header and the complete lines), so appends never follow a torn line.
        lines = [json.dumps(self.header) + "\n"] + [self._line(i, r) for i, r in sorted(self.rows.items())]
        atomic_write(self.path, "".join(lines))
        self._file = open(self.path, "a", encoding="utf-8", newline="")  # noqa: SIM115 - closed by close()
        self._last = time.monotonic()

    def _check_same_run(self, header: dict) -> None:
        old = header.get("run", {})
        new = self.header["run"]
        diff = [k for k in new if old.get(k) != new[k]] + [k for k in old if k not in new]
        if diff or header.get("jobs") != self.header["jobs"]:
            shown = ", ".join(f"{k} {_short(old.get(k))} -> {_short(new.get(k))}" for k in diff if k != "family_specs")
            if "family_specs" in diff:
                shown = ", ".join(x for x in (shown, "the family specs differ") if x)
            raise OptionsError(f"resume: {self.path} is of another run ({shown}); resume with the same arguments")

    @staticmethod
    def _line(job: int, row: dict) -> str:
        return json.dumps({"job": job, "row": row}) + "\n"

    def append(self, job: int, row: dict) -> None:
        """Saves one finished row (a whole line, flushed); checkpoints when one is due."""
        self.rows[job] = row
        self._file.write(self._line(job, row))
        self._file.flush()
        if time.monotonic() - self._last >= CHECKPOINT_S:
            self.checkpoint()

    def checkpoint(self) -> None:
        """Syncs the journal and rewrites ``rows.csv`` (atomically) with the rows so far, in job order."""
        self._file.flush()
        os.fsync(self._file.fileno())
        atomic_write(os.path.join(self.out, "rows.csv"), rows_csv([self.rows[i] for i in sorted(self.rows)]))
        self._last = time.monotonic()

    def close(self) -> None:
        """A last checkpoint, then closes the file (the journal stays until the reports are written)."""
        if not self._file.closed:
            try:
                self.checkpoint()
            finally:
                self._file.close()


def _short(v: Any) -> str:
    text = json.dumps(v)
    return text if len(text) <= 60 else text[:57] + "..."
