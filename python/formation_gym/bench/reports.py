"""Reports of the bench: the rows as CSV and JSON, the summary as Markdown and JSON, the run's
config, the plots, and the table in a README. Every file is written atomically (a temporary
file in the same folder, then ``os.replace``), so a reader never sees half of one."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import os
import secrets
import stat
from collections.abc import Iterator, Sequence
from typing import Any

from formation_gym.bench.statistics import summarize
from formation_gym.scenarios import Family

__all__ = ["COLUMNS", "BenchResult", "rows_csv", "markdown", "json_text", "atomic_write", "update_readme"]

#: Columns of the per-episode rows (CSV order).
COLUMNS: tuple[str, ...] = (
    "family",
    "controller",
    "episode",
    "seed",
    "n_agents",
    "n_obstacles",
    "draws",
    "success",
    "safe_success",
    "collisions",
    "assumption_violations",
    "assumption_violation_time",
    "min_clearance",
    "formation_error_peak",
    "formation_error_final",
    "centroid_error_final",
    "time_to_converge",
    "path_length",
    "control_effort",
    "rhs_evals",
    "error",
)

README_START = "<!-- bench:start -->"
README_END = "<!-- bench:end -->"


def atomic_write(path: str, text: str) -> None:
    """Writes ``text`` to ``path`` through a temporary file and ``os.replace``: ``path`` holds
    either its old content or all of the new one, never a part. An existing file keeps its
    permissions; a new one gets the usual ones (0o666 less the umask)."""
    folder, name = os.path.split(os.path.abspath(path))
    tmp = os.path.join(folder, f".{name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        if os.path.exists(path):
            os.chmod(tmp, stat.S_IMODE(os.stat(path).st_mode))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def rows_csv(rows: Sequence[dict]) -> str:
    """Rows as CSV text, ``COLUMNS`` in order (floats in shortest round-trip form, so the text
    is exact; None is empty).

    Example:
        >>> from formation_gym.bench.reports import COLUMNS, rows_csv
        >>> row = dict.fromkeys(COLUMNS, 0) | {"min_clearance": 0.1, "time_to_converge": None}
        >>> rows_csv([row]).splitlines()[1]
        '0,0,0,0,0,0,0,0,0,0,0,0,0.1,0,0,0,,0,0,0,0'
    """
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow(["" if r[c] is None else (repr(r[c]) if isinstance(r[c], float) else r[c]) for c in COLUMNS])
    return buf.getvalue()


def _finite(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def json_text(obj: Any, indent: int | None = 1) -> str:
    """Strict JSON text: non-finite numbers (an undefined interval, no obstacle in sight)
    become ``null``, so every JSON parser reads it.

    Example:
        >>> from formation_gym.bench.reports import json_text
        >>> json_text({"ci": (1.5, float("nan"), 1)}, indent=None)
        '{"ci": [1.5, null, 1]}'
    """
    return json.dumps(_finite(obj), indent=indent, allow_nan=False)


def markdown(summary: Sequence[dict]) -> str:
    """A summary (``statistics.summarize``) as a Markdown table, one line per (family, controller)."""

    def rate(t):
        return f"{t[0]:.2f} [{t[1]:.2f}, {t[2]:.2f}]"

    def mean(t, fmt="{:.3g}"):
        m, h, n = t
        if n == 0:
            return "n/a"
        return fmt.format(m) + (f" ± {fmt.format(h)}" if math.isfinite(h) else "")

    head = [
        "family",
        "controller",
        "n",
        "success",
        "safe success",
        "collision",
        "min clearance (m)",
        "peak formation err (m)",
        "final centroid err (m)",
        "time to converge (s)",
        "path length (m)",
        "effort",
        "A2.1 violated (s)",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    for s in summary:
        ttc = s["time_to_converge"]
        cells = [
            s["family"],
            s["controller"],
            str(s["episodes"]),
            rate(s["success_rate"]),
            rate(s["safe_success_rate"]),
            rate(s["collision_rate"]),
            mean(s["min_clearance"]),
            mean(s["formation_error_peak"]),
            mean(s["centroid_error_final"]),
            (mean(ttc, "{:.1f}") + f" (n={ttc[2]})") if ttc[2] else "none converged",
            mean(s["path_length"], "{:.1f}"),
            mean(s["control_effort"]),
            mean(s["assumption_violation_time"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


@dataclasses.dataclass
class BenchResult:
    """Rows (one dict per episode, in (family, episode, controller) order), the run's config,
    and what is derived from them.

    Example:
        >>> from formation_gym import bench
        >>> res = bench.run(["random_sparse_v0"], ["paper", "zero"], episodes=2, progress=False)
        >>> res.csv().splitlines()[0].split(",")[:4]
        ['family', 'controller', 'episode', 'seed']
        >>> import os, tempfile
        >>> out = os.path.join(tempfile.mkdtemp(), "bench_out")
        >>> sorted(res.write(out, plots=False))
        ['config.json', 'rows.csv', 'rows.json', 'summary.json', 'summary.md']
    """

    rows: list[dict]
    config: dict

    def summary(self) -> list[dict]:
        """One dict per (family, controller): rates with Wilson 95% CIs, means with 95% CIs
        (``statistics.summarize``)."""
        return summarize(self.rows)

    def markdown(self) -> str:
        """The summary as a Markdown table."""
        return markdown(self.summary())

    def csv(self) -> str:
        """The rows as CSV text (floats in shortest round-trip form, so the text is exact)."""
        return rows_csv(self.rows)

    def write(self, out: str, *, plots: bool = True, trajectories: int = 4) -> list[str]:
        """Write rows.csv, rows.json, summary.md, summary.json, config.json and the plots, each
        atomically, then remove the run's journal from ``out`` (the run is complete); returns
        the file names written. Non-finite numbers are ``null`` in the JSON files."""
        from formation_gym.bench import journal

        os.makedirs(out, exist_ok=True)
        files = {
            "rows.csv": self.csv(),
            "rows.json": json_text(self.rows, indent=0),
            "summary.md": self.markdown() + "\n",
            "summary.json": json_text(self.summary()),
            "config.json": json_text(self.config),
        }
        for name, text in files.items():
            atomic_write(os.path.join(out, name), text)
        wrote = list(files)
        if plots:
            wrote += self._plots(out, trajectories)
        journal.remove(out)
        return wrote

    def _plots(self, out: str, trajectories: int) -> list[str]:
        from formation_gym.plot import plot_bench_boxes, plot_family_samples

        wrote = []
        for fam in dict.fromkeys(r["family"] for r in self.rows):
            name = f"box_{fam}.png"
            with _atomic_path(os.path.join(out, name)) as tmp:
                plot_bench_boxes([r for r in self.rows if r["family"] == fam], tmp, title=fam)
            wrote.append(name)
            if trajectories:
                spec = self.config["family_specs"][self.config["families"].index(fam)]
                seeds = [self.config["seed"] + e for e in range(trajectories)]
                name = f"trajectories_{fam}.png"
                with _atomic_path(os.path.join(out, name)) as tmp:
                    plot_family_samples(Family.from_json(spec), seeds, tmp)
                wrote.append(name)
        return wrote


@contextlib.contextmanager
def _atomic_path(path: str) -> Iterator[str]:
    """A temporary path beside ``path`` (same extension) to write, renamed over ``path`` on success."""
    folder, name = os.path.split(os.path.abspath(path))
    tmp = os.path.join(folder, f".{os.getpid()}.{secrets.token_hex(4)}.{name}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def check_readme(path: str) -> None:
    """Raises ``ValueError`` (or ``OSError``) unless ``path`` is a writable Markdown file with
    the bench markers: checked before a run, so a long run does not fail at its last step."""
    with open(path, encoding="utf-8") as f:
        doc = f.read()
    a, b = doc.find(README_START), doc.find(README_END)
    if a < 0 or b < a:
        raise ValueError(f"readme: {path}: no {README_START} ... {README_END} markers")
    if not os.access(path, os.W_OK):
        raise PermissionError(f"readme: {path}: not writable")


def update_readme(path: str, text: str) -> None:
    """Replace the text between the bench markers of a Markdown file (atomically).

    Example:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from formation_gym.bench import update_readme
        >>> notes = Path(tempfile.mkdtemp()) / "notes.md"
        >>> _ = notes.write_text("# Results\\n<!-- bench:start -->\\nold\\n<!-- bench:end -->\\n")
        >>> update_readme(str(notes), "| new | table |")
        >>> print(notes.read_text())
        # Results
        <!-- bench:start -->
        | new | table |
        <!-- bench:end -->
        <BLANKLINE>
    """
    check_readme(path)
    with open(path, encoding="utf-8") as f:
        doc = f.read()
    a, b = doc.find(README_START), doc.find(README_END)
    doc = doc[: a + len(README_START)] + "\n" + text.rstrip() + "\n" + doc[b:]
    atomic_write(path, doc)
