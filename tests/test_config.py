"""The typed scenario config (evade.engagement.config): defaults are the scenario page's
(shared/docs/scenario.md), and every invalid value or file is a ConfigError that names the field."""

import dataclasses
import re

import pytest

import evade  # noqa: F401  (x64 before any other jax use)
from evade.engagement.config import ConfigError, ScenarioConfig

# (section, key, value) as the scenario page (and the paper's Table 4) fix them.
PAGE_DEFAULTS = [
    ("earth", "radius_m", 6_378_137.0),
    ("earth", "mu_m3ps2", 3.986004418e14),
    ("earth", "j2", 1.08263e-3),
    ("physics", "j2_enabled", True),
    ("physics", "aerodynamics_enabled", True),
    ("physics", "thrust_enabled", True),
    ("physics", "floor_enabled", True),
    ("launch", "latitude_deg", 0.0),
    ("launch", "longitude_deg", 0.0),
    ("launch", "azimuth_deg", 0.0),
    ("efv", "mass_kg", 907.2),
    ("efv", "cl0", -0.15),
    ("efv", "cla_per_rad", 3.68),
    ("efv", "cd0", 0.051),
    ("efv", "k_induced", 0.45),
    ("efv", "alpha_limit_deg", 16.0),
    ("efv", "heel_limit_deg", 90.0),
    ("efv", "rate_limit_deg_per_step", 0.01),
    ("pfv", "mass_kg", 100.0),
    ("pfv", "cna_per_rad", 4.5),
    ("pfv", "cd0", 0.04),
    ("pfv", "k_induced", 0.10),
    ("pfv", "command_limit_deg", 20.0),
    ("pfv", "nav_ratio", 5.0),
    ("pfv", "gravity_compensation", 1.0),
    ("initial", "distance_m", 2000.0),
    ("initial", "efv_speed_mps", 98.0640),
    ("initial", "efv_accel_mps2", 0.9434),
    ("initial", "efv_alpha_deg", 7.3443),
    ("initial", "efv_heel_deg", -0.3755),
    ("initial", "pfv_speed_mps", 72.2426),
    ("initial", "pfv_accel_mps2", 0.5792),
    ("initial", "pfv_alpha_deg", 10.0898),
    ("initial", "pfv_beta_deg", 0.2869),
    ("initial", "pfv_altitude_m", 260.0),
    ("simulation", "dt_s", 0.01),
    ("simulation", "max_time_s", 60.0),
    ("simulation", "capture_radius_m", 30.0),
]


@pytest.mark.parametrize("section,key,value", PAGE_DEFAULTS)
def test_defaults_are_the_scenario_page_values(section, key, value):
    got = getattr(getattr(ScenarioConfig(), section), key)
    assert type(got) is type(value), f"{section}.{key} has type {type(got).__name__}"
    assert got == value, f"{section}.{key} = {got!r}, the scenario page says {value!r}"


SOLVER_SETTINGS = {("initial", "efv_heading_offset_guess_deg"): 0.0}
"""Fields that are not part of the model (the page has no value for them): the root finder's start."""


def test_defaults_cover_every_field():
    """Every config field is on the list above: a new field must get its page value checked."""
    cfg = ScenarioConfig()
    fields = {(s.name, f.name) for s in dataclasses.fields(cfg) for f in dataclasses.fields(getattr(cfg, s.name))}
    assert fields == {(s, k) for s, k, _ in PAGE_DEFAULTS} | set(SOLVER_SETTINGS)
    for (section, key), value in SOLVER_SETTINGS.items():
        assert getattr(getattr(cfg, section), key) == value


def test_default_horizon_is_6000_steps():
    assert ScenarioConfig().max_steps == 6000  # 60 s at 0.01 s


