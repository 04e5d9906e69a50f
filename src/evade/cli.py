"""The `evade` command line. Every bad input ends with a message that names the problem and exit
code 2; logs go to stderr, so `--json` output on stdout is exactly one JSON object."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_USAGE = 2


class UsageError(Exception):
    """A bad input: printed as `evade: error: ...` with exit code 2."""


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _load_scenario(path: str | None):
    from evade.engagement.config import ConfigError, ScenarioConfig
    from evade.engagement.scenario import CalibrationError, build_scenario

    try:
        cfg = ScenarioConfig.from_toml(path) if path else ScenarioConfig()
        return build_scenario(cfg)
    except (ConfigError, CalibrationError) as err:
        raise UsageError(str(err)) from err


def _load_schedule(path: str | None, scenario):
    if path is None:
        return None
    from evade.engagement.schedule import Schedule, ScheduleError

    try:
        return Schedule.from_json(path, scenario.config.efv.alpha_limit_deg, scenario.config.efv.heel_limit_deg)
    except ScheduleError as err:
        raise UsageError(str(err)) from err


def cmd_simulate(args) -> int:
    from evade.engagement.simulate import fly
    from evade.experiments import figures

    scenario = _load_scenario(args.scenario)
    schedule = _load_schedule(args.schedule, scenario)
    _log(f"evade simulate: {'no manoeuvre' if schedule is None else args.schedule}")
    traj = fly(scenario, schedule)
    if args.plot:
        for path in figures.plot_engagement(scenario, traj, Path(args.plot), "engagement",
                                            "no manoeuvre" if schedule is None else Path(args.schedule).name):
            _log(f"wrote {path}")
    _print_outcome(traj.outcome, args.json, "engagement outcome")
    return 0


def cmd_reproduce(args) -> int:
    from evade.experiments.reproduce import reproduce

    reproduce(Path(args.out), _load_scenario(args.scenario), log=_log)
    return 0


def _print_outcome(out: dict, as_json: bool, title: str) -> None:
    if as_json:
        print(json.dumps(out))
        return
    width = max(len(k) for k in out)
    print(title)
    for k, v in out.items():
        print(f"  {k:<{width}}  {v:.9g}" if isinstance(v, float) else f"  {k:<{width}}  {v}")


def cmd_train_ppo(args) -> int:
    from evade.experiments.training import RunError, train_ppo
    from evade.learners.checkpoint import CheckpointError
    from evade.learners.networks import parse_arch

    try:
        arch = parse_arch(args.arch)
        config = _ppo_config(args, arch)
        if not args.lr0 > 0:
            raise ValueError(f"--lr0 {args.lr0} must be positive")
        if not args.k >= 0:
            raise ValueError(f"--k {args.k} must be >= 0")
        if args.checkpoint_every < 1:
            raise ValueError(f"--checkpoint-every {args.checkpoint_every} must be >= 1")
    except ValueError as err:
        raise UsageError(str(err)) from err
    scenario = _load_scenario(args.scenario)
    _log(f"evade train ppo: arch {arch}, lr0 {args.lr0}, k {args.k}, {config.total_steps:,} steps "
         f"({config.num_updates} updates of {config.batch_size}), seed {args.seed} -> {args.out}")
    try:
        result = train_ppo(Path(args.out), scenario, config, args.lr0, args.k, args.seed, resume=args.resume,
                           checkpoint_every=args.checkpoint_every)
    except (RunError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    _log(f"done: {result['updates']} updates, {result['episodes']} episodes; checkpoint in {args.out}")
    return 0


def cmd_evaluate(args) -> int:
    from evade.experiments import figures
    from evade.experiments.evaluation import fly_agent, load_agent
    from evade.learners.checkpoint import CheckpointError

    try:
        agent = load_agent(args.agent)
    except CheckpointError as err:
        raise UsageError(str(err)) from err
    _log(f"evade evaluate: {agent.path} (update {agent.meta.get('update')})")
    traj = fly_agent(agent)
    if args.plot:
        for path in figures.plot_engagement(agent.scenario, traj, Path(args.plot), "agent", f"agent {agent.path.parent.name}"):
            _log(f"wrote {path}")
    _print_outcome(traj.outcome, args.json, "agent outcome (deterministic policy)")
    return 0


def _ppo_config(args, arch):
    from evade.learners.ppo import PPOConfig

    return PPOConfig(arch=arch, total_steps=args.steps, num_envs=args.num_envs, rollout_steps=args.rollout_steps)


def cmd_sweep_ppo(args) -> int:
    from evade.experiments.sweep import SweepError, paper_grid, sweep_ppo
    from evade.learners.checkpoint import CheckpointError

    try:
        if args.grid != "paper":
            raise ValueError(f"--grid {args.grid!r}: only 'paper' (Table 5's 24 configurations) is defined")
        grid = paper_grid()
        if args.only:
            wanted = {int(i) for i in args.only.split(",")}
            unknown = wanted - {c.index for c in grid}
            if unknown:
                raise ValueError(f"--only: no configuration {sorted(unknown)} in the paper grid (1-24)")
            grid = [c for c in grid if c.index in wanted]
        config = _ppo_config(args, grid[0].arch)
        if args.seeds < 1:
            raise ValueError(f"--seeds {args.seeds} must be >= 1")
        if args.checkpoint_every < 1:
            raise ValueError(f"--checkpoint-every {args.checkpoint_every} must be >= 1")
    except ValueError as err:
        raise UsageError(str(err)) from err
    scenario = _load_scenario(args.scenario)
    _log(f"evade sweep ppo: {len(grid)} configurations x {args.seeds} seed(s) x {config.total_steps:,} steps -> {args.out}")
    try:
        sweep_ppo(Path(args.out), scenario, config, grid, seeds=args.seeds, checkpoint_every=args.checkpoint_every,
                  log=_log)
    except (SweepError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="evade", description="Learned evasion guidance for an escape flight vehicle (Hu et al. 2024)."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="fly one engagement under an open-loop command schedule")
    sim.add_argument("--scenario", metavar="FILE.toml", help="scenario config (default: the scenario page's)")
    sim.add_argument("--schedule", metavar="FILE.json",
                     help='{"t_s": [...], "alpha_deg": [...], "heel_deg": [...]}; default: no manoeuvre')
    sim.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    sim.add_argument("--plot", metavar="DIR", help="write trajectory, distance and command figures (PNG)")
    sim.set_defaults(func=cmd_simulate)

    train = sub.add_parser("train", help="train a learner")
    train_sub = train.add_subparsers(dest="algo", required=True)
    ppo = train_sub.add_parser("ppo", help="PPO (paper eq. 14 learning-rate schedule)")
    ppo.add_argument("--arch", default="256,256,256", help="actor hidden layers (Table 1), e.g. 64,64")
    ppo.add_argument("--lr0", type=float, default=1e-3, help="l_B of eq. 14 (Table 2: 1e-3 or 1e-4)")
    ppo.add_argument("--k", type=float, default=2.0, help="exponent k of eq. 14 (Table 2: 2 or 3)")
    ppo.add_argument("--steps", type=int, default=3_500_000, help="environment steps S_T (default 3.5M)")
    ppo.add_argument("--seed", type=int, default=0)
    ppo.add_argument("--num-envs", type=int, default=64, help="parallel environments")
    ppo.add_argument("--rollout-steps", type=int, default=64, help="steps per environment per update")
    ppo.add_argument("--checkpoint-every", type=int, default=10, metavar="N", help="updates between checkpoints")
    ppo.add_argument("--scenario", metavar="FILE.toml", help="scenario config (default: the scenario page's)")
    ppo.add_argument("--out", required=True, metavar="DIR", help="run directory")
    ppo.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    ppo.set_defaults(func=cmd_train_ppo)

    sweep = sub.add_parser("sweep", help="train a grid of configurations")
    sweep_sub = sweep.add_subparsers(dest="algo", required=True)
    sp = sweep_sub.add_parser("ppo", help="PPO over Table 5's 24 configurations, batched per architecture")
    sp.add_argument("--grid", default="paper", help="the configurations: 'paper' (Table 5)")
    sp.add_argument("--only", metavar="I,J,...", help="only these Table 5 indices (1-24)")
    sp.add_argument("--steps", type=int, default=3_500_000, help="environment steps per run (default 3.5M)")
    sp.add_argument("--seeds", type=int, default=1, help="seeds per configuration (the paper: 1)")
    sp.add_argument("--num-envs", type=int, default=64, help="parallel environments per run")
    sp.add_argument("--rollout-steps", type=int, default=64, help="steps per environment per update")
    sp.add_argument("--checkpoint-every", type=int, default=10, metavar="N", help="updates between checkpoints")
    sp.add_argument("--scenario", metavar="FILE.toml", help="scenario config (default: the scenario page's)")
    sp.add_argument("--out", required=True, metavar="DIR", help="sweep directory (rerun to resume)")
    sp.set_defaults(func=cmd_sweep_ppo)

    ev = sub.add_parser("evaluate", help="fly a trained agent deterministically through one engagement")
    ev.add_argument("--agent", required=True, metavar="PATH", help="a run's --out directory or its checkpoint file")
    ev.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ev.add_argument("--plot", metavar="DIR", help="write trajectory, distance and command figures (PNG)")
    ev.set_defaults(func=cmd_evaluate)

    rep = sub.add_parser("reproduce", help="run the paper's pipeline and write its tables and figures")
    rep.add_argument("--out", default="results", metavar="DIR", help="output folder (default: results/)")
    rep.add_argument("--scenario", metavar="FILE.toml", help="scenario config (default: the scenario page's)")
    rep.set_defaults(func=cmd_reproduce)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as err:
        print(f"evade: error: {err}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
