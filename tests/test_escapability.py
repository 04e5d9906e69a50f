"""`evade escapability` (issue 15, part 1): the robustness sample's engagements, bit for bit; each
answer a flown escape that the plain simulator, in that engagement, reproduces from the written
schedule; the nominal engagement reaches the best known optimum from its warm start; an engagement
that cannot be escaped is reported so, with its largest evasion distance; blocks are reused and a
different request refused.

The optimiser runs at a tiny budget here (TINY: 2 starts, two engagements per block, 2 + 1
iterations): what is asserted holds for any budget."""

import csv
import dataclasses
import json
import math
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import evade  # noqa: F401
from evade.cli import main
from evade.engagement import simulate as sim
from evade.engagement.config import ScenarioConfig
from evade.engagement.scenario import build_scenario
from evade.engagement.schedule import Schedule
from evade.environment.randomize import Domain
from evade.experiments import escapability as esc
from evade.experiments import robustness as rb
from evade.files import finite_or_none

TINY = esc.EscapabilityConfig(starts=2, iterations=(2, 1), block_engagements=2)
ONE = dataclasses.replace(TINY, block_engagements=1)
"""TINY for a study of one engagement: a block of one, no padding engagement flown beside it."""
SAMPLES = 3
"""Two blocks, the second one padded."""
OPTIMUM = Path(__file__).resolve().parents[1] / "docs" / "results" / "optimum" / "optimum_schedule.json"
AGENT = Path(__file__).resolve().parents[1] / "docs" / "results" / "agents" / "es_table6_best"


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


@pytest.fixture(scope="module")
def study(scenario, tmp_path_factory):
    out = tmp_path_factory.mktemp("escapability")
    return out, esc.escapability(scenario, out, SAMPLES, seed=1, config=TINY)


def _csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_the_engagements_are_the_robustness_sample(study, scenario):
    """The drawn columns equal those `evade robustness --samples 3 --seed 1` writes (the same
    resets), value for value."""
    out, r = study
    env, params = rb.environment(Domain(), scenario)
    want = rb.drawn(params, rb.sample(env, params, SAMPLES, 1))
    rows = _csv(out / "escapability.csv")
    assert [int(x["index"]) for x in rows] == list(range(SAMPLES))
    for c in rb.DRAWN_COLUMNS:
        np.testing.assert_array_equal(np.asarray(r["rows"][c], float), np.asarray(want[c], float), err_msg=c)
        assert [float(x[c]) for x in rows] == [float(v) for v in want[c]], c


def test_every_answer_replays_in_its_own_engagement(study, scenario):
    """Each written schedule, flown by the plain simulator one engagement at a time (simulate.run on
    that engagement's pursuer and initial state, not the study's batch), gives the reported escape;
    the escapable verdict is the escape test on it (above R_c = 30 m, no crash)."""
    out, r = study
    _, base, per_row, initial = rb.engagements(scenario, Domain(), SAMPLES, 1, 0, SAMPLES)
    dt = scenario.config.simulation.dt_s
    rows = _csv(out / "escapability.csv")
    assert any(x["escapable"] == "True" for x in rows)
    for i, x in enumerate(rows):
        if x["escapable"] != "True":
            assert x["schedule"] == "" and x["optimal_residual_velocity_mps"] == ""
            continue
        s = Schedule.from_json(out / x["schedule"], scenario.config.efv.alpha_limit_deg,
                               scenario.config.efv.heel_limit_deg)
        params = base._replace(**{k: v[i] for k, v in per_row.items()})
        s0 = jax.tree_util.tree_map(lambda a: a[i], initial)
        o = sim.outcome_dict(sim.run(params, s0, s.to_jax(dt)))
        assert o["escaped"] and o["evasion_distance_m"] > scenario.config.simulation.capture_radius_m
        assert o["steps"] == int(x["optimal_steps"])
        assert o["residual_velocity_mps"] == pytest.approx(float(x["optimal_residual_velocity_mps"]), abs=1e-6)
        assert o["evasion_distance_m"] == pytest.approx(float(x["optimal_evasion_distance_m"]), abs=1e-6)
        # the full pull-up is one of its starts, so the answer is at least as fast
        pull = Schedule((0.0,), (scenario.config.efv.alpha_limit_deg,), (scenario.config.initial.efv_heel_deg,))
        p = sim.outcome_dict(sim.run(params, s0, pull.to_jax(dt)))
        if p["escaped"]:
            assert o["residual_velocity_mps"] >= p["residual_velocity_mps"] - 1e-9
        assert float(x["largest_evasion_distance_m"]) >= o["evasion_distance_m"] - 1e-9
    s = r["summary"]
    esc_rows = [x for x in rows if x["escapable"] == "True"]
    assert s["engagements"] == SAMPLES and s["escapable"] == len(esc_rows)
    assert s["escapable_rate"] == len(esc_rows) / SAMPLES
    assert s["optimal_residual_velocity_mean_mps"] == pytest.approx(
        np.mean([float(x["optimal_residual_velocity_mps"]) for x in esc_rows]), rel=1e-12)


