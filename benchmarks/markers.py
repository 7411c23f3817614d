"""Rewrites the text between a pair of markers in a Markdown file (the README's and the docs'
result tables), so that a benchmark script writes its own table and nobody copies figures.

    <!-- NAME:start -->
    ... written by the script ...
    <!-- NAME:end -->
"""

from __future__ import annotations

import datetime
import os
import platform
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def replace_between(path: str, name: str, text: str) -> None:
    """Puts ``text`` between ``path``'s ``NAME`` markers; SystemExit naming the file and the
    markers when they are missing (nothing is written then)."""
    with open(path, encoding="utf-8") as f:
        old = f.read()
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    if not pattern.search(old):
        raise SystemExit(f"{path}: no {start} ... {end} markers to write the table between")
    new = pattern.sub(lambda _: f"{start}\n{text.strip()}\n{end}", old, count=1)
    with open(path, "w", encoding="utf-8") as f:
        f.write(new)


def readme() -> str:
    return os.path.join(ROOT, "README.md")


def docs_page(name: str) -> str:
    return os.path.join(ROOT, "docs", name)


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def machine() -> dict:
    """What a table's caption names once: the CPU, its cores and the day of the run."""
    return {"cpu": cpu_model(), "cores": os.cpu_count() or 1, "date": datetime.date.today().isoformat()}


def machine_caption(m: dict) -> str:
    cores = m.get("cores", m.get("cpus", "?"))
    return f"{m.get('cpu', 'CPU not recorded')}, {cores} cores, {m.get('date', 'date not recorded')}"
