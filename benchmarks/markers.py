"""Rewrites the text between a pair of markers in a Markdown file (the README's and the docs'
result tables), so that a benchmark script writes its own table and nobody copies figures.

    <!-- NAME:start -->
    ... written by the script ...
    <!-- NAME:end -->
"""

from __future__ import annotations

import os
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
