"""The `evade` command line. Every bad input ends with a message that names the problem (and the flag
the user typed) and exit code 2; logs go to stderr, so `--json` output on stdout is exactly one JSON
object.

The flags are built from dataclasses (evade.cli.flags): the learners' configs (PPOConfig, SACConfig,
DDPGConfig), RefineRequest, OptimizeConfig, and for what belongs to no config the small classes of
evade.cli.options. `commands()` says which dataclasses make each command's flags; `build_parser` lists
no flag itself but `--version` (and `--quiet`, which every command has). Every output path is checked
before any work starts; Ctrl-C ends with the command that resumes the run and exit code 130."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from evade.cli import flags
from evade.cli import options as opt

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report Ctrl-C
QUIET = False  # --quiet: no progress, no notes


class UsageError(Exception):
    """A bad input: printed as `evade: error: ...` with exit code 2."""


def _log(msg: str) -> None:
    if not QUIET:
        print(msg, file=sys.stderr, flush=True)


def _print_json(obj) -> None:
    """A result on stdout as strict JSON: NaN and infinities are null."""
    from evade.files import finite_or_none

    print(json.dumps(finite_or_none(obj), allow_nan=False))


def _build(cls, args, **overrides):
    """A config from the parsed flags; its ValueError as a UsageError naming the flags."""
    try:
        return flags.from_args(cls, args, **overrides)
    except ValueError as err:
        raise UsageError(flags.name_flags(str(err), cls)) from err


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


def _backend(args):
    """--backend and --ray-address as a backend of evade.experiments.distributed (Ray checked now)."""
    from evade.experiments.distributed import BackendError, make_backend

    try:
        return make_backend(args.backend, args.ray_address)
    except BackendError as err:
        raise UsageError(str(err)) from err


def cmd_simulate(args) -> int:
    from evade.engagement.simulate import fly

    scenario = _load_scenario(args.scenario)
    schedule = _load_schedule(args.schedule, scenario)
    _log(f"evade simulate: {'no manoeuvre' if schedule is None else args.schedule}")
    traj = fly(scenario, schedule)
    _print_outcome(traj.outcome, args.json, "engagement outcome")  # the result first, then its files
    _write_flight_files(args, scenario, traj, "engagement",
                        "no manoeuvre" if schedule is None else Path(args.schedule).name)
    return 0


def _write_flight_files(args, scenario, traj, stem: str, title: str) -> None:
    """The figures (--plot) and the Tacview file (--acmi) of a flight, after its result is printed."""
    from evade.experiments import figures

    if args.plot:
        for path in figures.plot_engagement(scenario, traj, Path(args.plot), stem, title):
            _log(f"wrote {path}")
    if args.acmi:
        from evade.engagement.acmi import write_acmi

        _log(f"wrote {write_acmi(Path(args.acmi), scenario, traj)} (Tacview)")


def cmd_reproduce(args) -> int:
    from evade.experiments.compare import CompareError
    from evade.experiments.refine import RefineError
    from evade.experiments.reproduce import ReproduceError, budgets, reproduce
    from evade.experiments.robustness import RobustnessError
    from evade.experiments.sweep import SweepError
    from evade.learners.checkpoint import CheckpointError

    backend = _backend(args)
    try:
        budgets(args.preset, args.budgets, args.budget)  # bad budgets fail before any work
        scenario = _load_scenario(args.scenario)
        _log(f"evade reproduce: preset {args.preset} -> {args.out}")
        reproduce(Path(args.out), scenario, preset=args.preset, budget_file=args.budgets, overrides=args.budget,
                  force=args.force, log=_log, backend=backend)
    except (ReproduceError, SweepError, RobustnessError, CompareError, RefineError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    return 0


def _print_outcome(out: dict, as_json: bool, title: str) -> None:
    if as_json:
        _print_json(out)
        return
    width = max(len(k) for k in out)
    print(title)
    for k, v in out.items():
        print(f"  {k:<{width}}  {v:.9g}" if isinstance(v, float) else f"  {k:<{width}}  {v}")


def cmd_train(args) -> int:
    """`evade train ppo|sac|ddpg`: one run of a learner (evade.experiments.training.train_run)."""
    from evade.environment.env import EscapeEnv
    from evade.learners.registry import LEARNERS
    from evade.experiments.training import RunError, randomized_env, train_run
    from evade.learners.checkpoint import CheckpointError

    algo = args.algo
    learner_cls, config_cls = LEARNERS[algo]
    config = _build(config_cls, args)
    if args.checkpoint_every < 1:
        raise UsageError(f"--checkpoint-every {args.checkpoint_every} must be >= 1")
    eval_every = getattr(args, "eval_every", 0)
    if eval_every < 0:
        raise UsageError(f"--eval-every {eval_every} must be >= 0 (0: no evaluation)")
    scenario = _load_scenario(args.scenario)
    try:
        env = randomized_env(Path(args.out), getattr(args, "randomize", False), args.resume)
    except CheckpointError as err:
        raise UsageError(str(err)) from err
    learner = learner_cls(config, env or EscapeEnv())
    critic = f", critic {config.critic_arch}" if hasattr(config, "critic_arch") else ""
    data = (f"; {config.num_envs} envs, update-to-data {config.gradient_steps}/{config.num_envs}"
            if hasattr(config, "gradient_steps") else "")
    default_arch = " (the default; --arch sets it)" if config.arch == config_cls().arch else ""
    trained = config.num_updates * config.batch_size
    steps = (f"{trained:,} steps ({config.num_updates} updates of {config.batch_size}{data})" if trained == config.total_steps
             else f"{trained:,} steps ({config.total_steps:,} asked, rounded down to {config.num_updates} whole "
                  f"updates of {config.batch_size}{data})")
    _log(f"evade train {algo}: arch {','.join(map(str, config.arch))}{default_arch}{critic}, lr0 {config.lr0:g}, "
         f"k {config.k:g}, {steps}, seed {args.seed}"
         f"{', randomised (docs/robustness.md)' if env is not None else ''}"
         f"{f', observing {config.observation}' if config.observation != 'paper' else ''} -> {args.out}")
    try:
        result = train_run(Path(args.out), learner, scenario, config.schedule, args.seed, resume=args.resume,
                           checkpoint_every=args.checkpoint_every, eval_every=eval_every or None, log=_log)
    except (RunError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    _log(f"done: {result['updates']} updates, {result['episodes']} episodes, {result['wall_s']:.0f} s; "
         f"checkpoint in {args.out}")
    return 0


def cmd_compare(args) -> int:
    from evade.experiments.compare import CompareError, compare
    from evade.learners.checkpoint import CheckpointError

    try:
        algos = [a.strip() for a in args.algos.split(",") if a.strip()]
        runs = {}
        for item in args.run or []:
            name, sep, path = item.partition("=")
            if not sep or not path:
                raise ValueError(f"--run {item!r}: expected ALGO=PATH, e.g. ppo=runs/sweep/best")
            runs[name.strip()] = Path(path)
        if args.steps < 1:
            raise ValueError(f"--steps {args.steps} must be positive")
        if args.checkpoint_every < 1 or args.eval_every < 1:
            raise ValueError("--checkpoint-every and --eval-every must be >= 1")
        if args.window < 1:
            raise ValueError(f"--window {args.window} must be >= 1")
    except ValueError as err:
        raise UsageError(str(err)) from err
    scenario = _load_scenario(args.scenario)
    try:
        compare(Path(args.out), scenario, algos, steps=args.steps, seed=args.seed, runs=runs,
                checkpoint_every=args.checkpoint_every, eval_every=args.eval_every, window=args.window, log=_log)
    except (CompareError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    return 0


def cmd_evaluate(args) -> int:
    from evade.learners.flight import fly_agent
    from evade.learners.registry import load_agent
    from evade.learners.checkpoint import CheckpointError

    try:
        agent = load_agent(args.agent)
    except CheckpointError as err:
        raise UsageError(str(err)) from err
    if args.scenario:  # judged by another scenario (its capture radius, its engagement)
        agent = dataclasses.replace(agent, scenario=_load_scenario(args.scenario))
    _log(f"evade evaluate: {agent.path} (update {agent.meta.get('update')})")
    traj = fly_agent(agent)
    _print_outcome(traj.outcome, args.json, "agent outcome (deterministic policy)")  # the result first
    _write_flight_files(args, agent.scenario, traj, "agent", f"agent {agent.path.parent.name}")
    if args.schedule_out:
        from evade.engagement.schedule import trajectory_schedule
        from evade.files import atomic_write

        schedule = trajectory_schedule(agent.scenario, traj)
        atomic_write(Path(args.schedule_out), json.dumps(schedule.to_dict()) + "\n")
        _log(f"wrote {args.schedule_out} ({len(schedule.t_s)} per-step targets; evade simulate --schedule replays it)")
    return 0


def _agent_specs(items: list[str]) -> dict[str, str]:
    """--agent PATH (one agent) or LABEL=PATH (repeatable: agents compared on one sample)."""
    if len(items) == 1 and "=" not in items[0]:
        return {Path(items[0]).name or items[0]: items[0]}
    specs = {}
    for item in items:
        label, sep, path = item.partition("=")
        if not sep or not label.strip() or not path:
            raise ValueError(f"--agent {item!r}: with several agents each is LABEL=PATH, e.g. paper=runs/c13-s0")
        if label.strip() in specs:
            raise ValueError(f"--agent: the label {label.strip()!r} is given twice")
        specs[label.strip()] = path
    return specs


def _grid_shape(text: str) -> tuple[int, int]:
    try:
        n_range, n_aspect = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--grid-shape {text!r}: expected RANGESxASPECTS, e.g. 11x13") from None
    if n_range < 2 or n_aspect < 2:
        raise ValueError(f"--grid-shape {text!r}: need at least 2 ranges and 2 aspects")
    return n_range, n_aspect


def cmd_robustness(args) -> int:
    """`evade robustness`: a trained policy (or an open-loop schedule) over a Monte Carlo sample of
    engagements, or a policy over the range x aspect grid (docs/robustness.md)."""
    from evade.experiments import escapability as esc
    from evade.experiments import robustness as rb
    from evade.learners.checkpoint import CheckpointError

    backend = _backend(args)
    try:
        if args.agent and args.schedule:
            raise ValueError("--agent and --schedule: give one, an agent or an open-loop schedule")
        if not args.agent and not args.schedule:
            raise ValueError("give --agent PATH (one or more), or --schedule FILE.json")
        if args.schedule and args.grid:
            raise ValueError("--schedule flies a sample (--samples), not the grid")
        specs = _agent_specs(args.agent)
        samples = args.samples
        if samples < 1:
            raise ValueError(f"--samples {samples} must be >= 1")
        shape = _grid_shape(args.grid_shape)
        if args.grid and len(specs) > 1:
            raise ValueError("--grid flies one agent; compare agents on a sample (--samples)")
        if args.reference and (args.grid or len(specs) > 1):
            raise ValueError("--reference measures one agent's sample (--samples), not a grid or a comparison")
        if args.reference:
            esc.read_reference(Path(args.reference))  # a folder without a study fails before any flight
        for label, path in specs.items():
            if not Path(path).exists():
                raise ValueError(f"--agent {path}: no such run directory or checkpoint file")
    except ValueError as err:
        raise UsageError(str(err)) from err
    out = Path(args.out)
    try:
        if args.schedule:  # an open-loop manoeuvre, measured as a policy is
            scenario = _load_scenario(args.scenario)
            path = args.schedule
            _log(f"evade robustness: the schedule {path}, {samples} engagements (seed {args.seed}) -> {out}")
            result = rb.schedule_robustness(scenario, _load_schedule(path, scenario), out, samples, args.seed,
                                            title=f"Robustness of {path}: {samples} engagements, seed {args.seed}")
            report = {"schedule": path, "samples": samples, "seed": args.seed, "summary": result["summary"]}
        else:
            agents = dict(specs)
            if args.scenario:  # judged by another scenario (its capture radius, its engagement)
                from evade.learners.registry import load_agent

                scenario = _load_scenario(args.scenario)
                agents = {label: load_agent(p, scenario) for label, p in specs.items()}
            path = next(iter(specs.values()))
            if len(specs) > 1:
                _log(f"evade robustness: {len(specs)} agents on {samples} engagements (seed {args.seed}) -> {out}")
                result = rb.compare_robustness(out, agents, samples, args.seed, log=_log, backend=backend)
                report = {"agents": result["rows"]}
            elif args.grid:
                _log(f"evade robustness: {path}, {shape[0]}x{shape[1]} range x aspect grid -> {out}")
                result = rb.robustness_grid(agents[next(iter(agents))], out, shape, log=_log, backend=backend)
                report = {"agent": path, "grid": list(shape), "summary": result["summary"]}
            else:
                _log(f"evade robustness: {path}, {samples} engagements (seed {args.seed}) -> {out}")
                result = rb.robustness(agents[next(iter(agents))], out, samples, args.seed, log=_log, backend=backend)
                report = {"agent": path, "samples": samples, "seed": args.seed, "summary": result["summary"]}
        if args.reference:  # one sample (checked above)
            against = esc.against_reference(result["rows"], Path(args.reference))
            result["paths"] += esc.write_reference(out, against, f"{path} against the escapability study "
                                                                 f"{args.reference}")
            report["reference"] = {**against, "grid": esc.grid_json(against["grid"])}
    except (rb.RobustnessError, CheckpointError, esc.EscapabilityError) as err:
        raise UsageError(str(err)) from err
    for p in result["paths"]:
        _log(f"wrote {p}")
    report["files"] = [str(p) for p in result["paths"]]
    if args.json:
        _print_json(report)
    elif "summary" in report:
        _print_outcome(result["summary"], False, "robustness (deterministic policy)")
        if "reference" in report:
            _print_outcome({k: v for k, v in report["reference"].items() if k not in ("by_factor", "grid")}, False,
                           f"against the per-engagement optimum ({args.reference}; by factor: "
                           f"robustness_reference_factors.md; by range x aspect: reference_heatmap.png)")
    else:
        for row in result["rows"]:
            _print_outcome({k: row[k] for k in ("escape_rate", "escapes", "engagements", "residual_velocity_median_mps",
                                                "residual_velocity_p10_mps", "residual_velocity_p90_mps",
                                                "nominal_residual_velocity_mps")}, False, f"robustness of {row['label']}")
    return 0


def cmd_sweep_ppo(args) -> int:
    from evade.experiments.sweep import SweepError, paper_grid, sweep_ppo
    from evade.learners.checkpoint import CheckpointError
    from evade.learners.ppo import PPOConfig

    backend = _backend(args)
    try:
        if args.grid != "paper":
            raise ValueError(f"--grid {args.grid!r}: only 'paper' (Table 5's 24 configurations) is defined")
        grid = paper_grid()
        if args.only:
            if not all(i.strip().isdigit() for i in args.only.split(",")):
                raise ValueError(f"--only {args.only!r}: expected comma-separated Table 5 indices such as 1,7,13")
            wanted = {int(i) for i in args.only.split(",")}
            unknown = wanted - {c.index for c in grid}
            if unknown:
                raise ValueError(f"--only: no configuration {sorted(unknown)} in the paper grid (1-24)")
            grid = [c for c in grid if c.index in wanted]
        config = _build(PPOConfig, args, arch=grid[0].arch)
        if args.seeds < 1:
            raise ValueError(f"--seeds {args.seeds} must be >= 1")
        if args.checkpoint_every < 1:
            raise ValueError(f"--checkpoint-every {args.checkpoint_every} must be >= 1")
        if args.eval_every < 0:
            raise ValueError(f"--eval-every {args.eval_every} must be >= 0 (0: judge the final policy only)")
        if not args.stall_timeout > 0:
            raise ValueError(f"--stall-timeout {args.stall_timeout} must be positive")
    except ValueError as err:
        raise UsageError(str(err)) from err
    scenario = _load_scenario(args.scenario)
    _log(f"evade sweep ppo: {len(grid)} configurations x {args.seeds} seed(s) x {config.total_steps:,} steps -> {args.out}")
    try:
        sweep_ppo(Path(args.out), scenario, config, grid, seeds=args.seeds, checkpoint_every=args.checkpoint_every,
                  log=_log, stall_timeout_s=args.stall_timeout, eval_every=args.eval_every, backend=backend)
    except (SweepError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    return 0


def _refine_request(args):
    from evade.experiments.refine import RefineRequest
    from evade.learners.checkpoint import resolve

    scenario = {} if args.scenario is None else {"scenario": str(Path(args.scenario).resolve())}
    return flags.from_args(RefineRequest, args, agent=str(resolve(args.agent).resolve()), **scenario)


def cmd_refine(args) -> int:
    from evade.experiments.refine import RefineError, refine
    from evade.learners.checkpoint import CheckpointError

    try:
        request = _refine_request(args)
        _log(f"evade refine: {request.strategy}, G={request.generations}, S={request.candidates}, "
             f"sigma={request.sigma:g} (std {request.std:g}), {request.acceptance} acceptance, seed {request.seed}: "
             f"{request.agent} -> {args.out}")
        summary = refine(Path(args.out), request, chunk=args.chunk, devices=args.devices, log=_log)
    except (RefineError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    if args.json:
        _print_json(summary)
    return 0


def cmd_refine_robust(args) -> int:
    """`evade refine-robust`: the paper's ES with an escape-first fitness over a batch of engagements
    (docs/robustness.md)."""
    from evade.experiments.robust_es import RobustESConfig, RobustESError, robust_es

    config = _build(RobustESConfig, args)
    _log(f"evade refine-robust: G={config.generations}, S={config.candidates}, sigma={config.sigma:g}, "
         f"{config.engagements} engagements of seed {config.sample_seed}"
         f"{f', the next ones every {config.resample_every} generations' if config.resample_every else ''}: "
         f"{args.agent} -> {args.out}")
    try:
        result = robust_es(Path(args.out), args.agent, config, log=_log)
    except RobustESError as err:
        raise UsageError(str(err)) from err
    return _report(args, result, ("best_escapes", "engagements", "best_mean_velocity_mps", "generations_done"))


def _report(args, result: dict, keys: tuple[str, ...]) -> int:
    """A search's written files logged, then its headline keys on stdout (one JSON object with --json,
    else one `key: value` line each)."""
    for p in result["paths"]:
        _log(f"wrote {p}")
    report = {k: result[k] for k in keys}
    if args.json:
        _print_json({**report, "out": args.out})
    else:
        for k, v in report.items():
            print(f"{k}: {v}")
    return 0


def cmd_distill(args) -> int:
    """`evade distill`: behaviour cloning of an escapability study's per-engagement optima into a PPO
    agent's actor (docs/robustness.md)."""
    from evade.experiments.distill import DistillConfig, DistillError, distill

    config = _build(DistillConfig, args)
    _log(f"evade distill: {', '.join(args.reference) or 'no study'} into {args.agent}'s actor, {config.epochs} "
         f"epochs -> {args.out}")
    try:
        result = distill(Path(args.out), args.agent, args.reference, config, log=_log)
    except DistillError as err:
        raise UsageError(str(err)) from err
    return _report(args, result, ("escapable", "expert_escapes_kept", "steps", "expert_velocity_mean_mps",
                                  "final_loss", "training_escapes", "training_velocity_mean_mps"))


