"""Distillation of per-engagement optima (evade.experiments.distill, `evade distill`): the expert's
actions by hand; the environment re-flies each escape of the study to the plain simulator's outcome
and yields the observations `evade robustness` flies from; distilling the full pull-up gives the full
pull-up back; the CLI's result, its reuse, and the requests it refuses.

The study here is written by hand: the full pull-up from t_0, one command per step, flown by the
plain simulator in each engagement of a small robustness sample (`schedule_robustness`), in the
format `evade escapability --out` writes (request.json, escapability.csv, schedules/)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import evade  # noqa: F401  (64-bit mode before jax)

from evade.cli import main
from evade.engagement.scenario import build_scenario
from evade.engagement.schedule import Schedule
from evade.environment.randomize import Domain
from evade.experiments import distill as ds
from evade.experiments import escapability as esc
from evade.experiments import robustness as rb
from evade.files import write_json
from evade.learners.registry import load_agent

START = Path(__file__).resolve().parents[1] / "docs" / "results" / "agents" / "es_table6_best"
SAMPLES, SEED = 4, 1
FIT = ds.DistillConfig(epochs=200, batch_size=256, learning_rate=3e-3, fresh=True)


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


def pull_up(scenario, n: int) -> Schedule:
    """The full pull-up as one command per step: alpha up at the rate limit to its limit, heel held."""
    c, e = scenario.config.initial, scenario.config.efv
    alpha = np.minimum(c.efv_alpha_deg + e.rate_limit_deg_per_step * np.arange(1, n + 1), e.alpha_limit_deg)
    return Schedule(tuple(round(i * scenario.config.simulation.dt_s, 9) for i in range(n)),
                    tuple(float(a) for a in alpha), (c.efv_heel_deg,) * n)


@pytest.fixture(scope="module")
def study(scenario, tmp_path_factory):
    """A study whose every answer is the full pull-up: (folder, its rows as `schedule_robustness`
    flew them)."""
    out = tmp_path_factory.mktemp("pull_study")
    n = 2400
    rows = rb.schedule_robustness(scenario, pull_up(scenario, n), None, SAMPLES, SEED)["rows"]
    steps = np.asarray(rows["steps"])
    columns = {c: np.asarray(rows[c]) for c in rb.DRAWN_COLUMNS}
    escaped = np.asarray(rows["escaped"], bool)
    columns.update(escapable=escaped, largest_evasion_distance_m=np.asarray(rows["evasion_distance_m"]),
                   optimal_residual_velocity_mps=np.where(escaped, rows["residual_velocity_mps"], np.nan),
                   optimal_evasion_distance_m=np.where(escaped, rows["evasion_distance_m"], np.nan),
                   optimal_time_s=np.where(escaped, rows["time_s"], np.nan), optimal_steps=np.where(escaped, steps, 0),
                   schedule=np.array([f"schedules/e{i:05d}.json" if e else "" for i, e in enumerate(escaped)]))
    for i in np.flatnonzero(escaped):
        write_json(out / columns["schedule"][i], pull_up(scenario, int(steps[i])).to_dict(), indent=None)
    rb.write_rows(out / "escapability.csv", columns, esc.COLUMNS)
    write_json(out / "request.json", {"samples": SAMPLES, "seed": SEED, "scenario": scenario.config.to_dict(),
                                      "domain": Domain().to_dict()})
    assert 0 < escaped.sum() < SAMPLES  # the sample holds escapes and captures of the pull-up
    return out, rows


def test_expert_actions_by_hand():
    """Each step's command change over the rate limit, from the initial command; clipped (a degree
    file's rounding can exceed the limit by a hair); holding (0) after the history."""
    r = 1e-3
    c0 = np.array([0.10, 0.00])
    cmds = np.array([[0.101, 0.0], [0.102, -0.0005], [0.102, -0.0005 - r * (1 + 1e-9)]])
    a = ds.expert_actions(cmds, c0, r, 5)
    np.testing.assert_allclose(a, [[1, 0], [1, -0.5], [0, -1], [0, 0], [0, 0]], atol=1e-9)
    assert a[2, 1] == -1.0
    assert ds.expert_actions(cmds, c0, r, 2).shape == (2, 2)
    with pytest.raises(ds.DistillError, match=r"\(steps, 2\)"):
        ds.expert_actions(cmds[:, 0], c0, r, 5)


