"""The command line: `evade simulate` output and errors (`evade reproduce`: tests/test_reproduce.py)."""

import json
import subprocess
import sys

import pytest

import evade  # noqa: F401
from evade.cli import main

KEYS = [
    "evasion_distance_m", "cpa_distance_m", "residual_velocity_mps", "cpa_residual_velocity_mps",
    "time_s", "steps", "escaped", "crashed", "truncated", "pursuer_speed_mps",
]


def test_simulate_json_is_one_object_with_the_keys(capsys):
    assert main(["simulate", "--json"]) == 0
    out = capsys.readouterr().out
    data = json.loads(out)  # exactly one object: json.loads rejects trailing text
    assert list(data) == KEYS
    # No manoeuvre: captured (scenario page: evasion < 1 m, closest approach < 0.1 m).
    assert data["evasion_distance_m"] < 1.0 and data["cpa_distance_m"] < 0.1
    assert data["escaped"] is False and data["crashed"] is False and data["truncated"] is False
    assert data["time_s"] == pytest.approx((data["steps"] - 1) * 0.01, abs=1e-12)


def test_simulate_schedule_table_and_plots(tmp_path, capsys):
    schedule = tmp_path / "pull.json"
    schedule.write_text(json.dumps({"t_s": [0.0], "alpha_deg": [16.0], "heel_deg": [-0.3755]}))
    assert main(["simulate", "--schedule", str(schedule), "--plot", str(tmp_path / "fig")]) == 0
    out = capsys.readouterr().out
    rows = dict(line.split() for line in out.splitlines()[1:])
    assert float(rows["evasion_distance_m"]) > 30.0 and rows["escaped"] == "True"
    for name in ("trajectory", "distance", "commands"):
        png = tmp_path / "fig" / f"engagement_{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "content, needle",
    [
        (None, "cannot read schedule file"),
        ("{not json", "not valid JSON"),
        ('{"t_s": [0], "alpha_deg": [16]}', "missing heel_deg"),
        ('{"t_s": [0], "alpha_deg": [20], "heel_deg": [0]}', "alpha_deg[0] = 20.0 is outside the command range"),
        ('{"t_s": [1, 0.5], "alpha_deg": [1, 2], "heel_deg": [0, 0]}', "t_s must increase"),
        ('{"t_s": [0], "alpha_deg": [1], "heel_deg": [0], "beta": [1]}', "unknown schedule key(s) beta"),
    ],
)
def test_bad_schedule_exits_2_and_names_the_problem(tmp_path, capsys, content, needle):
    path = tmp_path / "s.json"
    if content is not None:
        path.write_text(content)
    assert main(["simulate", "--schedule", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert needle in captured.err and str(path) in captured.err


@pytest.mark.parametrize(
    "content, needle",
    [
        (None, "cannot read scenario file"),
        ("[pfv\nnav_ratio = 4", "not valid TOML"),
        ("[pfv]\nnav_ratio = 99", "pfv.nav_ratio = 99 is outside the allowed range [0.1, 20.0]"),
        ("[pfv]\nnavratio = 4", "unknown key pfv.navratio"),
        ("[pursuer]\nnav_ratio = 4", "unknown section [pursuer]"),
    ],
)
def test_bad_scenario_exits_2_and_names_the_field(tmp_path, capsys, content, needle):
    path = tmp_path / "s.toml"
    if content is not None:
        path.write_text(content)
    assert main(["simulate", "--scenario", str(path)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and needle in captured.err


def test_scenario_file_changes_the_engagement(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text("[simulation]\nmax_time_s = 5.0\n")
    assert main(["simulate", "--scenario", str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["truncated"] is True and data["steps"] == 500 and data["time_s"] == pytest.approx(5.0)


def test_entry_point_keeps_stdout_pure_and_exit_code(tmp_path):
    """The installed console script: logs on stderr, one JSON object on stdout, 2 on bad input."""
    exe = [sys.executable, "-m", "evade.cli"]
    ok = subprocess.run(exe + ["simulate", "--json"], capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert list(json.loads(ok.stdout)) == KEYS and "evade simulate" in ok.stderr
    bad = subprocess.run(exe + ["simulate", "--schedule", str(tmp_path / "none.json")],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and bad.stdout == "" and "evade: error:" in bad.stderr


@pytest.mark.parametrize("value, kept", [("0", 0.0), ("1.5", 1.5), ("abc", None), ("-1", None), ("nan", None),
                                         ("inf", None), ("", None)])
def test_the_compile_cache_threshold_is_read_and_checked(value, kept):
    """EVADE_JAX_CACHE_MIN_COMPILE_S sets the shortest compile the cache keeps (seconds, finite, >= 0);
    anything else is refused with the variable named. This process's cache took it from the
    environment (scripts/test.sh sets 0)."""
    import os

    import jax

    if kept is None:
        with pytest.raises(ValueError, match=f"EVADE_JAX_CACHE_MIN_COMPILE_S={value!r}: expected a finite number"):
            evade.cache_min_compile_s(value)
    else:
        assert evade.cache_min_compile_s(value) == kept
    if jax.config.jax_compilation_cache_dir:  # the cache is on (EVADE_JAX_CACHE is not "off")
        assert jax.config.jax_persistent_cache_min_compile_time_secs == \
            evade.cache_min_compile_s(os.environ.get("EVADE_JAX_CACHE_MIN_COMPILE_S", "0.5"))


# --- flags built from the config dataclasses (evade.cli.flags) -----------------------------------

import dataclasses  # noqa: E402

from evade.cli import build_parser, commands  # noqa: E402
from evade.cli.flags import flag_of  # noqa: E402


def _parse(argv):
    return build_parser().parse_args(argv)


def test_every_flag_default_is_its_dataclass_default():
    """Each command's flags are its dataclasses' fields: same names, same defaults, nothing by hand."""
    required = {"out": "x", "agent": "x"}
    for c in commands():
        argv = list(c.path)
        seen = set()
        for cls in c.sections:
            for f in dataclasses.fields(cls):
                if f.name in required and f.default is dataclasses.MISSING and \
                        f.default_factory is dataclasses.MISSING and f.name not in seen:
                    argv += [flag_of(f), required[f.name]]
                seen.add(f.name)
        args = _parse(argv)
        declared = set()
        for cls in c.sections:
            for f in dataclasses.fields(cls):
                if f.name in c.exclude or f.name in declared or f.default is dataclasses.MISSING and \
                        f.default_factory is dataclasses.MISSING:
                    declared.add(f.name)
                    continue
                declared.add(f.name)
                default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
                assert getattr(args, f.name) == default, (c.path, f.name)


def test_config_flags_keep_their_names_and_choices():
    from evade.environment.env import PV_MODES
    from evade.learners.ddpg import NOISES
    from evade.learners.es import ACCEPTANCE_RULES, STRATEGIES

    p = build_parser()
    sub = {a.dest: a for a in p._subparsers._group_actions}["command"].choices
    ppo = sub["train"]._subparsers._group_actions[0].choices["ppo"]
    opts = {s: a for a in ppo._actions for s in a.option_strings}
    assert tuple(opts["--pv-mode"].choices) == tuple(PV_MODES) and opts["--steps"].dest == "total_steps"
    ddpg = sub["train"]._subparsers._group_actions[0].choices["ddpg"]
    assert tuple({s: a for a in ddpg._actions for s in a.option_strings}["--noise"].choices) == tuple(NOISES)
    refine = {s: a for a in sub["refine"]._actions for s in a.option_strings}
    assert tuple(refine["--strategy"].choices) == tuple(STRATEGIES)
    assert tuple(refine["--acceptance"].choices) == tuple(ACCEPTANCE_RULES)
    for flag in ("--arch", "--lr0", "--k", "--num-envs", "--rollout-steps", "--checkpoint-every", "--seed",
                 "--scenario", "--out", "--resume", "--randomize", "--gae-lambda", "--init-log-std",
                 "--final-log-std", "--anneal-fraction", "--bound-coef", "--pe-weight", "--pv-weight"):
        assert flag in opts, flag


def test_per_algorithm_schedule_defaults():
    assert (_parse(["train", "ppo", "--out", "x"]).lr0, _parse(["train", "ppo", "--out", "x"]).k) == (1e-3, 2.0)
    assert (_parse(["train", "sac", "--out", "x"]).lr0, _parse(["train", "sac", "--out", "x"]).k) == (3e-4, 0.0)
    assert (_parse(["train", "ddpg", "--out", "x"]).lr0, _parse(["train", "ddpg", "--out", "x"]).k) == (1e-3, 0.0)
    a = _parse(["sweep", "ppo", "--out", "x"])
    assert not hasattr(a, "arch") and not hasattr(a, "lr0")  # Table 5 sets them
    assert _parse(["refine-sweep", "--agent", "a", "--out", "x"]).generations == 50
    assert _parse(["refine", "--agent", "a", "--out", "x"]).generations == 200


@pytest.mark.parametrize("argv, needle", [
    (["train", "ppo", "--steps", "100"], "--steps = 100 is less than one update (4096)"),
    (["train", "ppo", "--num-envs", "0"], "--num-envs = 0 must be a positive integer"),
    (["train", "ppo", "--minibatches", "3"], "--minibatches = 3 must divide"),
    (["train", "ppo", "--lr0", "0"], "--lr0 = 0.0 must be positive"),
    (["train", "sac", "--k", "-1"], "--k = -1.0 must be >= 0"),
    (["train", "ppo", "--arch", "0,4"], "--arch = (0, 4): each layer size must be between 1 and 4096"),
    (["train", "ddpg", "--gamma", "1.5"], "--gamma = 1.5 must be in (0.0, 1.0]"),
    (["optimize", "--starts", "0"], "--starts = 0 must be >= 1"),
    (["optimize", "--iterations", "1,2"], "--iterations = (1, 2): block_steps"),
])
def test_a_bad_value_names_the_flag_typed(tmp_path, capsys, argv, needle):
    assert main(argv + (["--out", str(tmp_path / "r")] if argv[0] == "train" else [])) == 2
    err = capsys.readouterr().err
    assert err.startswith("evade: error:") and needle in err


@pytest.mark.parametrize("argv", [
    ["train", "ppo", "--gamma", "nan"], ["train", "sac", "--lr0", "inf"], ["optimize", "--penalty", "inf"],
    ["train", "ppo", "--steps", "many"], ["train", "ppo", "--arch", "64,x"], ["train", "ppo", "--pv-mode", "wild"],
])
def test_argparse_errors_read_as_ours_and_reject_non_finite_numbers(tmp_path, capsys, argv):
    with pytest.raises(SystemExit) as exc:
        main(argv + ["--out", str(tmp_path / "r")] if argv[0] == "train" else argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "evade: error: argument " + argv[-2] in err


def test_help_reads_for_every_command(capsys):
    for c in commands():
        with pytest.raises(SystemExit) as exc:
            main(list(c.path) + ["--help"])
        assert exc.value.code == 0
        out = capsys.readouterr().out
        assert out.startswith("usage: evade " + " ".join(c.path)) and "(default: None)" not in out