def cmd_shield(args) -> int:
    """`evade shield`: an agent flown with the run-time assurance shield over a robustness sample and
    the nominal engagement (docs/robustness.md)."""
    from evade.experiments.shield import ShieldConfig, ShieldError, shield

    config = _build(ShieldConfig, args)
    _log(f"evade shield: {args.agent}, {config.models} models, margin {config.margin_m:g} m, every "
         f"{config.check_every} steps; {args.samples} engagements (seed {args.seed}) -> {args.out}")
    try:
        result = shield(args.agent, Path(args.out), args.samples, args.seed, config,
                        Path(args.reference) if args.reference else None, log=_log)
    except ShieldError as err:
        raise UsageError(str(err)) from err
    return _report(args, result, ("shield", "summary", "nominal") + (("reference",) if args.reference else ()))


def cmd_refine_sweep(args) -> int:
    from evade.experiments.refine import RefineError, refine_sweep_paper, refine_sweep_strategies
    from evade.learners.checkpoint import CheckpointError

    backend = _backend(args)
    try:
        request = _refine_request(args)  # checks the agent and the shared flags
        if args.grid == "paper":
            if args.only and not all(s.strip().isdigit() for s in args.only.split(",")):
                raise RefineError(f"--only {args.only!r}: expected comma-separated setup indices such as 1,5,8")
            only = [int(s) for s in args.only.split(",")] if args.only else None
            _log(f"evade refine-sweep: Table 6's setups{'' if not only else f' {only}'} from {request.agent} -> {args.out}")
            summary = refine_sweep_paper(Path(args.out), request.agent, seed=request.seed, acceptance=request.acceptance,
                                         sigma_is_variance=request.sigma_is_variance, only=only, chunk=args.chunk,
                                         devices=args.devices, log=_log, scenario=request.scenario,
                                         backend=backend)
        elif args.grid == "strategies":
            strategies = args.strategies.split(",") if args.strategies else None
            _log(f"evade refine-sweep: strategies at G={request.generations} x S={request.candidates}, "
                 f"sigma={request.sigma:g} from {request.agent} -> {args.out}")
            summary = refine_sweep_strategies(Path(args.out), request.agent, request.generations, request.candidates,
                                              request.sigma, seed=request.seed, sigma_is_variance=request.sigma_is_variance,
                                              strategies=strategies, chunk=args.chunk, devices=args.devices, log=_log,
                                              scenario=request.scenario, backend=backend)
        else:
            raise RefineError(f"--grid {args.grid!r}: 'paper' (Table 6's 12 setups) or 'strategies' "
                              f"(the evosax strategies beside the elitist search at one budget)")
    except (RefineError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    if args.json:
        _print_json(summary)
    return 0


def cmd_optimize(args) -> int:
    """`evade optimize`: the optimal open-loop escape (docs/optimum.md)."""
    from evade.engagement.optimize import OptimizeConfig, OptimizeError
    from evade.experiments.optimum import OptimumError, find_optimum, run_optimum_stage, warm_starts

    config = _build(OptimizeConfig, args)
    scenario = _load_scenario(args.scenario)
    try:
        warm = warm_starts(args.warm_start, scenario)
    except OptimumError as err:
        raise UsageError(str(err)) from err
    if len(warm) > config.starts:
        raise UsageError(f"--warm-start: {len(warm)} warm starts for --starts {config.starts}; raise --starts")
    _log(f"evade optimize: {config.starts} starts ({len(warm)} warm), seed {config.seed}, levels {config.block_steps} "
         f"steps/block, iterations {config.iterations}, {config.polish_rounds} polish rounds")
    try:
        best = find_optimum(scenario, config, log=_log, warm_starts=warm)
        if args.out:
            for rel in run_optimum_stage(scenario, Path(args.out), config, log=_log, optimum=best)["paths"]:
                _log(f"wrote {Path(args.out) / rel}")
    except (OptimumError, OptimizeError) as err:
        raise UsageError(str(err)) from err
    if args.schedule_out:
        from evade.files import atomic_write

        atomic_write(Path(args.schedule_out), json.dumps(best.schedule.to_dict()) + "\n")
        _log(f"wrote {args.schedule_out} ({len(best.schedule.t_s)} per-step targets; evade simulate --schedule "
             "replays it)")
    _print_outcome(best.outcome, args.json, "optimal open-loop escape (plain simulator)")
    return 0


def cmd_escapability(args) -> int:
    """`evade escapability`: the best open-loop escape of every engagement of a robustness sample
    (docs/robustness.md)."""
    from evade.experiments.escapability import EscapabilityConfig, EscapabilityError, escapability

    config = _build(EscapabilityConfig, args, seed=0)  # --seed is the sample's; the random starts' stays 0
    scenario = _load_scenario(args.scenario)
    domain = None
    if args.nominal:
        from evade.environment.randomize import Domain

        if args.samples != 1:
            raise UsageError(f"--nominal studies one engagement, the nominal one: give --samples 1, not {args.samples}")
        domain = Domain.nominal(scenario)
    warm = [_load_schedule(path, scenario) for path in args.warm_start]
    what = "the nominal engagement" if args.nominal else f"{args.samples} engagements (seed {args.seed})"
    _log(f"evade escapability: {what}, {len(warm)} warm start(s) -> {args.out}")
    try:
        result = escapability(scenario, Path(args.out), args.samples, args.seed, domain, config=config,
                              warm_starts=warm, log=_log)
    except EscapabilityError as err:
        raise UsageError(str(err)) from err
    for p in result["paths"]:
        _log(f"wrote {p}")
    keys = ("engagements", "escapable", "escapable_rate", "optimal_residual_velocity_mean_mps")
    if args.json:
        _print_json({**{k: result["summary"][k] for k in keys}, "out": args.out})
    else:
        _print_outcome(result["summary"], False, "escapability (best open-loop escape per engagement)")
    return 0


def cmd_export(args) -> int:
    """`evade export`: a trained agent's actor alone, as ONNX or .npz."""
    from evade.learners.registry import load_agent
    from evade.experiments.export import ExportError, export_agent
    from evade.learners.checkpoint import CheckpointError

    try:
        agent = load_agent(args.agent)
        out = Path(args.out) if args.out else agent.path.parent / f"actor.{args.format}"
        path = export_agent(agent, out, args.format)
    except (CheckpointError, ExportError) as err:
        raise UsageError(str(err)) from err
    _log(f"evade export: {agent.path} ({agent.algo}) -> {path}")
    print(path)
    return 0


@dataclass(frozen=True)
class Command:
    """A subcommand: its words, its help, what runs it, and the dataclasses whose fields are its flags
    (a field an earlier class declared, or one in `exclude`, is not a flag)."""

    path: tuple[str, ...]
    help: str
    func: Callable[[argparse.Namespace], int]
    sections: tuple[type, ...]
    exclude: frozenset[str] = frozenset()


GROUPS = {"train": "train a learner", "sweep": "train a grid of configurations"}
"""The help of the commands that only group others."""


def commands() -> tuple[Command, ...]:
    from evade.engagement.optimize import OptimizeConfig
    from evade.experiments.distill import DistillConfig
    from evade.experiments.escapability import EscapabilityConfig
    from evade.experiments.refine import RefineRequest
    from evade.experiments.robust_es import RobustESConfig
    from evade.experiments.shield import ShieldConfig
    from evade.learners.ddpg import DDPGConfig
    from evade.learners.ppo import PPOConfig
    from evade.learners.sac import SACConfig

    return (
        Command(("simulate",), "fly one engagement under an open-loop command schedule", cmd_simulate,
                (opt.Simulate,)),
        Command(("train", "ppo"), "PPO (paper eq. 14 learning-rate schedule)", cmd_train, (opt.TrainPPO, PPOConfig)),
        Command(("train", "sac"), "SAC (twin critics, automatic entropy tuning); docs/offpolicy.md", cmd_train,
                (opt.TrainOffPolicy, SACConfig)),
        Command(("train", "ddpg"), "DDPG (deterministic actor, OU or Gaussian exploration noise); docs/offpolicy.md",
                cmd_train, (opt.TrainOffPolicy, DDPGConfig)),
        Command(("sweep", "ppo"), "PPO over Table 5's 24 configurations, batched per architecture", cmd_sweep_ppo,
                (opt.SweepPPO, opt.Backend, PPOConfig), frozenset({"arch", "lr0", "k"})),  # Table 5 sets them
        Command(("evaluate",), "fly a trained agent deterministically through one engagement", cmd_evaluate,
                (opt.Evaluate,)),
        Command(("refine",), "refine a trained agent's actor by the paper's evolution strategy (Tables 6-7)",
                cmd_refine, (RefineRequest, opt.Refine)),
        Command(("refine-robust",), "the paper's ES made robust: an escape-first fitness over a batch of "
                                    "engagements of the robustness domain (docs/robustness.md)", cmd_refine_robust,
                (opt.RefineRobust, RobustESConfig)),
        Command(("distill",), "behaviour cloning of an escapability study's per-engagement optima into a PPO "
                              "agent's actor (docs/robustness.md)", cmd_distill, (opt.Distill, DistillConfig)),
        Command(("refine-sweep",), "Table 6's 12 refinement setups, or the strategies at one budget",
                cmd_refine_sweep, (opt.RefineSweep, RefineRequest, opt.Refine), frozenset({"strategy"})),
        Command(("compare",), "PPO, SAC and DDPG at equal budgets and seeds: Fig. 9 and a table", cmd_compare,
                (opt.Compare,)),
        Command(("reproduce",), "run the paper's pipeline and write its tables and figures", cmd_reproduce,
                (opt.Reproduce, opt.Backend)),
        Command(("optimize",), "the optimal open-loop escape: the upper bound for every policy", cmd_optimize,
                (opt.Optimize, OptimizeConfig)),
        Command(("robustness",), "a trained policy over a Monte Carlo sample of engagements, or a range x aspect "
                                 "grid (docs/robustness.md)", cmd_robustness, (opt.Robustness, opt.Backend)),
        Command(("shield",), "an agent flown with a run-time assurance shield (the pull-up takes over when it "
                             "must) over a robustness sample (docs/robustness.md)", cmd_shield,
                (opt.Shield, ShieldConfig)),
        Command(("escapability",), "the best open-loop escape of every engagement of a robustness sample: which "
                                   "can be escaped, and how fast (docs/robustness.md)", cmd_escapability,
                (opt.Escapability, EscapabilityConfig), frozenset({"polish_rounds"})),
        Command(("export",), "write a trained agent's actor alone, as ONNX or NumPy .npz", cmd_export, (opt.Export,)),
    )


class Parser(argparse.ArgumentParser):
    """argparse's parser, whose own errors (a bad choice, a flag that is not a number) read as ours."""

    def error(self, message):
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"evade: error: {message}\n")


