"""Command line: ``formation-gym run [SCENARIO] [--out DIR]``, ``formation-gym bench FAMILY ...``,
``formation-gym train FAMILY ...``, ``formation-gym list``.

Every failure is one line on stderr, ``formation-gym: error: ...``, and a non-zero exit: 2 for
bad input (arguments, scenarios, families, options, controllers), 1 for a run that failed
(integration diverged, a file that cannot be written, a missing extra), 130 for Ctrl-C (or
SIGTERM, as a scheduler stops a job: ``bench`` keeps the finished rows either way). Set
``FORMATION_GYM_DEBUG=1`` to see the traceback of an unexpected error.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import threading
from typing import Any

from formation_gym.scenarios import builtin_names, family_names

DEFAULT_SCENARIO = "paper_fig1_v0"

#: Exit codes.
EXIT_INPUT, EXIT_FAILED, EXIT_INTERRUPTED = 2, 1, 130


class UsageError(Exception):
    """A command line that argparse refuses (the message is its one-line complaint)."""


class _Parser(argparse.ArgumentParser):
    """argparse with its complaint as one line (no usage block), raised instead of exiting."""

    def error(self, message: str):
        raise UsageError(f"{self.prog}: error: {message} (see {self.prog} --help)")


def _int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {v}")
        return v

    parse.__name__ = f"integer >= {low}"
    return parse


def _summary(m: dict) -> str:
    rows = [
        ("formation error (final / peak)", f"{m['formation_error_final']:.3e} / {m['formation_error_peak']:.3e}"),
        ("centroid distance to goal (final)", f"{m['centroid_distance_final']:.3e}"),
        (
            "time to converge (tol %g)" % m["converge_tol"],
            "not converged" if m["time_to_converge"] is None else f"{m['time_to_converge']:.2f} s",
        ),
        ("min clearance to any obstacle", _num(m["min_clearance_overall"], "{:.4f}")),
        ("annulus entries", str(sum(e["kind"] == "enter" for e in m["annulus_events"]))),
        ("collisions", str(len(m["collisions"]))),
        ("Assumption 2.1 violated for", f"{m['assumption_2_1_violation_time']:.3f} s"),
        ("control effort (int sum |u|^2 dt)", f"{m['control_effort']:.4g}"),
        (
            "integrator (rhs evals / crossings / fallback steps)",
            "{rhs_evals} / {crossings} / {fallback_steps}".format(**m["integrator"]),
        ),
    ]
    w = max(len(r[0]) for r in rows)
    lines = [f"| {'metric'.ljust(w)} | value |", f"|{'-' * (w + 2)}|-------|"]
    lines += [f"| {k.ljust(w)} | {v} |" for k, v in rows]
    return "\n".join(lines)


def _num(x: Any, fmt: str) -> str:
    return "n/a" if x is None else fmt.format(x)


def cmd_run(args: argparse.Namespace) -> int:
    from formation_gym.sim import simulate

    overrides: dict[str, Any] = {}
    if args.integrator:
        overrides["sim"] = {"integrator": args.integrator}
    tr = simulate(args.scenario, progress=not args.quiet, **overrides)
    out = args.out or os.path.join("runs", tr.scenario.name)
    os.makedirs(out, exist_ok=True)
    tr.save(os.path.join(out, "trajectory.npz"))
    with open(os.path.join(out, "metrics.json"), "w", encoding="utf-8") as f:
        json.dump(tr.metrics, f, indent=1)
    with open(os.path.join(out, "scenario.json"), "w", encoding="utf-8") as f:
        f.write(tr.scenario.to_json())
    wrote = ["trajectory.npz", "metrics.json", "scenario.json"]
    if not args.no_plot:
        try:
            from formation_gym.plot import plot_trajectory
        except ImportError as e:  # pragma: no cover
            print(f"no plot: {e}", file=sys.stderr)
        else:
            plot_trajectory(tr, os.path.join(out, "trajectory.png"))
            wrote.append("trajectory.png")
    print(_summary(tr.metrics))
    print(f"\nwrote {', '.join(wrote)} to {out}/")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from formation_gym import bench
    from formation_gym.bench.reports import check_readme

    ctrls = [bench.parse_controller(c.strip()) for c in args.controllers.split(",") if c.strip()]
    if args.readme:
        check_readme(args.readme)  # before the run, not after it
    res = bench.run(
        args.families,
        ctrls,
        episodes=args.episodes,
        seed=args.seed,
        workers=args.workers,
        backend=args.backend,
        ray_address=args.ray_address,
        progress=not args.quiet,
        out=args.out,
        resume=args.resume,
    )
    wrote = res.write(args.out, plots=not args.no_plot, trajectories=0 if args.no_plot else args.trajectories)
    if args.readme:
        bench.update_readme(args.readme, readme_text(res.config, res.summary(), args.out))
        wrote.append(args.readme)
    print(res.markdown())
    resumed = f" ({res.config['resumed_episodes']} from the journal)" if res.config["resumed_episodes"] else ""
    print(
        f"\n{len(res.rows)} episodes{resumed} in {res.config['elapsed_s']} s; wrote {', '.join(wrote)} to {args.out}/"
    )
    return 0


def readme_text(config: dict, summary: list[dict], out: str) -> str:
    """What ``bench --readme`` writes between the README's markers: the run's caption and the
    success rates (``summary.md`` in ``out`` has every metric)."""
    c = config
    return (
        f"{c['episodes']} episodes per family and controller, seeds {c['seed']}..{c['seed'] + c['episodes'] - 1};"
        f" success and safe success (also clear of the obstacles and in formation) rates with their 95% intervals"
        f" (every metric: `{out}/summary.md`):\n\n"
        + _success_table(summary)
        + "\n\n"
        + _success_table(summary, "safe_success_rate")
    )


def _success_table(summary: list[dict], rate: str = "success_rate") -> str:
    """A rate [95% interval] per controller (rows) and family (columns): the README's summary of
    a bench run, whose every metric is in summary.md."""
    families = list(dict.fromkeys(r["family"] for r in summary))
    controllers = list(dict.fromkeys(r["controller"] for r in summary))
    cell = {(r["family"], r["controller"]): r[rate] for r in summary}
    head = "controller" if rate == "success_rate" else "controller (safe success)"
    lines = [f"| {head} | " + " | ".join(families) + " |", "|---|" + "---|" * len(families)]
    for ctrl in controllers:
        rates = [cell.get((f, ctrl)) for f in families]
        lines.append(
            f"| {ctrl} | "
            + " | ".join("-" if r is None else f"{r[0]:.2f} [{r[1]:.2f}, {r[2]:.2f}]" for r in rates)
            + " |"
        )
    return "\n".join(lines)


def _weights(text: str) -> dict[str, float]:
    """``TERM=W[,TERM=W...]`` -> ``{TERM: W}`` (the core checks the names and values)."""
    out: dict[str, float] = {}
    for part in text.split(","):
        name, sep, value = part.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise argparse.ArgumentTypeError(f"expected TERM=WEIGHT[,TERM=WEIGHT...], got {part!r}")
    return out


def cmd_train(args: argparse.Namespace) -> int:
    from formation_gym.train.trainer import TrainConfig

    if args.backend == "ars":
        return _train_ars(args)
    cfg = TrainConfig(
        family=args.family,
        shield=args.shield,
        steps=args.steps,
        seed=args.seed,
        max_minutes=args.max_minutes,
        eval_episodes=args.eval_episodes,
        num_envs=args.num_envs,
    )
    for name in (
        "mode",
        "residual_scale",
        "action_repeat",
        "log_std_init",
        "residual_gate",
        "learning_rate",
        "n_steps",
        "cbf_margin",
        "safe_bonus",
        "eval_every",
        "env_address",
    ):
        v = getattr(args, name)
        if v is not None:
            setattr(cfg, name, v)
    if args.reward:
        cfg.reward = {**cfg.reward, **args.reward}
    if args.backend == "rllib":
        if args.env_address:
            raise SystemExit(
                "formation-gym train: --env-address works with --backend sb3 (rllib's env runners step their own envs)"
            )
        from formation_gym.train import rllib

        run = rllib.train(cfg, args.out, ray_address=args.ray_address, progress=not args.quiet)
        print(
            f"{run['env_steps']} env steps in {run['wall_s']} s ({run['env_steps_per_s']:.0f} env steps/s) on "
            f"{run['env_runners']} env runners; wrote rllib_checkpoint/, curve.csv, run.json to {args.out}/"
        )
        return 0
    from formation_gym.train.trainer import train

    run = train(cfg, args.out, progress=not args.quiet)
    print(
        f"{run['env_steps']} env steps in {run['wall_s']} s ({run['env_steps_per_s']:.0f} env steps/s); "
        f"best eval safe success {run['best']['eval_safe_success']:.2f} (success {run['best']['eval_success']:.2f}) "
        f"at {run['best']['env_steps']} env steps; "
        f"wrote checkpoint/, last/, curve.csv, learning_curve.png, run.json to {args.out}/\n"
        f"evaluate it: formation-gym bench {cfg.family} --controllers "
        f"paper,paper_no_diffusion,nominal_cbf,nominal_cbf_rsafe,policy:{args.out}/checkpoint"
        " --episodes 200 --seed 1000000"
    )
    return 0


def _train_ars(args: argparse.Namespace) -> int:
    from formation_gym.train.ars import ARSConfig, train_ars

    cfg = ARSConfig(family=args.family, shield=args.shield, steps=args.steps, seed=args.seed)
    cfg.max_minutes, cfg.eval_episodes = args.max_minutes, args.eval_episodes
    for name in ("mode", "action_repeat", "cbf_margin", "eval_every"):
        v = getattr(args, name)
        if v is not None:
            setattr(cfg, name, v)
    if args.ars_start is not None:
        cfg.start = args.ars_start
    for name in ("step_size", "noise"):
        v = getattr(args, f"ars_{name}")
        if v is not None:
            setattr(cfg, name, v)
    run = train_ars(cfg, args.out, progress=not args.quiet)
    print(
        f"{run['env_steps']} env steps in {run['wall_s']} s ({run['iterations']} iterations); best eval safe success "
        f"{run['best']['eval_safe_success']:.2f} (success {run['best']['eval_success']:.2f}) at "
        f"{run['best']['env_steps']} env steps; wrote checkpoint/, last/, curve.csv, learning_curve.png, run.json "
        f"to {args.out}/"
    )
    return 0


def _pair(text: str) -> tuple[float, float]:
    """Two numbers in [-1, 1], ``A0,A1``."""
    try:
        a = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected two numbers A0,A1, got {text!r}") from None
    if len(a) != 2 or not all(math.isfinite(x) and -1.0 <= x <= 1.0 for x in a):
        raise argparse.ArgumentTypeError(f"expected two numbers in [-1, 1], got {text!r}")
    return (a[0], a[1])


def _number(text: str) -> int:
    """An integer that may be written 2e7."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v >= 1 and v == int(v)):
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}")
    return int(v)