def test_a_study_with_a_larger_capture_radius_is_a_margin(study, scenario, tmp_path):
    """A study of the agent's scenario with a larger capture radius is read as its own: the same
    engagements, re-flown to the same outcomes, its radius recorded."""
    out, _ = study
    ref = tmp_path / "r35"
    shutil.copytree(out, ref)
    request = json.loads((ref / "request.json").read_text())
    request["scenario"]["simulation"]["capture_radius_m"] = 35.0
    write_json(ref / "request.json", request)
    start = load_agent(START)
    a, b = ds.expert_data(start, out, lambda s: None), ds.expert_data(start, ref, lambda s: None)
    assert (a["capture_radius_m"], b["capture_radius_m"]) == (30.0, 35.0)
    np.testing.assert_array_equal(a["obs"], b["obs"])
    np.testing.assert_array_equal(a["actions"], b["actions"])


def test_the_environment_re_flies_each_escape(study, scenario):
    """Flown as actions by the randomised environment, every escape of the study lands on the plain
    simulator's outcome; the pairs start from the robustness sample's first observations with the
    pull's first action, hold one step per step flown, and weigh every engagement alike."""
    out, rows = study
    start = load_agent(START)
    data = ds.expert_data(start, out, lambda s: None)
    escaped = np.asarray(rows["escaped"], bool)
    assert data["escapable"] == data["kept"] == int(escaped.sum())
    assert data["largest_speed_difference_mps"] < 1e-9
    assert data["expert_velocity_mps"] == pytest.approx(np.mean(np.asarray(rows["residual_velocity_mps"])[escaped]),
                                                        abs=1e-9)
    steps = np.asarray(rows["steps"])[escaped]
    assert data["steps"] == len(data["obs"]) == int(steps.sum())
    assert data["weights"].sum() == pytest.approx(data["kept"])
    env, params = rb.environment(Domain(), scenario)
    first = np.asarray(rb.sample(env, params, SAMPLES, SEED).obs)[escaped]
    starts = np.concatenate([[0], np.cumsum(steps)[:-1]])
    np.testing.assert_array_equal(data["obs"][starts], first)
    np.testing.assert_allclose(data["actions"][starts], [[1.0, 0.0]] * len(starts), atol=1e-9)
    # alpha reaches its limit in (16 - 7.3443) / 0.01 steps; afterwards the pull holds
    e, c = scenario.config.efv, scenario.config.initial
    ramp = int(np.ceil((e.alpha_limit_deg - c.efv_alpha_deg) / e.rate_limit_deg_per_step))
    a = data["actions"][starts[0]:starts[0] + steps[0], 0]
    assert np.all(a[:ramp - 1] > 1 - 1e-9) and np.all(a[ramp:] == 0.0)