def _title(cls) -> str | None:
    """The argument group of a config's flags; the options of evade.cli.options are the command's own."""
    return None if cls.__module__ == opt.__name__ else f"{cls.__name__} ({cls.__module__})"


def build_parser() -> argparse.ArgumentParser:
    from evade import __version__

    parser = Parser(prog="evade", description="Learned evasion guidance for an escape flight vehicle (Hu et al. 2024).")
    parser.add_argument("--version", action="version", version=f"evade {__version__}")
    subs = {(): parser.add_subparsers(dest="command", required=True)}
    for c in commands():
        for depth in range(1, len(c.path)):
            group = c.path[:depth]
            if group not in subs:
                p = subs[group[:-1]].add_parser(group[-1], help=GROUPS[group[-1]])
                subs[group] = p.add_subparsers(dest="algo", required=True)
        p = subs[c.path[:-1]].add_parser(c.path[-1], help=c.help, description=c.help)
        declared: set[str] = set()
        for cls in c.sections + (opt.Quiet,):
            flags.add_flags(p, cls, c.exclude, _title(cls), declared)
        p.set_defaults(func=c.func, spec=c)
    return parser


def _check_output(flag: str, path: Path, kind: str) -> None:
    """An output path ("dir" or "file") that the command can create or replace, else a UsageError."""
    if kind == "dir" and path.exists() and not path.is_dir():
        raise UsageError(f"{flag} {path}: exists and is not a directory; give a directory")
    if kind == "file" and path.is_dir():
        raise UsageError(f"{flag} {path}: is a directory; give a file name")
    parent = path if kind == "dir" and path.is_dir() else path.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise UsageError(f"{flag} {path}: {parent} is a file, so {path} cannot be created")
    if not os.access(parent, os.W_OK | os.X_OK) or path.exists() and not os.access(path, os.W_OK):
        raise UsageError(f"{flag} {path}: {parent if not path.exists() else path} is not writable")