def _write(tmp_path, text, name="scenario.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_toml_load(tmp_path):
    path = _write(
        tmp_path,
        """
[pfv]
nav_ratio = 4          # an integer is accepted and stored as a float
gravity_compensation = 0.0

[physics]
j2_enabled = false

[simulation]
max_time_s = 30.0
""",
    )
    cfg = ScenarioConfig.from_toml(path)
    assert cfg.pfv.nav_ratio == 4.0 and isinstance(cfg.pfv.nav_ratio, float)
    assert cfg.pfv.gravity_compensation == 0.0
    assert cfg.physics.j2_enabled is False
    assert cfg.simulation.max_time_s == 30.0
    assert cfg.max_steps == 3000
    # Everything not in the file keeps its default.
    assert cfg.efv == ScenarioConfig().efv
    assert cfg.initial == ScenarioConfig().initial
    assert cfg.pfv.mass_kg == 100.0
    # The same config through a dict, and a round trip through to_dict.
    assert cfg == ScenarioConfig().replace(
        pfv={"nav_ratio": 4.0, "gravity_compensation": 0.0},
        physics={"j2_enabled": False},
        simulation={"max_time_s": 30.0},
    )
    assert ScenarioConfig.from_dict(cfg.to_dict()) == cfg


def test_empty_toml_is_the_defaults(tmp_path):
    assert ScenarioConfig.from_toml(_write(tmp_path, "")) == ScenarioConfig()


def test_unknown_section_is_rejected(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown section \[aero\]"):
        ScenarioConfig.from_toml(_write(tmp_path, "[aero]\ncd0 = 0.1\n"))


def test_unknown_key_is_rejected(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown key pfv\.navratio") as err:
        ScenarioConfig.from_toml(_write(tmp_path, "[pfv]\nnavratio = 4.0\n"))
    assert "nav_ratio" in str(err.value)  # the allowed keys are listed


def test_file_errors_name_the_file(tmp_path):
    path = _write(tmp_path, "[pfv]\nnavratio = 4.0\n", name="my_run.toml")
    with pytest.raises(ConfigError, match="my_run.toml"):
        ScenarioConfig.from_toml(path)


@pytest.mark.parametrize(
    "section,key,value,lo,hi",
    [
        ("pfv", "nav_ratio", 25.0, 0.1, 20.0),
        ("pfv", "nav_ratio", 0.0, 0.1, 20.0),
        ("simulation", "dt_s", 0.5, 0.0001, 0.1),
        ("efv", "mass_kg", 0.0, 1.0, 1.0e5),
        ("launch", "latitude_deg", 90.0, -89.0, 89.0),
        ("pfv", "gravity_compensation", 1.5, 0.0, 1.0),
        ("initial", "distance_m", -2000.0, 100.0, 50_000.0),
    ],
)
def test_out_of_range_value_names_field_and_range(section, key, value, lo, hi):
    with pytest.raises(ConfigError) as err:
        ScenarioConfig.from_dict({section: {key: value}})
    msg = str(err.value)
    assert f"{section}.{key}" in msg
    assert f"[{lo}, {hi}]" in msg, msg


def test_range_bounds_are_inclusive():
    assert ScenarioConfig.from_dict({"pfv": {"nav_ratio": 20.0}}).pfv.nav_ratio == 20.0
    assert ScenarioConfig.from_dict({"pfv": {"nav_ratio": 0.1}}).pfv.nav_ratio == 0.1
    with pytest.raises(ConfigError, match=r"pfv\.nav_ratio"):
        ScenarioConfig.from_dict({"pfv": {"nav_ratio": 20.000001}})


@pytest.mark.parametrize("text", ["nav_ratio = nan", "nav_ratio = inf", "nav_ratio = -inf"])
def test_non_finite_values_are_rejected(tmp_path, text):
    with pytest.raises(ConfigError, match=r"pfv\.nav_ratio"):
        ScenarioConfig.from_toml(_write(tmp_path, f"[pfv]\n{text}\n"))


@pytest.mark.parametrize(
    "text,field",
    [
        ('[pfv]\nnav_ratio = "5"\n', "pfv.nav_ratio"),
        ("[pfv]\nnav_ratio = true\n", "pfv.nav_ratio"),  # a bool is not a number
        ("[pfv]\nnav_ratio = [5.0]\n", "pfv.nav_ratio"),
        ("[physics]\nfloor_enabled = 1\n", "physics.floor_enabled"),  # a number is not a bool
        ('[physics]\nj2_enabled = "yes"\n', "physics.j2_enabled"),
    ],
)
def test_wrong_type_is_rejected(tmp_path, text, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        ScenarioConfig.from_toml(_write(tmp_path, text))


def test_section_that_is_not_a_table_is_rejected(tmp_path):
    with pytest.raises(ConfigError, match=r"\[pfv\]"):
        ScenarioConfig.from_toml(_write(tmp_path, "pfv = 3\n"))


@pytest.mark.parametrize(
    "data,field",
    [
        ({"initial": {"efv_alpha_deg": 16.5}}, "initial.efv_alpha_deg"),
        ({"initial": {"efv_alpha_deg": -16.01}}, "initial.efv_alpha_deg"),
        ({"efv": {"alpha_limit_deg": 7.0}}, "initial.efv_alpha_deg"),  # default 7.3443 now outside
        ({"initial": {"efv_heel_deg": -95.0}}, "initial.efv_heel_deg"),
        ({"initial": {"pfv_alpha_deg": 21.0}}, "initial.pfv_alpha_deg"),
        ({"initial": {"pfv_beta_deg": -20.5}}, "initial.pfv_beta_deg"),
        ({"pfv": {"command_limit_deg": 10.0}}, "initial.pfv_alpha_deg"),  # 10.0898 now outside
    ],
)
def test_initial_command_outside_command_range_is_rejected(data, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        ScenarioConfig.from_dict(data)


def test_initial_command_on_the_range_edge_is_accepted():
    cfg = ScenarioConfig.from_dict({"initial": {"efv_alpha_deg": 16.0, "pfv_beta_deg": -20.0}})
    assert cfg.initial.efv_alpha_deg == 16.0 and cfg.initial.pfv_beta_deg == -20.0


@pytest.mark.parametrize("dt,t_max", [(0.01, 0.015), (0.01, 60.005), (0.003, 1.0), (0.02, 0.05)])
def test_max_time_not_a_multiple_of_dt_is_rejected(dt, t_max):
    with pytest.raises(ConfigError, match=r"simulation\.max_time_s"):
        ScenarioConfig.from_dict({"simulation": {"dt_s": dt, "max_time_s": t_max}})


@pytest.mark.parametrize("dt,t_max,steps", [(0.01, 0.3, 30), (0.01, 14.29, 1429), (0.025, 60.0, 2400), (0.001, 5.0, 5000)])
def test_max_time_multiple_of_dt_is_accepted(dt, t_max, steps):
    # 0.3 / 0.01 = 29.999999999999996 in floating point: still a whole number of steps.
    assert ScenarioConfig.from_dict({"simulation": {"dt_s": dt, "max_time_s": t_max}}).max_steps == steps


@pytest.mark.parametrize("dt,t_max", [(0.0001, 100.00005), (0.0001, 3599.99995), (0.01, 60.00005)])
def test_fraction_of_a_step_is_rejected_on_long_horizons(dt, t_max):
    """1 000 000.5 steps is not a whole number of steps however long the horizon: the float
    rounding of t_max / dt is ~1e-16 relative, not a fraction of a step."""
    try:
        cfg = ScenarioConfig.from_dict({"simulation": {"dt_s": dt, "max_time_s": t_max}})
    except ConfigError as err:
        assert "simulation.max_time_s" in str(err)
        return
    raise AssertionError(
        f"SRC BUG (evade.engagement.config.ScenarioConfig.__post_init__): max_time_s = {t_max} with "
        f"dt_s = {dt} is {t_max / dt:.4f} steps, not a whole number, yet it was accepted (max_steps = "
        f"{cfg.max_steps}, i.e. {cfg.max_steps * dt} s): the tolerance 1e-6 * steps grows with the "
        "horizon and admits half a step from 5e5 steps on"
    )


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read scenario file"):
        ScenarioConfig.from_toml(tmp_path / "does_not_exist.toml")


@pytest.mark.parametrize("text", ["[pfv\nnav_ratio = 4.0\n", "[pfv]\nnav_ratio = \n", "[pfv]\nnav_ratio = 4.0\nnav_ratio = 5.0\n"])
def test_malformed_toml(tmp_path, text):
    with pytest.raises(ConfigError, match="not valid TOML"):
        ScenarioConfig.from_toml(_write(tmp_path, text))


def test_replace_and_immutability():
    base = ScenarioConfig()
    changed = base.replace(pfv={"nav_ratio": 4.0})
    assert changed.pfv.nav_ratio == 4.0 and base.pfv.nav_ratio == 5.0
    with pytest.raises(ConfigError, match=r"unknown section \[pvf\]"):
        base.replace(pvf={"nav_ratio": 4.0})
    with pytest.raises(ConfigError, match=r"unknown key pfv\.nav"):
        base.replace(pfv={"nav": 4.0})
    with pytest.raises(dataclasses.FrozenInstanceError):
        base.pfv.nav_ratio = 4.0  # type: ignore[misc]


def test_non_table_document_is_rejected():
    with pytest.raises(ConfigError):
        ScenarioConfig.from_dict([("pfv", {})])  # type: ignore[arg-type]



# --- the learners' configs (evade.learners.config.LearnerConfig) ----------------------------------

from evade.learners.config import LearnerConfig  # noqa: E402
from evade.learners.ddpg import DDPGConfig  # noqa: E402
from evade.learners.ppo import PPOConfig  # noqa: E402
from evade.learners.sac import SACConfig  # noqa: E402

SHARED = ("arch", "total_steps", "num_envs", "rollout_steps", "gamma", "reward_scale", "final_weight", "pe_weight",
          "pv_weight", "pv_mode", "final_mode", "margin_m", "ramp_m", "escape_bonus", "observation", "lr0", "k")


def test_learner_configs_share_one_base_with_the_schedule():
    base = {f.name for f in dataclasses.fields(LearnerConfig)}
    assert set(SHARED) == base
    for cls, lr0, k in ((PPOConfig, 1e-3, 2.0), (SACConfig, 3e-4, 0.0), (DDPGConfig, 1e-3, 0.0)):
        assert issubclass(cls, LearnerConfig)
        c = cls()
        assert (c.lr0, c.k) == (lr0, k)
        s = c.schedule
        assert s.lr0.dtype == "float32" and float(s.lr0) == pytest.approx(lr0) and float(s.k) == k


def test_schedule_is_data_not_the_compiled_program():
    """Learners that differ only in l_B and k share a compilation, and a run records the schedule beside
    the config (run.json's lr0, k), so the config's dict is the one older versions wrote."""
    assert PPOConfig(lr0=1e-4, k=3.0) == PPOConfig() and hash(PPOConfig(lr0=1e-4)) == hash(PPOConfig())
    d = PPOConfig(lr0=1e-4).to_dict()
    assert "lr0" not in d and "k" not in d and d["arch"] == [256, 256, 256]
    assert PPOConfig(lr0=1e-4).to_dict(schedule=True)["lr0"] == 1e-4


@pytest.mark.parametrize("cls", [PPOConfig, SACConfig, DDPGConfig])
def test_a_recorded_config_without_the_schedule_loads(cls):
    old = cls().to_dict()  # what checkpoints hold (lists for tuples, no lr0/k)
    assert cls.from_dict(old) == cls() and cls.from_dict(old).lr0 == cls().lr0
    assert cls.from_dict(cls(lr0=5e-4).to_dict(schedule=True)).lr0 == 5e-4


@pytest.mark.parametrize("field, value, needle", [
    ("gamma", float("nan"), "gamma = nan must be a finite number"),
    ("lr0", float("inf"), "lr0 = inf must be a finite number"),
    ("pe_weight", float("-inf"), "pe_weight = -inf must be a finite number"),
    ("lr0", 0.0, "lr0 = 0.0 must be positive"),
    ("k", -1.0, "k = -1.0 must be >= 0"),
    ("num_envs", True, "num_envs = True must be a positive integer"),
    ("arch", (0, 4), "arch = (0, 4): each layer size must be between 1 and 4096"),
    ("pv_mode", "wild", "pv_mode = 'wild'; allowed: potential"),
])
@pytest.mark.parametrize("cls", [PPOConfig, SACConfig, DDPGConfig])
def test_learner_config_errors_name_the_field(cls, field, value, needle):
    with pytest.raises(ValueError, match=re.escape(f"{cls.name}.{needle}")):
        cls(**{field: value})


def test_reproduce_presets_are_typed_and_keep_their_json():
    from evade.experiments.reproduce import PRESETS, Budgets, ReproduceError, budgets, load_budgets

    for name, b in PRESETS.items():
        assert isinstance(b, Budgets) and budgets(name) == b.to_dict()
    quick = load_budgets("quick")
    assert quick.ppo.config((64, 64)) == PPOConfig(arch=(64, 64), total_steps=2_000_000)
    assert quick.optimum.config().iterations == (100, 60)
    assert load_budgets("smoke", overrides=["es.sigma=1"]).es.sigma == 1.0
    with pytest.raises(ReproduceError, match=r"ppo\.configs = \[1, 'a'\] must be a list of whole numbers"):
        load_budgets("smoke", overrides=['ppo.configs=[1,"a"]'])
    with pytest.raises(ReproduceError, match="robustness.grid"):
        load_budgets("smoke", overrides=["robustness.grid=[1]"])
    # The side by side against the optimum may be skipped (0: the smoke preset's), not made negative;
    # every other number stays positive.
    assert load_budgets("smoke").robustness.reference_samples == 0 and quick.robustness.reference_samples == 64
    assert load_budgets("quick", overrides=["robustness.reference_samples=0"]).robustness.reference_samples == 0
    with pytest.raises(ReproduceError, match="reference_samples = -1 must be 0 or more"):
        load_budgets("smoke", overrides=["robustness.reference_samples=-1"])
    with pytest.raises(ReproduceError, match="robustness.samples = 0 must be positive"):
        load_budgets("smoke", overrides=["robustness.samples=0"])
