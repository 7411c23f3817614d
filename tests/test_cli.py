import json
import subprocess
import sys

import numpy as np

from formation_gym.cli import main


def test_run_writes_trajectory_metrics_scenario_and_plot(tmp_path, capsys):
    assert main(["run", "paper_fig2_v0", "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "formation error" in out and "collisions" in out
    for f in ("trajectory.npz", "metrics.json", "scenario.json", "trajectory.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    z = np.load(tmp_path / "trajectory.npz")
    assert z["p"].shape == (3001, 3, 2)
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["collisions"] == []
    assert json.loads((tmp_path / "scenario.json").read_text())["name"] == "paper_fig2_v0"
    assert (tmp_path / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_console_script_defaults_to_fig1(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "formation_gym.cli", "run", "--out", str(tmp_path), "--no-plot", "--quiet"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads((tmp_path / "scenario.json").read_text())["name"] == "paper_fig1_v0"
    assert "wrote" in r.stdout


def test_bad_scenario_is_a_clean_error(tmp_path, capsys):
    p = tmp_path / "bad.json"
    p.write_text('{"name": "x"}')
    assert main(["run", str(p), "--out", str(tmp_path)]) == 2
    assert "missing field" in capsys.readouterr().err