def check_outputs(command: Command, args) -> None:
    """Every output path of the command (the fields whose metadata says `output`), before any work."""
    for cls in command.sections:
        for f in dataclasses.fields(cls):
            value = getattr(args, f.name, None)
            if "output" in f.metadata and value and f.name not in command.exclude:
                _check_output(flags.flag_of(f), Path(value), f.metadata["output"])


def _resume_command(argv: list[str], spec: Command) -> str:
    """The command line that resumes an interrupted one: the same, plus --resume for `evade train`."""
    extra = ["--resume"] if spec.path[0] == "train" and "--resume" not in argv else []
    return shlex.join(["evade", *argv, *extra])


def main(argv: list[str] | None = None) -> int:
    global QUIET
    from evade.experiments.progress import Progress
    from evade.experiments.training import TrainingInterrupted

    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    QUIET = Progress.quiet = args.quiet
    try:
        check_outputs(args.spec, args)
        return args.func(args)
    except UsageError as err:
        print(f"evade: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except TrainingInterrupted as err:
        print(f"\nevade: {err}\nresume with: {_resume_command(argv, args.spec)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except OSError as err:  # a disk full, a folder made read-only mid-run: no traceback, the file named
        print(f"evade: error: cannot write {err.filename or 'a file'}: {err.strerror or err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"\nevade: interrupted; what finished is kept in its files. Rerun to continue: "
              f"{_resume_command(argv, args.spec)}", file=sys.stderr)
        return EXIT_INTERRUPTED

