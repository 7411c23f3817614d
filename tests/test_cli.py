import csv
import json
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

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


# --- every failure is one line and a non-zero exit --------------------------------------------

BENCH = ["bench", "corridor_v0", "--episodes", "1", "--controllers", "zero", "--quiet", "--no-plot"]


def one_line_failure(capsys, argv: list[str], code: int) -> str:
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == code, (rc, err)
    assert len(err.splitlines()) == 1 and err.startswith("formation-gym"), err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize(
    "args, code, says",
    [
        (["bench", "no_such_family_v0"], 2, "no_such_family_v0"),
        (["bench", "corridor_v0", "--bogus"], 2, "unrecognized arguments: --bogus"),
        (["bench", "corridor_v0", "--workers", "-1"], 2, "argument --workers: must be >= 0, got -1"),
        (["bench", "corridor_v0", "--episodes", "0"], 2, "argument --episodes: must be >= 1, got 0"),
        (["bench", "corridor_v0", "--episodes", "-5"], 2, "argument --episodes: must be >= 1, got -5"),
        (["bench", "corridor_v0", "--episodes", "many"], 2, "expected an integer, got 'many'"),
        (["bench", "corridor_v0", "--seed", "-1"], 2, "argument --seed: must be >= 0, got -1"),
        (["bench", "corridor_v0", "--workers", "100000"], 2, "threads: must be <= 256"),
        (["bench", "corridor_v0", "--controllers", "paper,bogus"], 2, "unknown controller 'bogus'"),
        (["bench", "corridor_v0", "--controllers", "py:no_such_module_x:f"], 2, "cannot load 'py:no_such_module_x:f'"),
        (["bench", "corridor_v0", "--controllers", "py:policies:nope"], 2, "has no attribute 'nope'"),
        (
            ["bench", "corridor_v0", "--controllers", "py:policies:still:cbff"],
            2,
            "options.shield: unknown value `cbff`, expected one of `none`, `paper`, `cbf`",
        ),
        (
            ["bench", "corridor_v0", "--controllers", "py:policies:still:cbf:blend"],
            2,
            "options.mode: unknown value `blend`",
        ),
        (["bench", "corridor_v0", "--readme", "no_such_readme.md"], 1, "no_such_readme.md"),
        (["frobnicate"], 2, "invalid choice: 'frobnicate'"),
        (["train", "random_n4_v0", "--reward", "effort"], 2, "expected TERM=WEIGHT[,TERM=WEIGHT...], got 'effort'"),
        (["train", "random_n4_v0", "--reward", "effort=lots"], 2, "got 'effort=lots'"),
    ],
)
def test_a_bad_command_line_is_one_line_and_a_non_zero_exit(capsys, tmp_path, args, code, says):
    if args[0] == "bench":
        args = [*args, "--quiet", "--no-plot", "--out", str(tmp_path / "b")]
    assert says in one_line_failure(capsys, args, code)


def test_an_unwritable_out_fails_before_any_episode(capsys, tmp_path, monkeypatch):
    (tmp_path / "file").write_text("")
    (tmp_path / "noisy.py").write_text("def act(obs):\n    raise AssertionError('an episode ran')\n")
    monkeypatch.chdir(tmp_path)
    err = one_line_failure(
        capsys, [*BENCH[:5], "py:noisy:act", "--quiet", "--no-plot", "--out", str(tmp_path / "file" / "b")], 1
    )
    assert "out: cannot write to" in err


def test_a_failing_policy_or_module_is_one_line(capsys, tmp_path, monkeypatch):
    (tmp_path / "broken_mod.py").write_text("def act(obs:\n")
    (tmp_path / "boom_mod.py").write_text("def act(obs):\n    raise ZeroDivisionError('boom')\n")
    monkeypatch.chdir(tmp_path)
    argv = [*BENCH, "--out", str(tmp_path / "b")]
    err = one_line_failure(capsys, [*argv[:5], "py:broken_mod:act", *argv[6:]], 2)
    assert "cannot load 'py:broken_mod:act': SyntaxError" in err
    err = one_line_failure(capsys, [*argv[:5], "py:boom_mod:act", *argv[6:]], 2)
    assert "policy 'act' failed on corridor_v0 episode 0 (seed 0), step 0: ZeroDivisionError: boom" in err