def test_the_nominal_engagement_reaches_the_best_known_optimum(scenario, tmp_path):
    """A zero-width domain is the scenario's engagement: warm-started from the best known optimum
    (docs/results/optimum, 70.12 m/s), the answer is at least as fast (>= 70.1 m/s, the issue's
    strength check), and the warm start flown in the study's engagement is the plain simulator's
    flight of it in the scenario's, to 1e-9."""
    e = scenario.config.efv
    best = Schedule.from_json(OPTIMUM, e.alpha_limit_deg, e.heel_limit_deg)
    known = sim.fly(scenario, best).outcome
    assert known["escaped"] and known["residual_velocity_mps"] > 70.1
    r = esc.escapability(scenario, tmp_path, 1, seed=1, domain=Domain.nominal(scenario), config=ONE,
                         warm_starts=[best])
    row = {k: v[0] for k, v in r["rows"].items()}
    assert row["escapable"] and row["optimal_residual_velocity_mps"] >= known["residual_velocity_mps"] - 1e-9
    assert row["optimal_residual_velocity_mps"] >= 70.1
    _, base, per_row, initial = rb.engagements(scenario, Domain.nominal(scenario), 1, 1, 0, 1)
    rates = esc.schedule_rates(scenario, best, TINY.horizon_steps)
    from evade.engagement import optimize as opt

    f = opt.fly_rates_rows(base, per_row, initial, jnp.asarray(rates)[None], segment_steps=TINY.segment_steps)
    assert abs(float(f.residual_velocity_mps[0]) - known["residual_velocity_mps"]) < 1e-9
    assert abs(float(f.evasion_distance_m[0]) - known["evasion_distance_m"]) < 1e-9


def test_an_engagement_nobody_escapes_is_reported_so(tmp_path):
    """A capture radius of 400 m (the nominal engagement starts 2 km apart, and no manoeuvre opens the
    closest approach that far): not escapable, no schedule, and the largest evasion distance found,
    below the radius, is at least the no-manoeuvre engagement's."""
    cfg = ScenarioConfig.from_dict({**ScenarioConfig().to_dict(), "simulation": {
        **ScenarioConfig().to_dict()["simulation"], "capture_radius_m": 400.0}})
    scenario = build_scenario(cfg)
    r = esc.escapability(scenario, tmp_path, 1, seed=1, domain=Domain.nominal(scenario), config=ONE)
    row = {k: v[0] for k, v in r["rows"].items()}
    base = sim.fly(scenario, None).outcome
    assert not row["escapable"] and np.isnan(row["optimal_residual_velocity_mps"]) and row["schedule"] == ""
    assert base["evasion_distance_m"] - 1e-9 <= row["largest_evasion_distance_m"] < 400.0
    assert r["summary"]["escapable"] == 0 and r["summary"]["escapable_rate"] == 0.0
    assert not (tmp_path / "schedules").exists()


