"""The README's Python examples run as written."""

import os
import re

import pytest

README = os.path.join(os.path.dirname(__file__), "..", "README.md")
with open(README, encoding="utf-8") as _f:
    BLOCKS = re.findall(r"```python\n(.*?)```", _f.read(), re.S)


def test_readme_has_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("k", range(len(BLOCKS)))
def test_readme_example_runs(k, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(BLOCKS[k], f"README block {k}", "exec"), {})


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
