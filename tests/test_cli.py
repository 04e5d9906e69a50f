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
