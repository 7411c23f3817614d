"""The Python examples of the README and of the docs' guide pages run as written, their
commands name real scripts and options (the cheap ones run), and the README's metrics table is
what its first command prints."""

import os
import re
import shlex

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


def _commands(page: str) -> list[list[str]]:
    """The command lines of a page's bash blocks, continuations joined, comments cut."""
    with open(os.path.join(ROOT, page), encoding="utf-8") as f:
        blocks = re.findall(r"```bash\n(.*?)```", f.read(), re.S)
    lines = "\n".join(blocks).replace("\\\n", " ").splitlines()
    return [shlex.split(line, comments=True) for line in lines if line.strip()]


COMMANDS = [(page, argv) for page in PAGES for argv in _commands(page)]


def test_pages_have_commands():
    assert any(argv[:1] == ["formation-gym"] for page, argv in COMMANDS if page == "README.md")


@pytest.mark.parametrize(("page", "argv"), COMMANDS, ids=[f"{p}:{' '.join(a)[:60]}" for p, a in COMMANDS])
def test_command_names_real_options(page, argv):
    # Each formation-gym command parses (its subcommand and every flag exist, the values are of
    # the right type); each script or file it names exists. Long runs are parsed, not run.
    from formation_gym import cli

    for part in " ".join(argv).split(" && "):
        words = shlex.split(part)
        if words[:1] == ["formation-gym"]:
            cli.parser().parse_args(words[1:])
        elif words[:1] in (["python"], ["bash"]) and words[1:2] and not words[1].startswith("-"):
            assert os.path.exists(os.path.join(ROOT, words[1])), f"{page}: {words[1]} does not exist"
        elif words[:2] == ["cargo", "run"] and "--" in words:
            with open(os.path.join(ROOT, "rust", "server", "src", "main.rs"), encoding="utf-8") as f:
                usage = f.read()  # the binary's --help text
            for flag in (w for w in words[words.index("--") + 1 :] if w.startswith("--")):
                assert f"  {flag} " in usage, f"{page}: formation-server has no {flag}"
        elif words[:2] == ["python", "-m"]:
            module = words[2]
            if module.startswith("formation_gym"):
                __import__(module)


def test_the_first_command_runs(tmp_path):
    # `formation-gym run`, the README's first command after the install.
    from formation_gym import cli

    assert cli.main(["run", "--out", str(tmp_path / "run"), "--quiet"]) == 0
    assert {"trajectory.png", "metrics.json", "trajectory.npz", "scenario.json"} <= set(os.listdir(tmp_path / "run"))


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
