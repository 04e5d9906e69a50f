"""The `evade` command line. Every bad input ends with a message that names the problem and exit
code 2; logs go to stderr, so `--json` output on stdout is exactly one JSON object."""

from __future__ import annotations

import argparse
import json
import sys
import time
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
    out = traj.outcome
    if args.json:
        print(json.dumps(out))
    else:
        width = max(len(k) for k in out)
        print("engagement outcome")
        for k, v in out.items():
            print(f"  {k:<{width}}  {v:.9g}" if isinstance(v, float) else f"  {k:<{width}}  {v}")
    return 0


def cmd_reproduce(args) -> int:
    from evade.experiments.reproduce import reproduce

    reproduce(Path(args.out), _load_scenario(args.scenario), log=_log)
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