def test_distilling_the_pull_up_gives_it_back(study, scenario, tmp_path, capsys):
    """A fresh actor fitted to the pull-up flies the pull-up: it escapes the engagements the pull
    escapes, each within 0.5 m/s of its residual velocity (measured: 0.34 at most; the small heel
    rates it commands where the pull holds the heel integrate), and the loss falls to under 2 % of
    its first epoch's; the CLI's result is the saved agent's, a rerun reuses it, and other requests
    are refused with the problem named."""
    out, rows = study
    dest = tmp_path / "d"
    argv = ["distill", "--agent", str(START), "--reference", str(out), "--out", str(dest), "--epochs",
            str(FIT.epochs), "--batch-size", str(FIT.batch_size), "--learning-rate", str(FIT.learning_rate), "--fresh",
            "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    escaped = np.asarray(rows["escaped"], bool)
    assert report["training_escapes"] == report["expert_escapes_kept"] == int(escaped.sum())
    want = np.mean(np.asarray(rows["residual_velocity_mps"])[escaped])
    assert report["training_velocity_mean_mps"] == pytest.approx(want, abs=0.5)
    losses = [float(line.split(",")[2]) for line in (dest / "distill.csv").read_text().splitlines()[1:]]
    assert len(losses) == FIT.epochs and losses[-1] < 0.02 * losses[0]
    agent = load_agent(dest)
    env, params = rb.environment(Domain(), scenario)
    o = rb.fly(agent, env, params, rb.sample(env, params, SAMPLES, SEED))
    np.testing.assert_array_equal(o["escaped"], escaped)
    np.testing.assert_allclose(o["residual_velocity_mps"][escaped], np.asarray(rows["residual_velocity_mps"])[escaped],
                               atol=0.5)
    assert agent.meta["refined"]["method"] == "distill"
    assert main(argv) == 0  # the same request: the saved result
    assert json.loads(capsys.readouterr().out) == report
    for extra, msg in ((["--epochs", "3"], "holds another distillation"),):
        assert main(argv[:-1] + extra) == 2
        assert msg in capsys.readouterr().err
    request = json.loads((out / "request.json").read_text())
    for name, sim_change, cfg_change in (("smaller", {"capture_radius_m": 25.0}, {}),
                                         ("other", {}, {"efv": {**request["scenario"]["efv"], "mass_kg": 900.0}})):
        ref = tmp_path / name
        shutil.copytree(out, ref)
        scen = {**request["scenario"], **cfg_change,
                "simulation": {**request["scenario"]["simulation"], **sim_change}}
        write_json(ref / "request.json", {**request, "scenario": scen})
    refused = [(["--reference", str(tmp_path)], "no readable request.json"),
               ([], "no --reference study"),
               (["--reference", str(tmp_path / "smaller")], "its capture radius 25 m is below the agent's 30 m"),
               (["--reference", str(tmp_path / "other")], "only a larger capture radius may differ")]
    for ref, msg in refused:
        assert main(["distill", "--agent", str(START), *ref, "--out", str(tmp_path / "x")]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "x").exists()



def test_studies_of_two_domains_join_with_their_weights(study, scenario, tmp_path, capsys):
    """A study of another domain (here a one-engagement study of the nominal engagement, whose answer
    is the full pull-up too) joins the fit with its own engagements and environment: its pairs are its
    own flight's (the nominal engagement's first observation, the pull's first action), each study's
    weights sum to its weight times its escapes, and the summary's flight of the fitted policy goes
    through both domains' engagements; a count of weights that is not one per study is refused."""
    out, rows = study
    nominal = tmp_path / "nominal"
    flown = rb.schedule_robustness(scenario, pull_up(scenario, 2400), None, 1, 0, Domain.nominal(scenario))["rows"]
    steps = int(np.asarray(flown["steps"])[0])
    # the pull with the heel held: the nominal engagement's largest evasion distance, 70.69 m (its study,
    # docs/results/robustness/escapability_nominal_rc35: 70.686 m)
    assert bool(np.asarray(flown["escaped"])[0]) and abs(float(np.asarray(flown["evasion_distance_m"])[0]) - 70.69) < 0.01
    columns = {c: np.asarray(flown[c]) for c in rb.DRAWN_COLUMNS}
    columns.update(escapable=np.array([True]), largest_evasion_distance_m=np.asarray(flown["evasion_distance_m"]),
                   optimal_residual_velocity_mps=np.asarray(flown["residual_velocity_mps"]),
                   optimal_evasion_distance_m=np.asarray(flown["evasion_distance_m"]),
                   optimal_time_s=np.asarray(flown["time_s"]), optimal_steps=np.array([steps]),
                   schedule=np.array(["schedules/e00000.json"]))
    write_json(nominal / "schedules" / "e00000.json", pull_up(scenario, steps).to_dict(), indent=None)
    rb.write_rows(nominal / "escapability.csv", columns, esc.COLUMNS)
    write_json(nominal / "request.json", {"samples": 1, "seed": 0, "scenario": scenario.config.to_dict(),
                                          "domain": Domain.nominal(scenario).to_dict()})
    start = load_agent(START)
    parts = [ds.expert_data(start, r, lambda s: None) for r in (out, nominal)]
    joined = ds._joined(parts, (1.0, 20.0), True)
    n0 = len(parts[0]["obs"])
    assert joined["weights"][:n0].sum() == pytest.approx(parts[0]["kept"])
    assert joined["weights"][n0:].sum() == pytest.approx(20.0)
    env, params = rb.environment(Domain.nominal(scenario), scenario)
    np.testing.assert_array_equal(joined["obs"][n0], np.asarray(rb.sample(env, params, 1, 0).obs)[0])
    np.testing.assert_allclose(joined["actions"][n0], [1.0, 0.0], atol=1e-9)
    assert [s["weight"] for s in joined["studies"]] == [1.0, 20.0]
    # the start (Table 6's ES agent) flown through both: the sample's escapes, then the nominal
    # engagement, which it flies at 30.00 m, 70.06 m/s (docs/results/agents/es_table6_best)
    o = ds._fly_all(start, start.params["actor"], joined["flights"])
    assert len(o["escaped"]) == joined["kept"] == parts[0]["kept"] + 1
    assert o["evasion_distance_m"][-1] == pytest.approx(30.00, abs=0.01)
    assert o["residual_velocity_mps"][-1] == pytest.approx(70.06, abs=0.01)
    dest = tmp_path / "d"
    argv = ["distill", "--agent", str(START), "--reference", str(out), "--reference", str(nominal), "--out", str(dest),
            "--epochs", "2", "--batch-size", "256", "--json"]
    assert main(argv + ["--weights", "1,20"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["expert_escapes_kept"] == int(np.asarray(rows["escaped"]).sum()) + 1
    assert json.loads((dest / "distill.json").read_text())["request"]["weights"] == [1.0, 20.0]
    assert main(argv[:-1] + ["--out", str(tmp_path / "x"), "--weights", "1,2,3"]) == 2
    assert "--weights gives 3 weight(s) for 2 --reference studies" in capsys.readouterr().err