def cmd_serve(args: argparse.Namespace) -> int:
    import time

    from formation_gym.server import serve

    server = serve(
        args.host,
        args.port,
        threads=args.threads,
        token_file=args.token_file,
        insecure=args.insecure,
        tls_cert=args.tls_cert,
        tls_key=args.tls_key,
        max_connections=args.max_connections,
        max_worlds=args.max_worlds,
        max_env_agents=args.max_env_agents,
        max_message_mb=args.max_message_mb,
    )
    try:
        # Inside the try: a client may send SIGTERM as soon as it reads this line.
        print(f"formation-gym: serving dm_env_rpc on {server.address} (Ctrl-C or SIGTERM to stop)", flush=True)
        while True:
            time.sleep(0.2)
    except KeyboardInterrupt:
        server.stop(args.grace)
        print("formation-gym: stopped", file=sys.stderr)
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    print("\n".join(builtin_names()))
    print("\n".join(f"{n} (family)" for n in family_names()))
    return 0


def parser() -> argparse.ArgumentParser:
    """The command line's parser."""
    from formation_gym.bench import CONTROLLERS

    ap = _Parser(prog="formation-gym", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command")
    run = sub.add_parser("run", help="simulate a scenario with the paper's law; write trajectory, metrics and plot")
    run.add_argument(
        "scenario",
        nargs="?",
        default=DEFAULT_SCENARIO,
        help=f"built-in name or JSON path (default {DEFAULT_SCENARIO}); built-in: {', '.join(builtin_names())}",
    )
    run.add_argument("--out", help="output folder (default runs/<scenario name>)")
    run.add_argument("--integrator", choices=["rk4", "dopri5"], help="override sim.integrator")
    run.add_argument("--no-plot", action="store_true", help="skip trajectory.png")
    run.add_argument("--quiet", action="store_true", help="no progress bar")

    b = sub.add_parser("bench", help="compare controllers on seeded random layouts of scenario families")
    b.add_argument(
        "families", nargs="+", help=f"built-in family names or family JSON paths; built-in: {', '.join(family_names())}"
    )
    b.add_argument(
        "--controllers",
        default=",".join(CONTROLLERS),
        help="comma-separated: "
        + ", ".join(CONTROLLERS)
        + ", py:module:function[:shield[:mode]] for a Python policy (shield none/paper/cbf,"
        " mode replace/residual/steer/saturate/brace; the module may be in the current directory), or policy:DIR for a"
        " checkpoint of formation-gym train (default: all reference controllers)",
    )
    b.add_argument(
        "--episodes",
        type=_int_at_least(1),
        default=100,
        help="layouts per family (default 100); episode e uses seed SEED + e",
    )
    b.add_argument("--seed", type=_int_at_least(0), default=0, help="first layout seed (default 0)")
    b.add_argument(
        "--workers", type=_int_at_least(0), default=0, help="threads, 0 = all cores (results do not depend on it)"
    )
    b.add_argument("--backend", choices=["local", "ray"], default="local")
    b.add_argument(
        "--ray-address", default=None, help="ray.init(address=...) for --backend ray (default: start a local cluster)"
    )
    b.add_argument(
        "--out",
        default="runs/bench",
        help="output folder (default runs/bench); rows stream to OUT/journal.jsonl as episodes finish",
    )
    b.add_argument(
        "--resume",
        action="store_true",
        help="continue the interrupted run in OUT (same families, controllers, episodes and seed) without "
        "rerunning its finished episodes; the CSV is the same as an uninterrupted run's",
    )
    b.add_argument(
        "--trajectories", type=_int_at_least(0), default=4, help="sample trajectory panels per family (default 4)"
    )
    b.add_argument("--no-plot", action="store_true", help="skip the box plots and trajectory figures")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument(
        "--readme", default=None, help="also write the summary table between the bench markers of this Markdown file"
    )
    t = sub.add_parser(
        "train",
        help="train shared-parameter PPO (Stable-Baselines3; the train extra) on a family; write a checkpoint the"
        " bench runs as policy:DIR, curve.csv and learning_curve.png",
    )
    t.add_argument("family", help="built-in family name or family JSON path (e.g. random_n4_v0, random_dense_v0)")
    t.add_argument(
        "--mode",
        choices=["steer", "saturate", "brace", "residual", "replace"],
        help="what the action does: turn and scale zeta_i (default), turn and cap zeta_i, stiffen the formation"
        " term and slow the group (zeta_i capped), a velocity residual, or u_i itself",
    )
    t.add_argument("--shield", choices=["none", "paper", "cbf"], default="cbf")
    t.add_argument("--steps", type=_number, default=50_000_000, help="env steps of dt (default 5e7)")
    t.add_argument("--seed", type=_int_at_least(0), default=0)
    t.add_argument("--out", default="runs/train", help="output folder (default runs/train)")
    t.add_argument("--max-minutes", type=float, default=0.0, help="stop after this wall time (0: no limit)")
    t.add_argument("--eval-every", type=_number, help="env steps between evaluations (default 2e6; --backend ars: 2e7)")
    t.add_argument("--eval-episodes", type=_int_at_least(1), default=50, help="held-out layouts of the curve")
    t.add_argument("--num-envs", type=_int_at_least(1), default=32, help="envs B (B x robots SB3 sub-envs)")
    t.add_argument("--residual-scale", type=float, help="m/s of a unit residual (default 2)")
    t.add_argument("--action-repeat", type=_int_at_least(1), help="env steps per decision (default 10)")
    t.add_argument("--log-std-init", type=float, help="initial log std of the Gaussian policy (default -0.5)")
    t.add_argument(
        "--residual-gate", type=float, help="beta: residual speed <= beta x the paper's command (default 0.9; 0 = off)"
    )
    t.add_argument("--learning-rate", type=float, help="Adam step size (default 3e-4)")
    t.add_argument("--n-steps", type=_int_at_least(1), help="decisions per env per rollout (default 64)")
    t.add_argument("--cbf-margin", type=float, help="margin of the cbf shield, m (default the env's 0.1)")
    t.add_argument(
        "--safe-bonus", type=float, help="reward to each robot when an episode ends in safe success (default 0)"
    )
    t.add_argument(
        "--reward",
        type=_weights,
        help="reward weights to train with, over the family's, e.g. success=100 (default: effort=2e-3)",
    )
    t.add_argument(
        "--backend",
        choices=["sb3", "rllib", "ars"],
        default="sb3",
        help="sb3 (default: the bench checkpoint), rllib (PPO with env runners as Ray actors; the rllib extra) or"
        " ars (augmented random search of a linear policy, NumPy only; its defaults: mode saturate, cbf margin 0.3)",
    )
    t.add_argument(
        "--ars-start",
        type=_pair,
        metavar="A0,A1",
        help="--backend ars: the action the search starts from, every robot's (default 0,0: the mode's zero action)",
    )
    t.add_argument("--ars-step-size", type=float, help="--backend ars: the search's step size (default 0.01)")
    t.add_argument("--ars-noise", type=float, help="--backend ars: the perturbations' size (default 0.02)")
    t.add_argument("--ray-address", default=None, help="ray.init(address=...) for --backend rllib (default: local)")
    t.add_argument(
        "--env-address",
        default=None,
        metavar="A[,B,...]",
        help="run the training envs on formation-server(s) at host:port (several share the envs; --backend sb3)",
    )
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    sv = sub.add_parser(
        "serve",
        help="serve the envs over dm_env_rpc (gRPC) to trainers in other processes and on other machines",
        description="Serve the envs over dm_env_rpc v1 (gRPC). Clients: any dm_env_rpc client, or"
        " formation_gym.remote.parallel_env / formation_gym.remote.BatchEnv. Binds 127.0.0.1 by default;"
        " another address needs a token (--token-file, or the FORMATION_GYM_TOKEN environment variable), TLS"
        " (--tls-cert and --tls-key) or --insecure. Ctrl-C or SIGTERM stop it gracefully.",
    )
    sv.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    sv.add_argument("--port", type=_int_at_least(0), default=50051, help="port (default 50051; 0 = a free port)")
    sv.add_argument("--threads", type=_int_at_least(1), default=2, help="server threads (default 2)")
    sv.add_argument("--token-file", help="clients must send 'authorization: Bearer <first line of this file>'")
    sv.add_argument("--tls-cert", help="serve TLS (rustls) with this PEM certificate chain (needs --tls-key)")
    sv.add_argument("--tls-key", help="the PEM private key of --tls-cert")
    sv.add_argument(
        "--insecure", action="store_true", help="allow a non-loopback --host without a token or TLS (warns)"
    )
    for flag, default, what in (
        ("--max-connections", "256", "connections at once"),
        ("--max-worlds", "64", "worlds at once"),
        ("--max-env-agents", "2^22", "largest num_envs x robots of one world"),
        ("--max-message-mb", "64", "largest request or reply, MiB"),
    ):
        # None: the server's own default (one source for the numbers).
        sv.add_argument(flag, type=_int_at_least(1), default=None, help=f"{what} (default {default})")
    sv.add_argument("--grace", type=float, default=2.0, help="seconds in-flight steps get at shutdown (default 2)")
    sub.add_parser("list", help="list the built-in scenarios and scenario families")
    return ap


COMMANDS = {"run": cmd_run, "bench": cmd_bench, "train": cmd_train, "serve": cmd_serve, "list": cmd_list}


def _one_line(e: BaseException) -> str:
    """The message of ``e`` on one line (a multi-line message joined)."""
    return " ".join(str(e).split()) or type(e).__name__


@contextlib.contextmanager
def _sigterm_interrupts():
    """SIGTERM raises KeyboardInterrupt meanwhile, so a stopped job cleans up as on Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: list[str] | None = None) -> int:
    """Runs the command line ``argv`` (default ``sys.argv[1:]``); returns the exit code."""
    with _sigterm_interrupts():
        return _main(list(sys.argv[1:] if argv is None else argv))


def _main(argv: list[str]) -> int:
    try:
        ap = parser()
        try:
            args = ap.parse_args(argv)
            if args.command is None:
                args = ap.parse_args(["run", *argv])
        except SystemExit as e:  # --help
            return e.code if isinstance(e.code, int) else 0
        return COMMANDS[args.command](args)
    except UsageError as e:
        print(_one_line(e), file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt as e:
        return _fail(_one_line(e) if str(e) else "interrupted", EXIT_INTERRUPTED)
    except ValueError as e:  # ScenarioError, OptionsError, ActionError, LimitError
        return _fail(f"error: {_one_line(e)}", EXIT_INPUT)
    except (RuntimeError, OSError, ImportError) as e:  # SimulationError, PreconditionError, files, extras
        return _fail(f"error: {_one_line(e)}", EXIT_FAILED)
    except Exception as e:
        if os.environ.get("FORMATION_GYM_DEBUG"):
            raise
        return _fail(f"internal error: {type(e).__name__}: {_one_line(e)} (FORMATION_GYM_DEBUG=1 shows where)", 1)


def _fail(message: str, code: int) -> int:
    print(f"formation-gym: {message}", file=sys.stderr)
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