def test_blocks_are_reused_and_another_request_is_refused(study, scenario):
    out, r = study
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "blocks").iterdir()}
    assert sorted(stamps) == ["b00000.json", "b00002.json"]
    again = esc.escapability(scenario, out, SAMPLES, seed=1, config=TINY)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "blocks").iterdir()} == stamps
    assert again["summary"] == r["summary"]
    for other in (dict(samples=4, seed=1, config=TINY), dict(samples=SAMPLES, seed=2, config=TINY),
                  dict(samples=SAMPLES, seed=1, config=dataclasses.replace(TINY, seed=1))):
        with pytest.raises(esc.EscapabilityError, match="different escapability study"):
            esc.escapability(scenario, out, **other)
    with pytest.raises(esc.EscapabilityError, match="need at least one engagement"):
        esc.escapability(scenario, out, 0, seed=1, config=TINY)
    with pytest.raises(ValueError, match="no polish"):
        esc.EscapabilityConfig(polish_rounds=1)
    with pytest.raises(ValueError, match="block_engagements"):
        esc.EscapabilityConfig(block_engagements=0)


def test_cli_escapability(tmp_path, capsys, monkeypatch):
    """`evade escapability --json`: the issue's four keys, the summary's values; bad input is exit 2
    with the problem named."""
    args = ["escapability", "--samples", "2", "--seed", "1", "--starts", "2", "--iterations", "2,1",
            "--block-engagements", "2", "--json"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    got = json.loads(capsys.readouterr().out)
    saved = json.loads((tmp_path / "a" / "escapability.json").read_text())["summary"]
    assert set(got) == {"engagements", "escapable", "escapable_rate", "optimal_residual_velocity_mean_mps", "out"}
    assert got["engagements"] == 2 and all(got[k] == saved[k] for k in ("escapable", "escapable_rate"))
    assert main(["escapability", "--samples", "0", "--out", str(tmp_path / "b")]) == 2
    assert "--samples 0" in capsys.readouterr().err
    assert main(["escapability", "--warm-start", str(tmp_path / "none.json"), "--out", str(tmp_path / "c")]) == 2
    assert "none.json" in capsys.readouterr().err
    assert main(["escapability", "--starts", "1", "--warm-start", str(OPTIMUM), "--out", str(tmp_path / "d")]) == 2
    assert "warm start" in capsys.readouterr().err
    assert main(["escapability", "--block-engagements", "0", "--out", str(tmp_path / "e")]) == 2
    assert "--block-engagements" in capsys.readouterr().err
    # --nominal: the nominal engagement alone (the scenario's 2 km, N' 5, b 1, no lag, no noise)
    assert main(["escapability", "--nominal", "--out", str(tmp_path / "f")]) == 2
    assert "--nominal studies one engagement" in capsys.readouterr().err and not (tmp_path / "f").exists()
    seen = {}

    def study_of(scenario, out, samples, seed, domain=None, **kw):  # the study itself is tested above
        seen.update(samples=samples, domain=domain, nominal=Domain.nominal(scenario))
        return {"paths": [], "summary": {"engagements": samples, "escapable": 1, "escapable_rate": 1.0,
                                         "optimal_residual_velocity_mean_mps": 67.0}}

    monkeypatch.setattr(esc, "escapability", study_of)
    assert main(["escapability", "--nominal", "--samples", "1", "--out", str(tmp_path / "n"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["engagements"] == 1
    assert seen["samples"] == 1 and seen["domain"] == seen["nominal"]
    assert seen["domain"].range_m == (2000.0, 2000.0) and seen["domain"].gravity_compensation == (1.0, 1.0)


def test_a_policy_against_the_reference(study, scenario):
    """`against_reference` on hand-made policy outcomes over the study's engagements: the escapable
    escape rate counts the escapable engagements the policy escapes, the velocity ratio is the mean
    of v_policy / v_optimal over them, an escape of an engagement the study did not escape is counted
    apart; another sample is refused."""
    out, r = study
    ref = esc.read_reference(out)
    cols = {c: np.asarray(r["rows"][c]) for c in rb.DRAWN_COLUMNS}
    escapable = np.flatnonzero(ref["escapable"])
    assert len(escapable) >= 1
    v_opt = ref["optimal_residual_velocity_mps"]
    escaped = np.zeros(SAMPLES, bool)
    v = np.full(SAMPLES, 40.0)
    first = escapable[0]
    escaped[first], v[first] = True, 0.9 * v_opt[first]  # escapes the first escapable one at 90 %
    missed = np.flatnonzero(~ref["escapable"])
    if missed.size:  # an escape the study did not find: counted apart, in no ratio
        escaped[missed[0]], v[missed[0]] = True, 50.0
    got = esc.against_reference({**cols, "escaped": escaped, "residual_velocity_mps": v}, out)
    assert got["escapable"] == len(escapable) and got["escapable_escaped"] == 1
    assert got["escapable_escape_rate"] == 1 / len(escapable)
    assert got["residual_velocity_vs_optimum"] == pytest.approx(0.9, rel=1e-12)
    assert got["escapes_the_reference_missed"] == int(missed.size > 0) and got["faster_than_the_reference"] == 0
    assert got["policy_escapes"] == int(escaped.sum()) and got["engagements"] == SAMPLES
    for factor in esc.FACTORS:  # each factor's bins partition the sample and its escapable engagements
        mine = [row for row in got["by_factor"] if row[0] == factor]
        assert sum(row[2] for row in mine) == SAMPLES and sum(row[3] for row in mine) == len(escapable)
        assert sum(row[4] for row in mine) == 1
    env, params = rb.environment(Domain(), scenario)
    other = {c: np.asarray(v) for c, v in rb.drawn(params, rb.sample(env, params, SAMPLES, 2)).items()}
    with pytest.raises(esc.EscapabilityError, match="not this sample's"):
        esc.against_reference({**other, "escaped": escaped, "residual_velocity_mps": v}, out)
    with pytest.raises(esc.EscapabilityError, match="no escapability.csv"):
        esc.read_reference(out / "blocks")


def test_the_gap_by_range_and_aspect(tmp_path):
    """`reference_grid` on six hand-placed engagements in 2 x 2 equal-width bins (ranges 1.5-2.0-2.5
    km, aspects -30-0-30 deg; a value on an inner edge goes to the upper bin, the largest to the last):
    each cell's counts, escapable escape rate and mean v_policy / v_optimal worked by hand, NaN where a
    cell has no escapable engagement or none escaped; the written grid table holds those numbers, the
    heatmap is a PNG, and the --json form is strict JSON with null for NaN."""
    nan = math.nan
    cols = {"range_m": np.array([1500.0, 1999.0, 2000.0, 2500.0, 1500.0, 2500.0]),
            "aspect_deg": np.array([-30.0, -1.0, 0.0, 30.0, 29.0, -30.0]),
            "escaped": np.array([True, False, True, True, False, False]),
            "residual_velocity_mps": np.array([54.0, 40.0, 63.0, 45.0, 40.0, 40.0])}
    ref = {"escapable": np.array([True, True, True, False, False, True]),
           "optimal_residual_velocity_mps": np.array([60.0, 50.0, 70.0, nan, nan, 65.0])}
    g = esc.reference_grid(cols, ref, (2, 2))
    np.testing.assert_array_equal(g["range_edges_m"], [1500.0, 2000.0, 2500.0])
    np.testing.assert_array_equal(g["aspect_edges_deg"], [-30.0, 0.0, 30.0])
    # cells: (0,0) e0 e1; (0,1) e4; (1,0) e5; (1,1) e2 e3
    np.testing.assert_array_equal(g["engagements"], [[2, 1], [1, 2]])
    np.testing.assert_array_equal(g["escapable"], [[2, 0], [1, 1]])
    np.testing.assert_array_equal(g["escapable_escaped"], [[1, 0], [0, 1]])
    np.testing.assert_array_equal(g["escapable_escape_rate"], [[0.5, nan], [0.0, 1.0]])
    np.testing.assert_allclose(g["residual_velocity_vs_optimum"], [[54 / 60, nan], [nan, 63 / 70]], rtol=1e-15)
    summary = {**{k: 0 for k in esc.REFERENCE_KEYS}, "by_factor": [], "grid": g}
    paths = esc.write_reference(tmp_path, summary, "hand-made")
    assert tmp_path / "reference_heatmap.png" in paths
    assert (tmp_path / "reference_heatmap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = _csv(tmp_path / "robustness_reference_grid.csv")
    rate = lambda r: None if r["escapable_escape_rate"] == "nan" else float(r["escapable_escape_rate"])  # noqa: E731
    assert [(float(r["range_lo_m"]), float(r["aspect_lo_deg"]), int(r["engagements"]), int(r["escapable"]),
             int(r["escapable_escaped"]), rate(r)) for r in rows] == [
        (1500.0, -30.0, 2, 2, 1, 0.5), (1500.0, 0.0, 1, 0, 0, None), (2000.0, -30.0, 1, 1, 0, 0.0),
        (2000.0, 0.0, 2, 1, 1, 1.0)]
    assert float(rows[3]["residual_velocity_vs_optimum"]) == 63 / 70
    text = json.dumps(finite_or_none(esc.grid_json(g)), allow_nan=False)
    assert json.loads(text)["escapable_escape_rate"] == [[0.5, None], [0.0, 1.0]]
    one = esc.reference_grid({**cols, "range_m": np.full(6, 2000.0)}, ref, (2, 2))  # no extent: one bin
    assert one["engagements"].shape == (1, 2) and one["engagements"].sum() == 6


def test_an_open_loop_schedule_over_the_sample(study, scenario, tmp_path, capsys):
    """`robustness --schedule`: on a zero-width domain every engagement is the scenario's, so each row
    is the plain simulator's flight of the schedule there (sim.fly), field for field; on the study's
    sample the drawn columns are the robustness sample's, and `--reference` sets the schedule beside
    the study as it does an agent (its numbers are `against_reference` of the written rows)."""
    e = scenario.config.efv
    pull = Schedule((0.0,), (e.alpha_limit_deg,), (scenario.config.initial.efv_heel_deg,))
    want = sim.fly(scenario, pull).outcome
    r = rb.schedule_robustness(scenario, pull, None, 2, seed=1, domain=Domain.nominal(scenario))
    for i in range(2):
        got = sim.outcome_dict(sim.Outcome(*(np.asarray(r["rows"][k])[i] for k in sim.Outcome._fields)))
        assert got == want
    out, _ = study
    path = tmp_path / "pull.json"
    path.write_text(json.dumps(pull.to_dict()))
    assert main(["robustness", "--schedule", str(path), "--samples", str(SAMPLES), "--seed", "1",
                 "--reference", str(out), "--out", str(tmp_path / "rob"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    rows = _csv(tmp_path / "rob" / "robustness.csv")
    env, params = rb.environment(Domain(), scenario)
    drawn = rb.drawn(params, rb.sample(env, params, SAMPLES, 1))
    for c in rb.DRAWN_COLUMNS:
        assert [float(x[c]) for x in rows] == [float(v) for v in drawn[c]], c
    cols = {c: np.array([float(x[c]) for x in rows]) for c in rb.DRAWN_COLUMNS + ("residual_velocity_mps",)}
    cols["escaped"] = np.array([x["escaped"] == "True" for x in rows])
    against = esc.against_reference(cols, out)
    for k in esc.REFERENCE_KEYS:
        assert report["reference"][k] == pytest.approx(against[k], nan_ok=True), k
    assert report["summary"]["escapes"] == int(cols["escaped"].sum())
    assert (tmp_path / "rob" / "reference_heatmap.png").is_file()
    for argv, msg in ((["--agent", str(tmp_path), "--schedule", str(path)], "give one"),
                      ([], "give --agent PATH"), (["--schedule", str(path), "--grid"], "not the grid")):
        assert main(["robustness", *argv, "--out", str(tmp_path / "refused")]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "refused").exists()


def test_cli_robustness_reference_needs_one_agents_sample_and_a_study(tmp_path, capsys):
    """Refused before any agent flies: a grid with --reference, and a folder without a study."""
    assert main(["robustness", "--agent", str(tmp_path), "--grid", "--reference", str(tmp_path)]) == 2
    assert "--reference measures one agent's sample" in capsys.readouterr().err
    assert main(["robustness", "--agent", str(tmp_path), "--reference", str(tmp_path / "none")]) == 2
    assert "no escapability.csv there" in capsys.readouterr().err


def test_the_side_by_side_of_reproduce(study, scenario, tmp_path):
    """`reference_stage` (the reproduce robustness stage's side by side): the study's blocks in its
    folder are reused, each entry is flown on the study's engagements and set beside it, and
    side_by_side.csv carries each entry's numbers. The study's first start is the full pull-up, so
    the open-loop pull escapes no engagement the study calls not escapable and is nowhere faster than
    the study's optimum. A law's own flight (a callable, as reproduce's robust law, the agent under
    `evade shield`) is an entry like the others: here the ES agent's own flight, set beside the study
    to the same numbers as the agent's entry."""
    out, r = study
    shutil.copytree(out, tmp_path / "escapability")
    e = scenario.config.efv
    pull = Schedule((0.0,), (e.alpha_limit_deg,), (scenario.config.initial.efv_heel_deg,))
    law = lambda d, n, seed: rb.robustness(AGENT, d, n, seed)  # noqa: E731
    got = esc.reference_stage(scenario, tmp_path, {"ES": AGENT, "ES as a law": law}, {"full pull-up": pull}, SAMPLES,
                              1, config=TINY)
    assert got["study"] == r["summary"]
    pulled = got["entries"]["full pull-up"]["reference"]
    assert pulled["escapes_the_reference_missed"] == 0 and pulled["faster_than_the_reference"] == 0
    assert pulled["escapable_escaped"] == pulled["policy_escapes"]
    rows = {x["entry"]: x for x in _csv(tmp_path / "side_by_side.csv")}
    assert list(rows) == ["full pull-up", "ES", "ES as a law"]
    assert {k: v for k, v in rows["ES as a law"].items() if k != "entry"} == \
        {k: v for k, v in rows["ES"].items() if k != "entry"}
    for label, entry in got["entries"].items():
        flown = _csv(tmp_path / rb.safe_label(label) / "robustness.csv")
        cols = {c: np.array([float(x[c]) for x in flown]) for c in rb.DRAWN_COLUMNS + ("residual_velocity_mps",)}
        cols["escaped"] = np.array([x["escaped"] == "True" for x in flown])
        want = esc.against_reference(cols, tmp_path / "escapability")
        assert float(rows[label]["escapable escape rate"]) == pytest.approx(want["escapable_escape_rate"])
        assert rows[label]["escapable escaped"] == f"{want['escapable_escaped']} of {want['escapable']}"
        assert float(rows[label]["escape rate"]) == pytest.approx(cols["escaped"].mean())
        assert (tmp_path / rb.safe_label(label) / "reference_heatmap.png").is_file()


def test_relabelling_from_the_policys_states(study, scenario):
    """DAgger's relabelling (evade.experiments.distill.relabel) on this study, with the study's own
    optimiser (its compiled programs shared): from each state of the policy's flights still flying
    at t, an escape is found at least wherever the policy's own continuation escapes (it is a warm
    start, never lost); every continuation found, flown through the environment after the policy's
    own first t steps, escapes; each continuation's pairs weigh 1 in all, and every label is an
    action in [-1, 1]."""
    from evade.experiments import distill as ds
    from evade.learners.registry import load_agent

    out, _ = study
    start = load_agent(AGENT)
    data = ds.relabel(start, start.params["actor"], out, (2.0,), TINY, lambda s: None)
    (t,) = data["times"]
    assert t["flying"] >= t["found"] >= t["own_escapes"]
    assert data["kept"] == data["escapable"] == t["found"] > 0
    assert data["weights"].sum() == pytest.approx(data["kept"])
    assert data["steps"] == len(data["obs"]) == len(data["actions"])
    assert np.all(np.abs(data["actions"]) <= 1.0)
