"""The Python examples of the README and of the docs' guide pages run as written, and the
README's metrics table is what its first command prints."""

import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")
DOCS = os.path.join(ROOT, "docs")
# Every Markdown page of the site except the generated tables (no code) and the API reference.
PAGES = ["README.md"] + sorted(
    os.path.join("docs", f) for f in os.listdir(DOCS) if f.endswith(".md") and f not in ("api.md", "changelog.md")
)


def _blocks(page: str) -> list[str]:
    with open(os.path.join(ROOT, page), encoding="utf-8") as f:
        return re.findall(r"```python\n(.*?)```", f.read(), re.S)


BLOCKS = [(page, k, code) for page in PAGES for k, code in enumerate(_blocks(page))]


def test_readme_and_guide_pages_have_examples():
    assert len(_blocks("README.md")) >= 5
    assert sum(1 for p, _, _ in BLOCKS if p != "README.md") >= 10


@pytest.mark.parametrize(("page", "k", "code"), BLOCKS, ids=[f"{p}:{k}" for p, k, _ in BLOCKS])
def test_example_runs(page, k, code, tmp_path, monkeypatch):
    # In a scratch folder (examples write files), with the repository's committed results at
    # their relative paths (examples load a checkpoint from benchmarks/results).
    os.symlink(os.path.join(ROOT, "benchmarks"), tmp_path / "benchmarks")
    monkeypatch.chdir(tmp_path)
    exec(compile(code, f"{page} block {k}", "exec"), {})


def test_readme_metrics_table_is_what_the_first_command_prints():
    # The table under "The command prints a metrics table" is `formation-gym run`'s output on
    # the built-in default, so it must change when the core's results or work counts do.
    import formation_gym as fg
    from formation_gym.cli import _summary

    with open(README, encoding="utf-8") as f:
        text = f.read()
    after = text.split("The command prints a metrics table:", 1)[1]
    shown = re.search(r"```text\n(.*?)```", after, re.S).group(1).strip()
    assert shown == _summary(fg.simulate("paper_fig1_v0").metrics).strip()
