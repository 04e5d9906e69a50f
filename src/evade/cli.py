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
    from evade.experiments.reproduce import ReproduceError, budgets, reproduce
    from evade.experiments.sweep import SweepError
    from evade.learners.checkpoint import CheckpointError

    try:
        budgets(args.preset, args.budgets, args.budget)  # bad budgets fail before any work
        scenario = _load_scenario(args.scenario)
        _log(f"evade reproduce: preset {args.preset} -> {args.out}")
        reproduce(Path(args.out), scenario, preset=args.preset, budget_file=args.budgets, overrides=args.budget,
                  force=args.force, log=_log)
    except (ReproduceError, SweepError, CheckpointError) as err:
        raise UsageError(str(err)) from err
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
    try:
        env = _randomized_env(Path(args.out), args.randomize, args.resume)
    except CheckpointError as err:
        raise UsageError(str(err)) from err
    _log(f"evade train ppo: arch {arch}, lr0 {args.lr0}, k {args.k}, {config.total_steps:,} steps "
         f"({config.num_updates} updates of {config.batch_size}), seed {args.seed}"
         f"{', randomised (docs/robustness.md)' if args.randomize else ''} -> {args.out}")
    try:
        result = train_ppo(Path(args.out), scenario, config, args.lr0, args.k, args.seed, resume=args.resume,
                           checkpoint_every=args.checkpoint_every, env=env)
    except (RunError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    _log(f"done: {result['updates']} updates, {result['episodes']} episodes; checkpoint in {args.out}")
    return 0


def _randomized_env(out: Path, randomize: bool, resume: bool):
    """`train ppo --randomize`: the environment over the robustness Domain (None without the flag),
    recorded beside the run's checkpoint (randomization.json) so that loading and resuming rebuild it;
    a resume must agree with how the run was started."""
    from evade.environment.env import EscapeEnv
    from evade.environment.randomize import Domain
    from evade.experiments.evaluation import DOMAIN_FILENAME, run_domain, write_run_domain
    from evade.learners.checkpoint import FILENAME, CheckpointError

    domain = Domain() if randomize else None
    recorded = run_domain(out)
    started = (out / FILENAME).exists()
    if started:
        if resume and recorded != domain:
            how = "without --randomize" if recorded is None else "with --randomize"
            if recorded is not None and domain is not None:
                how = "over another randomisation domain (its randomization.json)"
            raise CheckpointError(f"{out} was trained {how}; resume it the way it was started")
        return None if domain is None else EscapeEnv(domain=domain)
    others = [p for p in out.iterdir() if p.name != DOMAIN_FILENAME] if out.is_dir() else []
    if resume and others:
        return None if domain is None else EscapeEnv(domain=domain)  # train_run refuses it, by name
    if domain is None:
        (out / DOMAIN_FILENAME).unlink(missing_ok=True)  # left by a randomised start that never checkpointed
        return None
    write_run_domain(out, domain)
    return EscapeEnv(domain=domain)


OFFPOLICY_LR0 = {"sac": 3e-4, "ddpg": 1e-3}
"""Default l_B of `evade train sac|ddpg` (constant, k = 0): each algorithm's usual rate (SB3's)."""
OFFPOLICY_FLAGS = {"total_steps": "--steps", "num_envs": "--num-envs", "rollout_steps": "--rollout-steps",
                   "gradient_steps": "--gradient-steps", "buffer_size": "--buffer-size", "noise_std": "--noise-std"}


def _offpolicy_config(algo: str, args, arch):
    from evade.learners.ddpg import DDPGConfig
    from evade.learners.sac import SACConfig

    common = dict(arch=arch, total_steps=args.steps, num_envs=args.num_envs, rollout_steps=args.rollout_steps,
                  gradient_steps=args.gradient_steps, buffer_size=args.buffer_size)
    if algo == "sac":
        return SACConfig(**common)
    return DDPGConfig(**common, noise=args.noise, noise_std=args.noise_std)


def cmd_train_offpolicy(args) -> int:
    """`evade train sac` and `evade train ddpg`: the flags, progress, files and errors of `train ppo`."""
    import jax.numpy as jnp

    from evade.environment.env import EscapeEnv
    from evade.experiments.evaluation import LEARNERS
    from evade.experiments.training import RunError, train_run
    from evade.learners.checkpoint import CheckpointError
    from evade.learners.common import Schedule
    from evade.learners.networks import parse_arch

    algo = args.algo
    lr0 = OFFPOLICY_LR0[algo] if args.lr0 is None else args.lr0
    try:
        arch = parse_arch(args.arch)
        config = _offpolicy_config(algo, args, arch)
        if not lr0 > 0:
            raise ValueError(f"--lr0 {lr0} must be positive")
        if not args.k >= 0:
            raise ValueError(f"--k {args.k} must be >= 0")
        if args.checkpoint_every < 1:
            raise ValueError(f"--checkpoint-every {args.checkpoint_every} must be >= 1")
        if args.eval_every < 0:
            raise ValueError(f"--eval-every {args.eval_every} must be >= 0 (0: no evaluation)")
    except ValueError as err:
        msg = str(err)
        for field, flag in OFFPOLICY_FLAGS.items():  # the config's field names as the flags that set them
            msg = msg.replace(f"{algo}.{field} ", f"{flag} ")
        raise UsageError(msg) from err
    scenario = _load_scenario(args.scenario)
    learner = LEARNERS[algo][0](config, EscapeEnv())
    _log(f"evade train {algo}: arch {arch}, critic {config.critic_arch}, lr0 {lr0:g}, k {args.k:g}, "
         f"{config.total_steps:,} steps ({config.num_updates} updates of {config.batch_size}; {config.num_envs} envs, "
         f"update-to-data {config.gradient_steps}/{config.num_envs}), seed {args.seed} -> {args.out}")
    try:
        result = train_run(Path(args.out), learner, scenario, Schedule(jnp.float32(lr0), jnp.float32(args.k)),
                           args.seed, resume=args.resume, checkpoint_every=args.checkpoint_every,
                           eval_every=args.eval_every or None)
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


def _json_safe(v):
    if isinstance(v, float) and v != v:
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    return v


def cmd_robustness(args) -> int:
    """`evade robustness`: a trained policy over a Monte Carlo sample of engagements, or over the range x
    aspect grid (docs/robustness.md)."""
    from evade.experiments import robustness as rb
    from evade.learners.checkpoint import CheckpointError

    try:
        specs = _agent_specs(args.agent)
        samples = rb.DEFAULT_SAMPLES if args.samples is None else args.samples
        if samples < 1:
            raise ValueError(f"--samples {samples} must be >= 1")
        shape = _grid_shape(args.grid_shape)
        if args.grid and len(specs) > 1:
            raise ValueError("--grid flies one agent; compare agents on a sample (--samples)")
        for label, path in specs.items():
            if not Path(path).exists():
                raise ValueError(f"--agent {path}: no such run directory or checkpoint file")
    except ValueError as err:
        raise UsageError(str(err)) from err
    out = Path(args.out)
    try:
        if len(specs) > 1:
            _log(f"evade robustness: {len(specs)} agents on {samples} engagements (seed {args.seed}) -> {out}")
            result = rb.compare_robustness(out, specs, samples, args.seed, log=_log)
            report = {"agents": [_json_safe(r) for r in result["rows"]]}
        elif args.grid:
            (path,) = specs.values()
            _log(f"evade robustness: {path}, {shape[0]}x{shape[1]} range x aspect grid -> {out}")
            result = rb.robustness_grid(path, out, shape, log=_log)
            report = {"agent": path, "grid": list(shape), "summary": _json_safe(result["summary"])}
        else:
            (path,) = specs.values()
            _log(f"evade robustness: {path}, {samples} engagements (seed {args.seed}) -> {out}")
            result = rb.robustness(path, out, samples, args.seed, log=_log)
            report = {"agent": path, "samples": samples, "seed": args.seed, "summary": _json_safe(result["summary"])}
    except (rb.RobustnessError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    for p in result["paths"]:
        _log(f"wrote {p}")
    report["files"] = [str(p) for p in result["paths"]]
    if args.json:
        print(json.dumps(report))
    elif "summary" in report:
        _print_outcome(result["summary"], False, "robustness (deterministic policy)")
    else:
        for row in result["rows"]:
            _print_outcome({k: row[k] for k in ("escape_rate", "escapes", "engagements", "residual_velocity_median_mps",
                                                "residual_velocity_p10_mps", "residual_velocity_p90_mps",
                                                "nominal_residual_velocity_mps")}, False, f"robustness of {row['label']}")
    return 0


def _ppo_config(args, arch):
    from evade.learners.ppo import PPOConfig

    extra = {k: getattr(args, k) for k in ("gae_lambda", "init_log_std", "final_log_std", "anneal_fraction", "bound_coef",
                                          "pe_weight", "pv_weight", "pv_mode")
             if getattr(args, k, None) is not None}
    return PPOConfig(arch=arch, total_steps=args.steps, num_envs=args.num_envs, rollout_steps=args.rollout_steps,
                     **extra)


def _add_ppo_tuning(p) -> None:
    """PPOConfig fields a reward or exploration study changes (defaults and reasons: PPOConfig)."""
    g = p.add_argument_group("PPO tuning (defaults: evade.learners.ppo.PPOConfig)")
    g.add_argument("--gae-lambda", type=float, help="GAE lambda (default 1.0)")
    g.add_argument("--init-log-std", type=float, help="initial log-std of the policy (default 0.0)")
    g.add_argument("--final-log-std", type=float,
                   help="anneal the log-std (not learned) linearly to this value (default: learned)")
    g.add_argument("--anneal-fraction", type=float, help="fraction of --steps over which it anneals (default 1.0)")
    g.add_argument("--bound-coef", type=float, help="penalty on the policy mean outside [-1, 1] (default 0)")
    g.add_argument("--pe-weight", type=float, help="weight of R_pe, eq. 13 (default 0.01)")
    g.add_argument("--pv-weight", type=float, help="weight of R_pv, eq. 12; > 0 flies the virtual engagement (default 0)")
    g.add_argument("--pv-mode", choices=("potential", "prospective", "none"), help="how R_pv is formed")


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
                  log=_log, stall_timeout_s=args.stall_timeout, eval_every=args.eval_every)
    except (SweepError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    return 0


def _refine_request(args, **overrides):
    from evade.experiments.refine import RefineRequest
    from evade.learners.checkpoint import resolve

    fields = {"agent": str(resolve(args.agent).resolve()), "seed": args.seed, "sigma_is_variance": args.sigma_is_variance,
              "acceptance": args.acceptance}
    for name in ("generations", "candidates", "sigma", "strategy"):
        if getattr(args, name, None) is not None:
            fields[name] = getattr(args, name)
    return RefineRequest(**(fields | overrides))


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
        print(json.dumps(summary))
    return 0


def cmd_refine_sweep(args) -> int:
    from evade.experiments.refine import RefineError, refine_sweep_paper, refine_sweep_strategies
    from evade.learners.checkpoint import CheckpointError

    try:
        request = _refine_request(args)  # checks the agent and the shared flags
        if args.grid == "paper":
            if args.only and not all(s.strip().isdigit() for s in args.only.split(",")):
                raise RefineError(f"--only {args.only!r}: expected comma-separated setup indices such as 1,5,8")
            only = [int(s) for s in args.only.split(",")] if args.only else None
            _log(f"evade refine-sweep: Table 6's setups{'' if not only else f' {only}'} from {request.agent} -> {args.out}")
            summary = refine_sweep_paper(Path(args.out), request.agent, seed=request.seed, acceptance=request.acceptance,
                                         sigma_is_variance=request.sigma_is_variance, only=only, chunk=args.chunk,
                                         devices=args.devices, log=_log)
        elif args.grid == "strategies":
            strategies = args.strategies.split(",") if args.strategies else None
            _log(f"evade refine-sweep: strategies at G={request.generations} x S={request.candidates}, "
                 f"sigma={request.sigma:g} from {request.agent} -> {args.out}")
            summary = refine_sweep_strategies(Path(args.out), request.agent, request.generations, request.candidates,
                                              request.sigma, seed=request.seed, sigma_is_variance=request.sigma_is_variance,
                                              strategies=strategies, chunk=args.chunk, devices=args.devices, log=_log)
        else:
            raise RefineError(f"--grid {args.grid!r}: 'paper' (Table 6's 12 setups) or 'strategies' "
                              f"(the evosax strategies beside the elitist search at one budget)")
    except (RefineError, CheckpointError) as err:
        raise UsageError(str(err)) from err
    if args.json:
        print(json.dumps(summary))
    return 0


def _add_refine_flags(p, budget_defaults: bool) -> None:
    p.add_argument("--agent", required=True, metavar="PATH", help="the start: a run's --out directory or its checkpoint")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (rerun the same command to resume)")
    if budget_defaults:
        p.add_argument("--generations", type=int, default=200, metavar="G", help="G_max, generations (default 200)")
        p.add_argument("--candidates", type=int, default=200, metavar="S", help="S_max, candidates per generation (default 200)")
        p.add_argument("--sigma", type=float, default=0.1, help="perturbation sigma, Table 3 (default 0.1)")
    p.add_argument("--sigma-is-variance", action="store_true",
                   help="read sigma as the variance (Table 3's wording): std = sqrt(sigma); default: sigma is the std")
    p.add_argument("--acceptance", default="sequential", choices=("sequential", "generation"),
                   help="sequential (default): each candidate against the best so far, in order; generation: the "
                        "generation's best against the parent (docs/es.md)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=int, metavar="N", help="candidates flown together per device (speed only; default: as many as fit "
                        "the L2 cache, 2 for a 256x3 actor)")
    p.add_argument("--devices", type=int, metavar="N", help="host devices (cores) to spread candidates over (default all)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")


def cmd_optimize(args) -> int:
    """`evade optimize`: the optimal open-loop escape (docs/optimum.md)."""
    from evade.engagement.optimize import OptimizeConfig, OptimizeError
    from evade.experiments.optimum import OptimumError, find_optimum, run_optimum_stage

    try:
        kw = {}
        if args.iterations:
            kw["iterations"] = tuple(int(s) for s in args.iterations.split(","))
        config = OptimizeConfig(starts=args.starts, seed=args.seed, polish_rounds=args.polish_rounds, **kw)
    except ValueError as err:
        raise UsageError(f"evade optimize: {err}") from err
    scenario = _load_scenario(args.scenario)
    warm = _warm_starts(args.warm_start or [], scenario)
    if len(warm) > config.starts:
        raise UsageError(f"--warm-start: {len(warm)} warm starts for --starts {config.starts}; raise --starts")
    _log(f"evade optimize: {config.starts} starts ({len(warm)} warm), seed {config.seed}, levels {config.block_steps} "
         f"steps/block, iterations {config.iterations}, {config.polish_rounds} polish rounds")
    try:
        opt = find_optimum(scenario, config, log=_log, warm_starts=warm)
        if args.out:
            for rel in run_optimum_stage(scenario, Path(args.out), config, log=_log, optimum=opt)["paths"]:
                _log(f"wrote {Path(args.out) / rel}")
    except (OptimumError, OptimizeError) as err:
        raise UsageError(str(err)) from err
    if args.schedule_out:
        from evade.experiments.tables import atomic_write

        atomic_write(Path(args.schedule_out), json.dumps(opt.schedule.to_dict()) + "\n")
        _log(f"wrote {args.schedule_out} ({len(opt.schedule.t_s)} per-step targets; evade simulate --schedule "
             "replays it)")
    _print_outcome(opt.outcome, args.json, "optimal open-loop escape (plain simulator)")
    return 0


def _warm_starts(paths: list[str], scenario) -> list:
    """`--warm-start PATH`: a schedule file (.json) flown by the simulator, or an agent (a run
    directory or checkpoint) flown deterministically; each flight's commands seed one start."""
    from evade.engagement import simulate as sim
    from evade.experiments.evaluation import fly_agent, load_agent
    from evade.learners.checkpoint import CheckpointError

    flights = []
    for path in paths:
        try:
            if path.endswith(".json"):
                flights.append(sim.fly(scenario, _load_schedule(path, scenario)))
            else:
                agent = load_agent(path)
                if agent.scenario.config != scenario.config:
                    raise UsageError(f"--warm-start {path}: the agent was trained on another scenario")
                flights.append(fly_agent(agent))
        except CheckpointError as err:
            raise UsageError(f"--warm-start {path}: {err}") from err
    return flights


def cmd_export(args) -> int:
    """`evade export`: a trained agent's actor alone, as ONNX or .npz."""
    from evade.experiments.evaluation import load_agent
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
    ppo.add_argument("--randomize", action="store_true",
                     help="train over the robustness distribution of engagements (range, aspect, heading, the "
                          "EFV's altitude and speed, the PFV's N', b and lag, observation noise; docs/robustness.md)")
    _add_ppo_tuning(ppo)
    ppo.set_defaults(func=cmd_train_ppo)

    for algo, title in (("sac", "SAC (twin critics, automatic entropy tuning)"),
                        ("ddpg", "DDPG (deterministic actor, OU or Gaussian exploration noise)")):
        op = train_sub.add_parser(algo, help=f"{title}; docs/offpolicy.md")
        op.add_argument("--arch", default="256,256,256", help="actor hidden layers (Table 1), e.g. 64,64")
        op.add_argument("--lr0", type=float, default=None,
                        help=f"l_B of eq. 14 (default {OFFPOLICY_LR0[algo]:g}, held constant by --k 0)")
        op.add_argument("--k", type=float, default=0.0, help="exponent k of eq. 14 (default 0: constant rate)")
        op.add_argument("--steps", type=int, default=3_500_000, help="environment steps S_T (default 3.5M)")
        op.add_argument("--seed", type=int, default=0)
        op.add_argument("--num-envs", type=int, default=32, help="parallel environments")
        op.add_argument("--rollout-steps", type=int, default=128,
                        help="vector steps per update (the unit of --checkpoint-every)")
        op.add_argument("--gradient-steps", type=int, default=2,
                        help="gradient steps per vector step (update-to-data ratio: this / --num-envs)")
        op.add_argument("--buffer-size", type=int, default=1_000_000,
                        help="replay capacity in transitions (~77 bytes each, on the device and in the checkpoint)")
        if algo == "ddpg":
            op.add_argument("--noise", choices=("ou", "gaussian"), default="ou", help="exploration noise")
            op.add_argument("--noise-std", type=float, default=0.3, help="std of the exploration noise")
        op.add_argument("--checkpoint-every", type=int, default=10, metavar="N", help="updates between checkpoints")
        op.add_argument("--eval-every", type=int, default=10, metavar="N",
                        help="updates between deterministic evaluations (evaluations.csv, best.msgpack; 0: none)")
        op.add_argument("--scenario", metavar="FILE.toml", help="scenario config (default: the scenario page's)")
        op.add_argument("--out", required=True, metavar="DIR", help="run directory")
        op.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
        op.set_defaults(func=cmd_train_offpolicy)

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
    sp.add_argument("--eval-every", type=int, default=1, metavar="N",
                    help="updates between deterministic evaluations; a member's result is its best (default 1; "
                         "0: the final policy)")
    sp.add_argument("--scenario", metavar="FILE.toml", help="scenario config (default: the scenario page's)")
    sp.add_argument("--out", required=True, metavar="DIR", help="sweep directory (rerun to resume)")
    sp.add_argument("--stall-timeout", type=float, default=900.0, metavar="S",
                    help="restart a worker (from its checkpoint) after S seconds without progress")
    _add_ppo_tuning(sp)
    sp.set_defaults(func=cmd_sweep_ppo)

    ev = sub.add_parser("evaluate", help="fly a trained agent deterministically through one engagement")
    ev.add_argument("--agent", required=True, metavar="PATH", help="a run's --out directory or its checkpoint file")
    ev.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ev.add_argument("--plot", metavar="DIR", help="write trajectory, distance and command figures (PNG)")
    ev.set_defaults(func=cmd_evaluate)

    rf = sub.add_parser("refine", help="refine a trained agent's actor by the paper's evolution strategy (Tables 6-7)")
    _add_refine_flags(rf, budget_defaults=True)
    rf.add_argument("--strategy", default="elitist", choices=("elitist", "open_es", "snes", "pgpe", "sep_cma_es"),
                    help="elitist (the paper's, default) or an evosax strategy under the same never-worse archive")
    rf.set_defaults(func=cmd_refine)

    rs = sub.add_parser("refine-sweep", help="Table 6's 12 refinement setups, or the strategies at one budget")
    rs.add_argument("--grid", default="paper", help="paper (Table 6's setups, default) or strategies")
    rs.add_argument("--only", metavar="I,J,...", help="--grid paper: only these Table 6 setups (1-12)")
    rs.add_argument("--strategies", metavar="A,B,...", help="--grid strategies: which (default all: elitist, open_es, "
                                                            "snes, pgpe, sep_cma_es)")
    _add_refine_flags(rs, budget_defaults=False)
    rs.add_argument("--generations", type=int, default=50, metavar="G", help="--grid strategies: generations (default 50)")
    rs.add_argument("--candidates", type=int, default=50, metavar="S", help="--grid strategies: candidates (default 50)")
    rs.add_argument("--sigma", type=float, default=0.1, help="--grid strategies: sigma (default 0.1)")
    rs.set_defaults(func=cmd_refine_sweep)

    cmp_ = sub.add_parser("compare", help="PPO, SAC and DDPG at equal budgets and seeds: Fig. 9 and a table")
    cmp_.add_argument("--algos", default="ppo,sac,ddpg", help="comma-separated learners (default ppo,sac,ddpg)")
    cmp_.add_argument("--steps", type=int, default=3_500_000, help="environment steps per learner (default 3.5M)")
    cmp_.add_argument("--seed", type=int, default=0, help="the seed of every learner")
    cmp_.add_argument("--run", action="append", metavar="ALGO=PATH",
                      help="take a finished run instead of training (repeatable), e.g. ppo=runs/sweep/best")
    cmp_.add_argument("--checkpoint-every", type=int, default=10, metavar="N", help="updates between checkpoints")
    cmp_.add_argument("--eval-every", type=int, default=10, metavar="N", help="updates between evaluations")
    cmp_.add_argument("--window", type=int, default=20, help="moving-average window of the curves, in episodes")
    cmp_.add_argument("--scenario", metavar="FILE.toml", help="scenario config (default: the scenario page's)")
    cmp_.add_argument("--out", required=True, metavar="DIR", help="comparison folder (rerun to resume)")
    cmp_.set_defaults(func=cmd_compare)

    rep = sub.add_parser("reproduce", help="run the paper's pipeline and write its tables and figures")
    rep.add_argument("--out", default="results", metavar="DIR", help="output folder (default: results/)")
    rep.add_argument("--scenario", metavar="FILE.toml", help="scenario config (default: the scenario page's)")
    rep.add_argument("--preset", default="quick", help="smoke (<= 3 min), quick (default, <= 20 min) or paper")
    rep.add_argument("--budgets", metavar="FILE.toml", help="budget overrides: [ppo], [baselines], [es] tables")
    rep.add_argument("--budget", action="append", default=[], metavar="KEY=VALUE",
                     help="one budget override, e.g. ppo.steps=200000 or ppo.configs=[1,7] (repeatable)")
    rep.add_argument("--force", action="append", default=[], metavar="STAGE",
                     help="rerun this stage even if it finished (repeatable)")
    rep.set_defaults(func=cmd_reproduce)

    opt = sub.add_parser("optimize", help="the optimal open-loop escape: the upper bound for every policy")
    opt.add_argument("--starts", type=int, default=32, help="random starts, optimised as one batch (default 32)")
    opt.add_argument("--seed", type=int, default=0, help="seed of the random starts")
    opt.add_argument("--iterations", metavar="N,N,N,N",
                     help="Adam iterations of each control-grid level (default 120,80,60,60)")
    opt.add_argument("--polish-rounds", type=int, default=20, metavar="N",
                     help="rounds of constraint-tangent line search after the last level (default 20)")
    opt.add_argument("--warm-start", action="append", metavar="PATH",
                     help="seed a start with this flight's commands: an agent (run directory or checkpoint) or a "
                          "schedule (.json); repeatable. The optimum is then at least as good as each")
    opt.add_argument("--scenario", metavar="FILE.toml", help="scenario config (default: the scenario page's)")
    opt.add_argument("--json", action="store_true", help="print the optimum's `evade simulate --json` object")
    opt.add_argument("--schedule-out", metavar="FILE.json", help="write the optimum's per-step command schedule")
    opt.add_argument("--out", metavar="DIR",
                     help="also write the tables (optimum, classical baselines), schedules and figures there")
    opt.set_defaults(func=cmd_optimize)

    rob = sub.add_parser("robustness", help="a trained policy over a Monte Carlo sample of engagements, or a "
                                            "range x aspect grid (docs/robustness.md)")
    rob.add_argument("--agent", required=True, action="append", metavar="PATH",
                     help="a run's --out directory or checkpoint file; repeat as LABEL=PATH to compare agents on one "
                          "sample (robustness_compare.csv/md)")
    what = rob.add_mutually_exclusive_group()
    what.add_argument("--samples", type=int, metavar="N", help="engagements in the Monte Carlo sample (default 256)")
    what.add_argument("--grid", action="store_true",
                      help="fly the range x aspect grid instead, other factors nominal (heatmap.png)")
    rob.add_argument("--grid-shape", default="11x13", metavar="RxA", help="ranges x aspects of --grid (default 11x13)")
    rob.add_argument("--seed", type=int, default=1,
                     help="seed of the sample (default 1; its stream is one no training run draws from)")
    rob.add_argument("--out", default="robustness", metavar="DIR", help="output folder (default: robustness/)")
    rob.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    rob.set_defaults(func=cmd_robustness)

    exp = sub.add_parser("export", help="write a trained agent's actor alone, as ONNX or NumPy .npz")
    exp.add_argument("--agent", required=True, metavar="PATH", help="a run's --out directory or its checkpoint file")
    exp.add_argument("--format", choices=("onnx", "npz"), default="onnx", help="onnx (default) or npz")
    exp.add_argument("--out", metavar="FILE", help="output file (default: actor.<format> beside the checkpoint)")
    exp.set_defaults(func=cmd_export)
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