def test_a_simulation_error_and_ctrl_c_are_one_line(capsys, monkeypatch, tmp_path):
    from formation_gym import bench, errors, sim

    def diverge(*a, **k):
        raise errors.SimulationError("integration diverged at t = 1.5: step size underflow\n  (state: ...)")

    monkeypatch.setattr(sim, "simulate", diverge)
    assert "integration diverged at t = 1.5: step size underflow (state: ...)" in one_line_failure(
        capsys, ["run", "--out", str(tmp_path), "--quiet"], 1
    )

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(bench, "run", interrupt)
    assert one_line_failure(capsys, [*BENCH, "--out", str(tmp_path / "b")], 130) == "formation-gym: interrupted\n"


def test_a_python_policy_in_the_current_directory_is_found(capsys, tmp_path, monkeypatch):
    (tmp_path / "my_policy_here.py").write_text(
        "import numpy as np\n\ndef act(obs):\n    return np.zeros((obs.shape[0], 2))\n"
    )
    monkeypatch.chdir(tmp_path)
    assert str(tmp_path) not in sys.path and "" not in sys.path
    argv = [*BENCH[:5], "zero,py:my_policy_here:act:cbf:residual", *BENCH[6:], "--out", "b"]
    assert main(argv) == 0, capsys.readouterr().err
    rows = list(csv.DictReader((tmp_path / "b" / "rows.csv").read_text().splitlines()))
    assert [r["controller"] for r in rows] == ["zero", "act+cbf+residual"]
    assert float(rows[1]["path_length"]) > 0  # a zero residual on the paper's law moves
    assert str(tmp_path) not in sys.path  # the path is as it was


# --- Ctrl-C and --resume on the command line --------------------------------------------------


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_ctrl_c_keeps_the_finished_rows_and_resume_gives_the_same_csv(tmp_path, capsys, sig):
    from formation_gym import bench

    out = tmp_path / "b"
    args = ["bench", "random_sparse_v0", "--controllers", "paper,zero", "--episodes", "40", "--workers", "1"]
    args += ["--out", str(out), "--quiet", "--no-plot"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "formation_gym.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
    )
    journal = out / "journal.jsonl"
    deadline = time.monotonic() + 120
    before = 0
    while time.monotonic() < deadline and proc.poll() is None:
        before = len(journal.read_text().splitlines()) - 1 if journal.exists() else 0
        if before >= 6:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    m = re.fullmatch(
        r"formation-gym: interrupted: (\d+) of 80 episodes saved in .*journal.jsonl; "
        r"run again with --resume to finish\n",
        err,
    )
    assert m, err
    saved = len(journal.read_text().splitlines()) - 1
    assert before <= saved == int(m.group(1)) < 80
    # A partial rows.csv is whole: a header and complete rows.
    assert len(list(csv.DictReader((out / "rows.csv").read_text().splitlines()))) == saved

    assert main(args + ["--resume"]) == 0
    assert f"80 episodes ({saved} from the journal)" in capsys.readouterr().out
    fresh = bench.run(["random_sparse_v0"], ["paper", "zero"], episodes=40, progress=False)
    assert (out / "rows.csv").read_text() == fresh.csv()
    assert not journal.exists()


def test_train_reward_weights_reach_the_training_family_and_are_checked():
    from formation_gym.errors import ScenarioError
    from formation_gym.train.trainer import TrainConfig

    fam = TrainConfig(reward={"effort": 1e-3}).training_source()
    assert json.loads(fam.to_json())["reward"]["effort"] == 1e-3
    assert json.loads(TrainConfig().training_source().to_json())["reward"]["effort"] == 2e-3  # the default
    assert TrainConfig(reward={}).training_source() == "random_n4_v0"
    with pytest.raises(ScenarioError, match="reward.efort: unknown field"):
        TrainConfig(reward={"efort": 1.0}).training_source()
