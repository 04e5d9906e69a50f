"""Property-based fuzzing of every input format (the fuzzing issue; docs/testing.md, "Fuzzing").

Formats: the scenario TOML (`--scenario`), the schedule JSON (`--schedule`), the budgets TOML and the
KEY=VALUE overrides of `evade reproduce` (`--budgets`, `--budget`), checkpoint bytes (`--agent`) and the
command line's numeric flags. Each input is a valid document with a few of its values replaced (wrong
types, NaN and infinities, huge, negative and boundary numbers, missing and extra keys), or damaged as
bytes (truncated, flipped, spliced, random). The property is the same for each:

- a valid result (the parser's object, checked in range; a finite JSON result on stdout), or
- exit code 2 with a message on stderr that names the problem (the field, the flag or the file),
- never a traceback, never NaN or infinity in an output, and nothing overwritten by a failed command.

Most inputs go to the parser or validator directly, which is cheap; a few per format go through
`evade.cli.main` in-process, where a valid input costs a flight. Hypothesis runs derandomised (a fixed
seed per test), without its example database, and `test_inputs_tried_per_format` reports how many
inputs each format got (pytest prints it without -s; the counts also go to the JUnit XML).
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import hashlib
import itertools
import json
import math
import re
import shutil
import typing
from pathlib import Path

import evade  # noqa: F401  (x64 before any other jax use)

import flax.serialization
import hypothesis.strategies as st
import jax
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, note, settings
from hypothesis.errors import InvalidArgument

from evade.cli import build_parser, flags, main
from evade.engagement import config as scenario_config
from evade.engagement.config import ConfigError, ScenarioConfig
from evade.engagement.optimize import OptimizeConfig
from evade.engagement.schedule import MAX_T_S, Schedule, ScheduleError
from evade.experiments import reproduce
from evade.experiments.refine import RefineRequest
from evade.experiments.reproduce import ReproduceError, load_budgets
from evade.experiments.sweep import paper_grid
from evade.learners import checkpoint as ckpt
from evade.learners.ppo import PPOConfig
from evade.learners.registry import LEARNERS, Agent, load_agent

REPO = Path(__file__).resolve().parents[1]
LEGACY_AGENT = REPO / "docs" / "results" / "agents" / "ppo_final_best" / ckpt.FILENAME
"""The repository's final PPO agent (64x64, an evade-checkpoint-v1 file): re-sealed as v2 in `agent_run`."""

FUZZ = settings(derandomize=True, database=None, deadline=None, print_blob=False,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                       HealthCheck.data_too_large, HealthCheck.filter_too_much])
"""A fixed seed per test, no example database (CI sees the same inputs every run), no deadline (the
first flight compiles). capsys and the work folder are shared across a test's examples on purpose:
each example clears the one and works in a fresh subfolder of the other."""

EXAMPLES = {
    ("scenario TOML", "parser"): 300, ("scenario TOML", "CLI"): 12,
    ("schedule JSON", "parser"): 300, ("schedule JSON", "CLI"): 12,
    ("budgets TOML", "parser"): 250, ("budgets TOML", "--budget"): 200, ("budgets TOML", "CLI"): 15,
    ("checkpoint bytes", "damaged"): 200, ("checkpoint bytes", "wrong type"): 200,
    ("checkpoint bytes", "sealed, wrong fields"): 20, ("checkpoint bytes", "CLI"): 10,
    ("CLI numeric flags", "parser"): 400,
}
"""Inputs per (format, level): the budget that keeps this file near a minute on a 2-core machine."""

TRIED: collections.Counter = collections.Counter()
"""Inputs tried per (format, level), shrinking included; reported by test_inputs_tried_per_format."""
VALID: collections.Counter = collections.Counter()
"""Of those, the inputs per format that gave a valid result (the others were refused)."""

_serial = itertools.count()

OUTCOME_KEYS = ["evasion_distance_m", "cpa_distance_m", "residual_velocity_mps", "cpa_residual_velocity_mps",
                "time_s", "steps", "escaped", "crashed", "truncated", "pursuer_speed_mps"]
"""The keys of `evade simulate --json` and `evade evaluate --json` (tests/test_cli.py)."""


# --- helpers shared by every format ----------------------------------------------------------------


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


def _fresh(work: Path) -> Path:
    """A new empty folder for one example."""
    path = work / f"x{next(_serial)}"
    path.mkdir()
    return path


def _snapshot(root: Path) -> dict[str, bytes | None]:
    """Everything under root by relative path: a file's bytes, None for a folder (so that a folder a
    failed command made shows too)."""
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else None for p in sorted(root.rglob("*"))}


def _sentinel_dir(parent: Path, name: str = "out") -> Path:
    """An existing output folder holding a file that a failed command must leave alone."""
    out = parent / name
    out.mkdir()
    (out / "SENTINEL").write_text("written by the test; a failed command must not touch it\n")
    return out


def _sentinel_file(parent: Path, name: str) -> Path:
    path = parent / name
    path.write_text("SENTINEL: an earlier result a failed command must not overwrite\n")
    return path


def _cli(capsys, argv: list[str]) -> tuple[int, str, str]:
    """`evade ARGV` in-process: (exit code, stdout, stderr). argparse's exit (SystemExit) is an exit
    code like any other; every other exception escapes, and is a failure of the property."""
    capsys.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    try:
        note(f"evade {' '.join(map(str, argv))!s:.400} -> {rc}\nstderr: {err[-1500:]}")
    except InvalidArgument:  # not inside a property
        pass
    return rc, out, err


def _reject_constant(name: str):
    raise ValueError(f"non-finite number {name} in JSON output")


def _strict_json(text: str):
    """stdout as exactly one JSON object with finite numbers only (no NaN, no Infinity, and no null:
    the CLI writes a non-finite result as null, which hides it)."""
    data = json.loads(text, parse_constant=_reject_constant)

    def walk(v, where):
        assert v is not None, f"null (a non-finite value?) at {where} in {text!r}"
        if isinstance(v, float):
            assert math.isfinite(v), where
        elif isinstance(v, dict):
            for k, x in v.items():
                walk(x, f"{where}.{k}")
        elif isinstance(v, list):
            for i, x in enumerate(v):
                walk(x, f"{where}[{i}]")

    walk(data, "$")
    return data


def _names(msg: str, needles) -> bool:
    """Whether the message holds one of the needles (the field, key, flag or file it should name)."""
    return any(n and n in msg for n in needles)


def _assert_usage_error(rc: int, out: str, err: str, needles=()) -> None:
    """Exit 2: nothing on stdout, `evade: error: ...` on stderr (after argparse's usage line, for the
    errors argparse finds), no traceback, and, when given, one of the needles in the message."""
    assert rc == 2, f"exit code {rc}, expected 2; stderr: {err[-2000:]}"
    assert "Traceback" not in err, err
    assert out == "", f"a failed command printed a result: {out!r}"
    if err.startswith("usage: evade"):
        assert "\nevade: error: " in err, err
    else:
        assert err.startswith("evade: error: "), err
    if needles:
        assert _names(err, needles), f"the message names none of {sorted(needles)}: {err!r}"


def _assert_result_or_usage_error(rc: int, out: str, err: str, needles=()) -> dict | None:
    """Exit 0 with one finite JSON object on stdout (returned), or a usage error (None)."""
    assert rc in (0, 2), f"exit code {rc}; stderr: {err[-2000:]}"
    assert "Traceback" not in err, err
    if rc == 2:
        _assert_usage_error(rc, out, err, needles)
        return None
    return _strict_json(out)


NON_FINITE_TEXT = re.compile(r"(?<![A-Za-z])[-+]?(nan|inf|infinity)(?![A-Za-z])", re.IGNORECASE)


def _assert_acmi_finite(path: Path) -> None:
    text = path.read_text()
    assert text.startswith("FileType=text/acmi/tacview"), text[:80]
    bad = NON_FINITE_TEXT.search(text)
    assert bad is None, f"non-finite number in {path}: ...{text[max(0, bad.start() - 80):bad.end() + 20]}..."


# --- values, as the text a user could type into a file ---------------------------------------------


def _toml_float(x: float) -> str:
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)


def _json_float(x: float) -> str:
    return json.dumps(x)  # NaN, Infinity, -Infinity: what Python's json writes and reads


BIG_DIGITS = ["1" + "0" * 400, "-" + "9" * 400, "1" + "0" * 4300]
"""Integers past float range (400 digits) and past Python's int-from-text limit (4300 digits)."""

DEEP = 100_000
"""Nesting depth of `[[[...`: past the recursion limit of Python's json and tomllib parsers, even under
Hypothesis, which raises the limit while a test runs."""


def _short_repr(value: bytes | str) -> str:
    """The repr of long bytes or text, short: a run of `[` at the end by its length, else cut."""
    plain, bracket = (bytes, b"[") if isinstance(value, bytes) else (str, "[")
    depth = len(value) - len(value.rstrip(bracket))
    if depth > 100:
        return f"{plain(value[:len(value) - depth])!r} + {bracket!r} * {depth}"
    text = plain.__repr__(value)
    return text if len(text) <= 2000 else f"{text[:1500]}... ({len(value)} in all)"


class _Short(bytes):
    """Bytes that print short (Hypothesis prints a failing example's values in full)."""

    def __repr__(self):
        return _short_repr(self)


class _ShortText(str):
    def __repr__(self):
        return _short_repr(self)


def _shown(data) -> str:
    """A file's bytes for a note."""
    return _short_repr(data)


NOT_UTF8 = _Short(b"\x80")
TOML_NESTED = _Short(b"a = " + b"[" * DEEP)
JSON_NESTED = _Short(b"[" * DEEP)
"""Inputs of the explicit examples (`@example`): each made a test fail when this file was written
(docs/testing.md, "Fuzzing"), and stays tried whatever the random draws."""

TOML_SPECIAL = st.sampled_from([
    "nan", "+nan", "-nan", "inf", "+inf", "-inf", "true", "false", '""', '"1.0"', '"nan"', "[]", "[1.0, 2.0]",
    "[nan]", "{}", "{ x = 1 }", "1979-05-27T07:32:00Z", "1979-05-27", "07:32:00", "0x10", "0o17", "0b101",
    "1_000.5", "1e400", "-1e400", "1e-400", "5e-324", "0", "-0", "-0.0", "-1", "1e30", "-1e30",
    "9223372036854775807", "-9223372036854775808", "18446744073709551616", *BIG_DIGITS,
])
TOML_JUNK = st.one_of(
    TOML_SPECIAL,
    st.integers(-(10**30), 10**30).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(_toml_float),
    st.text(max_size=8).map(lambda s: json.dumps(s, ensure_ascii=False)),
)
"""A TOML value of the wrong type or out of any range (or not TOML at all: `0x` floats, dates)."""

JSON_SPECIAL = st.sampled_from([
    "NaN", "-NaN", "Infinity", "-Infinity", "nan", "inf", "1e400", "-1e400", "1e-400", "5e-324", "null", "true",
    "false", '""', '"0"', '"nan"', "[]", "{}", "[0]", "-1", "-0", "-0.0", "1e5", "86400", "86400.0000001",
    "86401", "16", "16.000001", "-16.000001", "90", "90.0000001", "-90.5", "1E2", "0x10", *BIG_DIGITS,
])
JSON_JUNK = st.one_of(
    JSON_SPECIAL,
    st.integers(-(10**30), 10**30).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(_json_float),
    st.text(max_size=8).map(json.dumps),
)


@st.composite
def _damaged_text(draw, data: bytes, nest_prefix: bytes = b"") -> bytes:
    """A text file's bytes damaged as a disk, a download or an editor could: truncated, a byte
    flipped, bytes spliced in (often not UTF-8), replaced by random bytes, a BOM, deep nesting."""
    kind = draw(st.sampled_from(["truncate", "flip", "splice", "random", "bom", "nest", "empty"]))
    if kind == "truncate":
        return data[:draw(st.integers(0, max(len(data) - 1, 0)))]
    if kind == "flip":
        pos = draw(st.integers(0, len(data) - 1))
        return data[:pos] + bytes([data[pos] ^ draw(st.integers(1, 255))]) + data[pos + 1:]
    if kind == "splice":
        pos = draw(st.integers(0, len(data)))
        return data[:pos] + draw(st.binary(min_size=1, max_size=8)) + data[pos:]
    if kind == "random":
        return draw(st.binary(max_size=64))
    if kind == "bom":
        return b"\xef\xbb\xbf" + data
    if kind == "nest":
        return nest_prefix + b"[" * DEEP
    return b""


def _bare_or_quoted(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key, ensure_ascii=False)


def _render_toml(top: dict[str, str], tables: dict[str, dict[str, str]]) -> bytes:
    """TOML text from value texts: the top-level keys first (TOML puts them before any table)."""
    lines = [f"{_bare_or_quoted(k)} = {v}" for k, v in top.items()]
    for name, items in tables.items():
        lines.append(f"\n[{_bare_or_quoted(name)}]")
        lines += [f"{_bare_or_quoted(k)} = {v}" for k, v in items.items()]
    return ("\n".join(lines) + "\n").encode()


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return _toml_float(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, str):
        return json.dumps(v)
    return str(v)


def _near_miss(name: str) -> list[str]:
    """Names a user could type instead of `name`."""
    return [name + "_x", name.upper(), name.replace("_", "-"), name[:-1] or "x", name + "s"]


# --- the scenario TOML ------------------------------------------------------------------------------

SCENARIO_SECTIONS = scenario_config._SECTIONS
DEFAULT_SCENARIO = ScenarioConfig().to_dict()
CROSS_FIELD = ("initial.efv_alpha_deg", "initial.efv_heel_deg", "initial.pfv_alpha_deg", "initial.pfv_beta_deg",
               "simulation.max_time_s")
"""The fields ScenarioConfig checks against each other: a change to one may be reported as the other."""
RECOMPILES = {("simulation", "dt_s"), ("simulation", "max_time_s"), ("physics", "aerodynamics_enabled"),
              ("physics", "thrust_enabled")}
"""Fields whose change recompiles the flight (seconds each: the number of steps, or a switch that
replaces a parameter by a constant of another type): left alone by the CLI test, whose valid inputs
each cost a flight; the parser test covers them."""


def _in_range(section: str, key: str) -> st.SearchStrategy[str]:
    f = {f.name: f for f in dataclasses.fields(SCENARIO_SECTIONS[section])}[key]
    if f.metadata["unit"] == "bool":
        return st.sampled_from(["true", "false"])
    lo, hi = f.metadata["range"]
    return st.one_of(st.sampled_from([repr(float(lo)), repr(float(hi)), str(int(hi)) if float(hi).is_integer()
                                      else repr(hi)]),
                     st.floats(lo, hi).map(repr))


@st.composite
def scenario_toml(draw, for_cli: bool = False) -> tuple[bytes, set[str]]:
    """(file bytes, the names an error message may give): the default scenario with 1-3 edits, or its
    bytes damaged."""
    tables = {s: {k: _toml_value(v) for k, v in values.items()} for s, values in DEFAULT_SCENARIO.items()}
    top: dict[str, str] = {}
    needles = set(CROSS_FIELD) | {"not valid TOML"}
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["value"] * 5 + ["drop_key", "drop_section", "extra_key", "extra_section",
                                                   "not_a_table"]))
        section = draw(st.sampled_from(sorted(SCENARIO_SECTIONS)))
        keys = [f.name for f in dataclasses.fields(SCENARIO_SECTIONS[section])
                if not (for_cli and (section, f.name) in RECOMPILES)]
        if op == "value":
            key = draw(st.sampled_from(keys))
            tables.setdefault(section, {})[key] = draw(st.one_of(_in_range(section, key), TOML_JUNK))
            top.pop(section, None)
            needles |= {f"{section}.{key}", f"[{section}]"}
        elif op == "drop_key" and tables.get(section):
            tables[section].pop(draw(st.sampled_from(sorted(tables[section]))))
        elif op == "drop_section":
            tables.pop(section, None)
        elif op == "extra_key":
            key = draw(st.one_of(st.sampled_from(_near_miss(draw(st.sampled_from(keys)))),
                                 st.text(min_size=1, max_size=6)))
            tables.setdefault(section, {})[key] = draw(st.one_of(st.just("1.0"), TOML_JUNK))
            top.pop(section, None)
            needles |= {f"{section}.", f"[{section}]"}  # unknown, or (by chance) a real key's value
        elif op == "extra_section":
            name = draw(st.one_of(st.sampled_from(["pursuer", "efv2", "EFV", "Pfv", "sim", ""]),
                                  st.text(min_size=1, max_size=6)))
            tables[name] = {"x": "1.0"}
            needles |= {"unknown section", f"[{name}]", f"{name}.x"}  # or (by chance) a real section's
        elif op == "not_a_table":
            tables.pop(section, None)
            top[section] = draw(TOML_JUNK)
            needles |= {f"[{section}]"}
    data = _render_toml(top, tables)
    if draw(st.integers(0, 7)) == 0:
        data = draw(_damaged_text(data, b"a = "))
        needles = None  # any message that names the file
    return _Short(data), needles


def _assert_valid_scenario(cfg: ScenarioConfig) -> None:
    for name, cls in SCENARIO_SECTIONS.items():
        section = getattr(cfg, name)
        for f in dataclasses.fields(cls):
            v = getattr(section, f.name)
            if f.metadata["unit"] == "bool":
                assert isinstance(v, bool)
            else:
                lo, hi = f.metadata["range"]
                assert type(v) is float and math.isfinite(v) and lo <= v <= hi, (name, f.name, v)
    assert ScenarioConfig.from_dict(cfg.to_dict()) == cfg


@settings(FUZZ, max_examples=EXAMPLES["scenario TOML", "parser"])
@given(doc=scenario_toml())
@example(doc=(NOT_UTF8, None))
@example(doc=(TOML_NESTED, None))
@example(doc=(_Short(b"[pfv]\nnav_ratio = " + BIG_DIGITS[0].encode()), {"pfv.nav_ratio"}))
@example(doc=(_Short(b"[pfv]\nnav_ratio = " + BIG_DIGITS[2].encode()), {"pfv.nav_ratio", "not valid TOML"}))
def test_scenario_toml_is_a_valid_config_or_an_error_that_names_the_field(work, doc):
    """ScenarioConfig.from_toml (what --scenario reads): a config whose every field is in its range, or
    ConfigError naming the file and the field, key or section."""
    TRIED["scenario TOML", "parser"] += 1
    data, needles = doc
    path = _fresh(work) / "scenario.toml"
    path.write_bytes(data)
    note(f"scenario.toml: {_shown(data)}")
    try:
        cfg = ScenarioConfig.from_toml(path)
    except ConfigError as err:
        msg = str(err)
        assert str(path) in msg, msg
        assert needles is None or _names(msg, needles), f"{msg!r} names none of {sorted(needles)}"
        return
    _assert_valid_scenario(cfg)
    VALID["scenario TOML"] += 1


@settings(FUZZ, max_examples=EXAMPLES["scenario TOML", "CLI"])
@given(doc=scenario_toml(for_cli=True))
@example(doc=(NOT_UTF8, None))
@example(doc=(_Short(b"[pfv]\nnav_ratio = " + BIG_DIGITS[0].encode()), {"pfv.nav_ratio"}))
def test_simulate_with_a_fuzzed_scenario_flies_or_exits_2(work, capsys, doc):
    """`evade simulate --scenario F --json --acmi A`: a finite outcome and a finite ACMI file, or exit 2
    with A untouched."""
    TRIED["scenario TOML", "CLI"] += 1
    data, needles = doc
    folder = _fresh(work)
    path = folder / "scenario.toml"
    path.write_bytes(data)
    acmi = _sentinel_file(folder, "flight.acmi")
    before = acmi.read_bytes()
    rc, out, err = _cli(capsys, ["simulate", "--scenario", path, "--json", "--quiet", "--acmi", acmi])
    result = _assert_result_or_usage_error(rc, out, err, (needles | {"calibration"}) if needles else ())
    if result is None:
        assert acmi.read_bytes() == before
    else:
        assert list(result) == OUTCOME_KEYS
        _assert_acmi_finite(acmi)
        VALID["scenario TOML"] += 1


# --- the schedule JSON ------------------------------------------------------------------------------

SCHEDULE_KEYS = ("t_s", "alpha_deg", "heel_deg")
ALPHA_LIMIT_DEG, HEEL_LIMIT_DEG = 16.0, 90.0
"""The default scenario's command ranges, which `evade simulate` checks a schedule against."""


def _element(key: str) -> st.SearchStrategy[str]:
    """A value in the column's range, as JSON text."""
    if key == "t_s":
        return st.floats(0.0, 60.0).map(repr)
    limit = ALPHA_LIMIT_DEG if key == "alpha_deg" else HEEL_LIMIT_DEG
    return st.one_of(st.sampled_from([repr(limit), repr(-limit)]), st.floats(-limit, limit).map(repr))


@st.composite
def schedule_json(draw, entries: int | None = None) -> tuple[bytes, set[str] | None]:
    """(file bytes, the names an error message may give): a valid schedule of `entries` targets (1-4
    when None) with 0-3 edits, or its bytes damaged."""
    n = entries or draw(st.integers(1, 4))
    t = sorted(draw(st.lists(st.floats(0.0, 60.0), min_size=n, max_size=n, unique=True)))
    columns: dict[str, list[str] | str] = {
        "t_s": [repr(x) for x in t],
        "alpha_deg": draw(st.lists(_element("alpha_deg"), min_size=n, max_size=n)),
        "heel_deg": draw(st.lists(_element("heel_deg"), min_size=n, max_size=n)),
    }
    needles = {"not valid JSON"}
    top_level = None
    for _ in range(draw(st.integers(0, 3))):
        op = draw(st.sampled_from(["element"] * 4 + ["column", "drop_key", "extra_key", "unsorted", "shorten",
                                                     "top_level"]))
        key = draw(st.sampled_from(SCHEDULE_KEYS))
        col = columns.get(key)
        if op == "element" and isinstance(col, list) and col:  # a column an earlier edit emptied has none
            col[draw(st.integers(0, len(col) - 1))] = draw(st.one_of(_element(key), JSON_JUNK))
            needles.add(key)
        elif op == "column":
            columns[key] = draw(st.one_of(JSON_JUNK, st.lists(JSON_JUNK, max_size=3).map(
                lambda xs: "[" + ", ".join(xs) + "]")))
            needles |= {key}
        elif op == "drop_key":
            columns.pop(key, None)
            needles |= {"missing", key}
        elif op == "extra_key":
            name = draw(st.one_of(st.sampled_from(_near_miss(key) + ["beta_deg", ""]), st.text(max_size=6)))
            columns[name] = draw(st.one_of(st.just("[0.0]"), JSON_JUNK))
            needles |= {"unknown schedule key", name}  # a schedule key's name replaces that column
        elif op == "unsorted" and isinstance(columns.get("t_s"), list) and len(columns["t_s"]) > 1:
            i = draw(st.integers(1, len(columns["t_s"]) - 1))
            columns["t_s"][i] = columns["t_s"][i - 1] if draw(st.booleans()) else columns["t_s"][0]
            needles |= {"t_s must increase"}
        elif op == "shorten" and isinstance(col, list) and col:
            col.pop()
            needles |= {"differ in length", key}
        elif op == "top_level":
            top_level = draw(st.one_of(JSON_JUNK, st.just("[]"), st.just("[{}]")))
            needles |= {"must be a JSON object"}
    if top_level is not None:
        text = top_level
    else:
        text = "{" + ", ".join(f"{json.dumps(k)}: {'[' + ', '.join(v) + ']' if isinstance(v, list) else v}"
                               for k, v in columns.items()) + "}"
    data = text.encode()
    if draw(st.integers(0, 7)) == 0:
        data = draw(_damaged_text(data))
        needles = None
    return _Short(data), needles


def _assert_valid_schedule(s: Schedule) -> None:
    n = len(s.t_s)
    assert n >= 1 and len(s.alpha_deg) == n and len(s.heel_deg) == n
    for col in (s.t_s, s.alpha_deg, s.heel_deg):
        assert all(type(v) is float and math.isfinite(v) for v in col), col
    assert all(0.0 <= a < b <= MAX_T_S for a, b in zip(s.t_s, s.t_s[1:])) and 0.0 <= s.t_s[0] <= MAX_T_S
    assert all(abs(a) <= ALPHA_LIMIT_DEG for a in s.alpha_deg) and all(abs(h) <= HEEL_LIMIT_DEG for h in s.heel_deg)
    assert Schedule.from_dict(s.to_dict(), ALPHA_LIMIT_DEG, HEEL_LIMIT_DEG) == s


@settings(FUZZ, max_examples=EXAMPLES["schedule JSON", "parser"])
@given(doc=schedule_json())
@example(doc=(JSON_NESTED, None))
@example(doc=(_Short(b'{"t_s": [' + BIG_DIGITS[0].encode() + b'], "alpha_deg": [0], "heel_deg": [0]}'), {"t_s"}))
@example(doc=(_Short(b'{"t_s": [' + BIG_DIGITS[2].encode() + b'], "alpha_deg": [0], "heel_deg": [0]}'),
              {"t_s", "not valid JSON"}))
def test_schedule_json_is_a_valid_schedule_or_an_error_that_names_the_entry(work, doc):
    """Schedule.from_json (what --schedule reads): a schedule of finite, increasing, in-range targets,
    or ScheduleError naming the file and the key."""
    TRIED["schedule JSON", "parser"] += 1
    data, needles = doc
    path = _fresh(work) / "schedule.json"
    path.write_bytes(data)
    note(f"schedule.json: {_shown(data)}")
    try:
        s = Schedule.from_json(path, ALPHA_LIMIT_DEG, HEEL_LIMIT_DEG)
    except ScheduleError as err:
        msg = str(err)
        assert str(path) in msg, msg
        assert needles is None or _names(msg, needles), f"{msg!r} names none of {sorted(needles)}"
        return
    _assert_valid_schedule(s)
    VALID["schedule JSON"] += 1


@settings(FUZZ, max_examples=EXAMPLES["schedule JSON", "CLI"])
@given(doc=schedule_json(entries=1))
@example(doc=(_Short(b'{"t_s": [' + BIG_DIGITS[0].encode() + b'], "alpha_deg": [0], "heel_deg": [0]}'), {"t_s"}))
def test_simulate_with_a_fuzzed_schedule_flies_or_exits_2(work, capsys, doc):
    """`evade simulate --schedule F --json --acmi A`. One target each, as the no-manoeuvre flight holds:
    one compiled flight serves every valid input here and in the scenario test (a schedule's length is
    a shape); the parser test fuzzes schedules of 1-4 targets."""
    TRIED["schedule JSON", "CLI"] += 1
    data, needles = doc
    folder = _fresh(work)
    path = folder / "schedule.json"
    path.write_bytes(data)
    acmi = _sentinel_file(folder, "flight.acmi")
    before = acmi.read_bytes()
    rc, out, err = _cli(capsys, ["simulate", "--schedule", path, "--json", "--quiet", "--acmi", acmi])
    result = _assert_result_or_usage_error(rc, out, err, needles or ())
    if result is None:
        assert acmi.read_bytes() == before and str(path) in err
    else:
        assert list(result) == OUTCOME_KEYS
        _assert_acmi_finite(acmi)
        VALID["schedule JSON"] += 1


# --- the budgets of `evade reproduce` ---------------------------------------------------------------

PRESET = "smoke"
BUDGET_SECTIONS = {f.name: typing.get_type_hints(type(getattr(reproduce.PRESETS[PRESET], f.name)))
                   for f in dataclasses.fields(reproduce.Budgets)}
"""Section -> field -> type, of the budgets tables."""
BUDGET_KEYS = sorted(f"{s}.{k}" for s, hints in BUDGET_SECTIONS.items() for k in hints)


def _budget_value(tp) -> st.SearchStrategy:
    """A value of the right type and sign (so the error, if any, is the stage's, not the type check's)."""
    if typing.get_origin(tp) is tuple:
        item = typing.get_args(tp)[0]
        if item is str:
            return st.lists(st.sampled_from(list(LEARNERS) + ["td3", ""]), max_size=3)
        return st.lists(_budget_value(item), max_size=3)
    if tp is int:
        return st.one_of(st.integers(1, 30), st.integers(1, 10**7), st.just(2**63))
    return st.one_of(st.floats(1e-6, 10.0), st.just(1e300))


LIST_JUNK = st.sampled_from(["[nan]", "[inf]", '[1, "a"]', "[[1]]", "[0]", "[-1]", "[1.5]", "[true]", "[1e400]",
                             f"[{BIG_DIGITS[0]}]", '["ppo", 1]', "[{}]"])


@st.composite
def budgets_toml(draw) -> tuple[bytes, set[str] | None]:
    """(file bytes, the names an error may give): a few budgets of the preset, edited, or damaged."""
    preset = reproduce.PRESETS[PRESET].to_dict()
    tables: dict[str, dict[str, str]] = {}
    top: dict[str, str] = {}
    needles = {"optimum budgets"}  # OptimizeConfig's cross-checks (block_steps, iterations, learning_rate)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["value"] * 3 + ["junk"] * 3 + ["extra_key", "extra_section", "not_a_table"]))
        section = draw(st.sampled_from(sorted(BUDGET_SECTIONS)))
        key = draw(st.sampled_from(sorted(BUDGET_SECTIONS[section])))
        if op == "value":  # the error may name another field its check compares it with
            tables.setdefault(section, {})[key] = _toml_value(draw(_budget_value(BUDGET_SECTIONS[section][key])))
            needles |= {f"{section}.{key}", section}
        elif op == "junk":
            tables.setdefault(section, {})[key] = draw(st.one_of(TOML_JUNK, LIST_JUNK))
            needles |= {f"{section}.{key}", section}
        elif op == "extra_key":
            tables.setdefault(section, {})[draw(st.sampled_from(_near_miss(key)))] = _toml_value(preset[section][key])
            needles |= {"unknown budget"}
        elif op == "extra_section":
            tables[draw(st.sampled_from(["sac", "PPO", "es2", "budgets"]))] = {key: "1"}
            needles |= {"unknown budget"}
        elif op == "not_a_table":
            tables.pop(section, None)
            top[section] = draw(TOML_JUNK)
            needles |= {f"{section!r} must be a table"}
        top = {k: v for k, v in top.items() if k not in tables}
    data = _render_toml(top, tables)
    if draw(st.integers(0, 7)) == 0:
        data = draw(_damaged_text(data, b"a = "))
        needles = None
    return _Short(data), needles


@st.composite
def budget_overrides(draw) -> tuple[list[str], set[str]]:
    """1-3 `--budget KEY=VALUE` texts and the names an error may give."""
    items, needles = [], {"optimum budgets", "expected KEY=VALUE", "unknown budget"}
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.one_of(st.sampled_from(BUDGET_KEYS),
                             st.sampled_from(BUDGET_KEYS).flatmap(lambda k: st.sampled_from(_near_miss(k))),
                             st.text(max_size=8)))
        raw = draw(st.one_of(JSON_JUNK, LIST_JUNK, st.text(max_size=8),
                             st.just(_ShortText("[" * DEEP)),
                             _budget_value(int).map(json.dumps), st.lists(st.integers(-3, 30)).map(json.dumps)))
        items.append(_ShortText(draw(st.sampled_from([f"{key}={raw}", key, f"{key}=", f"={raw}"]))))
        needles |= {key.strip(), key.strip().partition(".")[0]}
    return items, needles


def _assert_the_stages_accept(b: reproduce.Budgets) -> None:
    """Budgets that `load_budgets` accepts are ones every stage accepts: the command promises that bad
    budgets fail before any work (cmd_reproduce), not minutes later in the stage that reads them."""
    assert b.ppo.configs and set(b.ppo.configs) <= {c.index for c in paper_grid()}, (
        f"ppo.configs = {list(b.ppo.configs)} accepted; the PPO sweep needs Table 5 indices (1-24)")
    for c in paper_grid():
        if c.index in b.ppo.configs:
            b.ppo.config(c.arch)  # PPOConfig's checks (one update at least, ...)
    algos = ["ppo"] + [a for a in b.comparison.algos if a != "ppo"]
    assert set(algos) <= set(LEARNERS) and len(set(algos)) == len(algos), (
        f"comparison.algos = {list(b.comparison.algos)} accepted; `evade compare` refuses it")
    for a in algos:
        LEARNERS[a][1](total_steps=b.comparison.steps)
    assert set(b.es.setups) <= set(range(1, 13)), f"es.setups = {list(b.es.setups)} accepted; Table 6 has 1-12"
    RefineRequest(agent="start", generations=b.es.generations, candidates=b.es.candidates, sigma=b.es.sigma)
    b.optimum.config()
    b.robustness.config()


def test_the_fuzzed_presets_pass_the_stage_checks():
    """The oracle of the budget properties holds for every preset as shipped."""
    for name in reproduce.PRESETS:
        _assert_the_stages_accept(load_budgets(name))


@settings(FUZZ, max_examples=EXAMPLES["budgets TOML", "parser"])
@given(doc=budgets_toml())
@example(doc=(NOT_UTF8, None))
@example(doc=(TOML_NESTED, None))
@example(doc=(_Short(b"[es]\nsigma = " + BIG_DIGITS[0].encode()), {"es.sigma"}))
@example(doc=(_Short(b"[ppo]\nconfigs = []\n"), {"ppo.configs"}))  # accepted; the sweep fails on it later
@example(doc=(_Short(b"[ppo]\nsteps = 1\n"), {"ppo.steps", "ppo"}))
@example(doc=(_Short(b'[comparison]\nalgos = ["sac", "sac"]\n'), {"comparison.algos"}))
@example(doc=(_Short(b"[es]\nsetups = [13]\n"), {"es.setups"}))
@example(doc=(_Short(b"[robustness]\nsteps = 1\n"), {"robustness.steps", "robustness"}))
def test_budgets_toml_is_accepted_by_every_stage_or_refused_by_name(work, doc):
    """load_budgets with --budgets F: budgets every stage accepts, or ReproduceError naming the budget."""
    TRIED["budgets TOML", "parser"] += 1
    data, needles = doc
    path = _fresh(work) / "budgets.toml"
    path.write_bytes(data)
    note(f"budgets.toml: {_shown(data)}")
    try:
        b = load_budgets(PRESET, str(path))
    except ReproduceError as err:
        msg = str(err)
        # `--budgets F: ...` is what the TOML parser refused; damaged bytes may also parse to a bad budget
        needles = (needles or {*BUDGET_KEYS, "optimum budgets", "unknown budget", "must be a table"}) | {
            f"--budgets {path}: "}
        assert _names(msg, needles), f"{msg!r} names none of {sorted(needles)}"
        return
    _assert_the_stages_accept(b)
    VALID["budgets TOML"] += 1


@settings(FUZZ, max_examples=EXAMPLES["budgets TOML", "--budget"])
@given(doc=budget_overrides())
@example(doc=([_ShortText("comparison.algos=" + "[" * DEEP)], {"comparison.algos"}))
@example(doc=([_ShortText("ppo.steps=" + BIG_DIGITS[2])], {"ppo.steps"}))
@example(doc=(["es.sigma=" + BIG_DIGITS[0]], {"es.sigma"}))
def test_budget_overrides_are_accepted_by_every_stage_or_refused_by_name(doc):
    """load_budgets with --budget KEY=VALUE: budgets every stage accepts, or ReproduceError naming the key."""
    TRIED["budgets TOML", "--budget"] += 1
    items, needles = doc
    try:
        b = load_budgets(PRESET, None, items)
    except ReproduceError as err:
        msg = str(err)
        assert _names(msg, needles), f"{msg!r} names none of {sorted(needles)}"
        return
    _assert_the_stages_accept(b)
    VALID["budgets TOML"] += 1


@settings(FUZZ, max_examples=EXAMPLES["budgets TOML", "CLI"])
@given(doc=budgets_toml(), overrides=st.one_of(st.just(None), budget_overrides()),
       preset=st.sampled_from([PRESET] * 4 + ["SMOKE", "paper ", ""]))
@example(doc=(NOT_UTF8, None), overrides=None, preset=PRESET)
def test_reproduce_refuses_bad_budgets_before_any_work(work, capsys, doc, overrides, preset):
    """`evade reproduce --budgets F [--budget K=V] --out DIR`, run only when the budgets are refused (a
    valid one starts the pipeline): exit 2 and DIR as it was."""
    TRIED["budgets TOML", "CLI"] += 1
    data, _ = doc
    folder = _fresh(work)
    path = folder / "budgets.toml"
    path.write_bytes(data)
    items = overrides[0] if overrides else []
    try:
        load_budgets(preset, str(path), items)
        VALID["budgets TOML"] += 1
        return  # valid: `evade reproduce` would run the pipeline (the parser test checks the stages)
    except Exception:  # noqa: BLE001  ReproduceError, or a bug the CLI must still turn into exit 2
        pass
    out = _sentinel_dir(folder)
    before = _snapshot(out)
    argv = ["reproduce", "--preset", preset, "--budgets", path, "--out", out, "--quiet"]
    for item in items:
        argv += [f"--budget={item}"]
    rc, stdout, err = _cli(capsys, argv)
    _assert_usage_error(rc, stdout, err)
    assert _snapshot(out) == before


# --- checkpoint bytes -------------------------------------------------------------------------------


AGENT_META, AGENT_STATE = ckpt.read_meta(LEGACY_AGENT)
"""The agent's metadata and arrays (read once: the checkpoint strategies draw edits of them)."""


@pytest.fixture(scope="module")
def agent_run(tmp_path_factory) -> Path:
    """A run directory holding the repository's PPO agent re-sealed as evade-checkpoint-v2 (the format
    with a checksum; v1 files load unverified, so damage to them is not always detectable)."""
    run = tmp_path_factory.mktemp("agent") / "ppo_final_best"
    run.mkdir()
    ckpt.save(run / ckpt.FILENAME, AGENT_STATE, AGENT_META)
    assert flax.serialization.msgpack_restore((run / ckpt.FILENAME).read_bytes())["format"] == ckpt.FORMAT
    return run


_POSITION = st.one_of(st.integers(0, 200), st.integers(0, 2**18), st.integers(-200, -1))
"""A byte's position: in the header, anywhere (taken modulo the length), or from the end."""


@st.composite
def byte_damage(draw) -> tuple:
    """How to damage a file's bytes, as a short description (`_damaged` applies it): truncated, bytes
    flipped, spliced in, appended, zeroed, or the whole replaced."""
    kind = draw(st.sampled_from(["truncate", "flip", "flip", "splice", "append", "zero", "random"]))
    if kind == "truncate":
        return kind, draw(_POSITION)
    if kind == "flip":
        return kind, tuple(draw(st.lists(st.tuples(_POSITION, st.integers(1, 255)), min_size=1, max_size=4)))
    if kind == "splice":
        return kind, draw(_POSITION), draw(st.binary(min_size=1, max_size=16))
    if kind == "zero":
        return kind, draw(_POSITION), draw(st.integers(1, 64))
    return kind, draw(st.binary(min_size=1 if kind == "append" else 0, max_size=256 if kind == "random" else 16))


def _damaged(data: bytes, damage: tuple) -> bytes:
    """The bytes after `damage` (byte_damage); never the bytes unchanged."""
    n = len(data)
    kind, *args = damage
    if kind == "truncate":
        out = data[:args[0] % n]
    elif kind == "flip":
        buf = bytearray(data)
        for pos, mask in args[0]:
            buf[pos % n] ^= mask
        out = bytes(buf)
    elif kind == "splice":
        out = data[:args[0] % n] + args[1] + data[args[0] % n:]
    elif kind == "append":
        out = data + args[0]
    elif kind == "zero":
        out = data[:args[0] % n] + bytes(args[1]) + data[args[0] % n + args[1]:]
    else:
        out = args[0]
    return out if out != data else data[:-1]  # zeros over zeros, flips that cancel: damage nonetheless


MSGPACK_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=10)
    | st.binary(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=10,
)
META_TEXT = st.one_of(
    st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
                 lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
                 max_leaves=8).map(json.dumps),
    JSON_JUNK, st.sampled_from([_ShortText("[" * DEEP), '{"run": ' + BIG_DIGITS[2] + "}"]), st.text(max_size=10),
)
"""The metadata text of a checkpoint: JSON of any shape, JSON past the parser's limits, or not JSON."""


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _seal(payload: bytes, fmt: str = ckpt.FORMAT) -> bytes:
    return _pack({"format": fmt, "sha256": hashlib.sha256(payload).hexdigest(), "payload": payload})


def wrong_type_files() -> st.SearchStrategy[bytes]:
    return _wrong_type_files().map(_Short)


@st.composite
def _wrong_type_files(draw) -> bytes:
    """Files that are not this checkpoint: msgpack of anything, v2 envelopes with a wrong checksum or
    payload, sealed payloads holding anything, v1 files holding anything, other formats' bytes."""
    kind = draw(st.sampled_from(["msgpack", "envelope", "sealed", "legacy", "other"]))
    if kind == "msgpack":
        return _pack(draw(MSGPACK_VALUES))
    if kind == "envelope":
        return _pack({"format": ckpt.FORMAT, "sha256": draw(st.one_of(st.text(max_size=64), MSGPACK_VALUES)),
                      "payload": draw(st.one_of(st.binary(max_size=64), MSGPACK_VALUES))})
    inner = draw(st.one_of(
        st.fixed_dictionaries({"meta": META_TEXT, "state": MSGPACK_VALUES}),
        st.fixed_dictionaries({"meta": META_TEXT}), st.fixed_dictionaries({"meta": MSGPACK_VALUES}),
        MSGPACK_VALUES))
    if kind == "sealed":
        return _seal(_pack(inner))
    if kind == "legacy":
        return _pack({"format": ckpt.LEGACY_FORMAT, **inner} if isinstance(inner, dict) else
                     {"format": ckpt.LEGACY_FORMAT, "meta": inner})
    return draw(st.sampled_from([b"", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", b'{"t_s": [0], "alpha_deg": [16]}',
                                 b"[pfv]\nnav_ratio = 4\n", ckpt.FORMAT.encode(), b"\x00" * 64]))


@settings(FUZZ, max_examples=EXAMPLES["checkpoint bytes", "damaged"])
@given(damage=byte_damage())
def test_a_damaged_checkpoint_is_refused(work, agent_run, damage):
    """Every change to a v2 file's bytes is found (parse error, missing field or checksum): read_meta,
    which every load goes through, raises CheckpointError naming the file."""
    TRIED["checkpoint bytes", "damaged"] += 1
    path = work / "damaged.msgpack"
    path.write_bytes(_damaged((agent_run / ckpt.FILENAME).read_bytes(), damage))
    with pytest.raises(ckpt.CheckpointError) as exc:
        ckpt.read_meta(path)
    assert str(path) in str(exc.value)


@settings(FUZZ, max_examples=EXAMPLES["checkpoint bytes", "wrong type"])
@given(blob=wrong_type_files())
@example(blob=_Short(_pack({"format": ckpt.LEGACY_FORMAT, "meta": b"\x80", "state": {}})))
@example(blob=_Short(_seal(_pack({"meta": '{"run": ' + BIG_DIGITS[2] + "}", "state": {}}))))
@example(blob=_Short(_seal(_pack({"meta": "[" * DEEP, "state": {}}))))
def test_a_file_of_another_type_is_refused_or_read_as_a_mapping(work, blob):
    """read_meta of a file that is not a checkpoint: CheckpointError naming the file, or (only for a
    well-formed envelope) a metadata mapping and a state."""
    TRIED["checkpoint bytes", "wrong type"] += 1
    path = work / "wrong.msgpack"
    path.write_bytes(blob)
    note(f"file: {_shown(blob)}")
    try:
        meta, _ = ckpt.read_meta(path)
    except ckpt.CheckpointError as err:
        assert str(path) in str(err)
        return
    assert isinstance(meta, dict)
    VALID["checkpoint bytes"] += 1


_JUNK_FIELD_VALUES = st.sampled_from([None, True, "x", "", [], {}, [1], -1, 0, 10**30, 2**64, 1.5, float("nan"),
                                      float("inf"), "ppo ", "PPO", {"x": 1}])


def _meta_paths(meta, prefix=()) -> list[tuple]:
    paths = []
    for k, v in meta.items():
        paths.append(prefix + (k,))
        if isinstance(v, dict):
            paths += _meta_paths(v, prefix + (k,))
    return paths


WRONG_ARRAYS = {"float32[3]": lambda leaf: np.zeros(3, np.float32),
                "as float64": lambda leaf: np.asarray(leaf, np.float64),
                "extra axis": lambda leaf: np.asarray(leaf)[None]}
"""What an edit may put in place of one of the state's arrays."""


@st.composite
def checkpoint_edits(draw, paths: list[tuple], n_arrays: int) -> list[tuple]:
    """1-2 edits of a checkpoint's contents: ("set", metadata path, a value of the wrong type),
    ("drop", metadata path) or ("array", index of a state array, what replaces it). A list, so that a
    failing example prints as what was changed."""
    edits = []
    for _ in range(draw(st.integers(1, 2))):
        op = draw(st.sampled_from(["set"] * 3 + ["drop", "array"]))
        if op == "array":
            edits.append(("array", draw(st.integers(0, n_arrays - 1)), draw(st.sampled_from(sorted(WRONG_ARRAYS)))))
        elif op == "drop":
            edits.append(("drop", draw(st.sampled_from(paths))))
        else:
            edits.append(("set", draw(st.sampled_from(paths)), draw(_JUNK_FIELD_VALUES)))
    return edits


def _edited(meta: dict, state: dict, edits: list[tuple]) -> tuple[dict, dict]:
    """The checkpoint's (metadata, state) after the edits (an edit under a removed table does nothing)."""
    meta = copy.deepcopy(meta)
    for edit in edits:
        if edit[0] == "array":
            _, index, kind = edit
            where, leaf = jax.tree_util.tree_leaves_with_path(state)[index]
            wrong = WRONG_ARRAYS[kind](leaf)
            state = jax.tree_util.tree_map_with_path(lambda p, x: wrong if p == where else x, state)
            continue
        path, parent = edit[1], meta
        for k in path[:-1]:
            parent = parent.get(k) if isinstance(parent, dict) else None
        if isinstance(parent, dict):
            if edit[0] == "drop":
                parent.pop(path[-1], None)
            else:
                parent[path[-1]] = edit[2]
    return meta, state


AGENT_EDITS = checkpoint_edits(_meta_paths(AGENT_META), len(jax.tree_util.tree_leaves(AGENT_STATE)))
"""Edits that give the agent's metadata (or arrays) a wrong type, a missing field or a wrong shape; the
tests seal the result with a correct checksum: a file from another version of evade, or edited by
hand."""


@settings(FUZZ, max_examples=EXAMPLES["checkpoint bytes", "sealed, wrong fields"])
@given(edits=AGENT_EDITS)
@example(edits=[("set", ("run",), None)])
@example(edits=[("drop", ("run", "config"))])
@example(edits=[("set", ("run", "config"), None)])
@example(edits=[("set", ("run", "algo"), [])])
@example(edits=[("set", ("run", "lr0"), "x")])
@example(edits=[("drop", ("run", "seed"))])
@example(edits=[("set", ("run", "seed"), 10**30)])
@example(edits=[("set", ("run", "scenario", "pfv", "nav_ratio"), 99)])
def test_a_sealed_checkpoint_with_wrong_fields_loads_or_is_refused(work, edits):
    """load_agent (what --agent reads) of a checksum-valid file whose metadata or arrays have the wrong
    type or shape: an Agent, or CheckpointError."""
    TRIED["checkpoint bytes", "sealed, wrong fields"] += 1
    meta, state = _edited(AGENT_META, AGENT_STATE, edits)
    note(f"meta: {json.dumps(meta)[:3000]}")
    run = _fresh(work)
    ckpt.save(run / ckpt.FILENAME, state, meta)
    try:
        agent = load_agent(run)
    except ckpt.CheckpointError as err:
        assert str(run) in str(err) or "config" in str(err), str(err)
        return
    finally:
        shutil.rmtree(run)
    assert isinstance(agent, Agent)
    VALID["checkpoint bytes"] += 1


@settings(FUZZ, max_examples=EXAMPLES["checkpoint bytes", "CLI"])
@given(command=st.sampled_from(["evaluate", "export"]),
       change=st.one_of(byte_damage().map(lambda d: ("bytes", d)), AGENT_EDITS.map(lambda e: ("sealed", e))))
@example(command="evaluate", change=("sealed", [("set", ("run", "scenario"), None)]))
@example(command="export", change=("sealed", [("drop", ("run", "seed"))]))
def test_evaluate_and_export_refuse_a_damaged_agent_and_keep_their_outputs(work, capsys, agent_run, command, change):
    """`evade evaluate --agent D --json --schedule-out S` and `evade export --agent D --out S`, D a
    damaged copy of the agent (its bytes, or its fields sealed anew): exit 2, the message names D or
    the config, S unchanged."""
    TRIED["checkpoint bytes", "CLI"] += 1
    folder = _fresh(work)
    run = folder / "run"
    run.mkdir()
    if change[0] == "bytes":
        (run / ckpt.FILENAME).write_bytes(_damaged((agent_run / ckpt.FILENAME).read_bytes(), change[1]))
    else:
        meta, state = _edited(AGENT_META, AGENT_STATE, change[1])
        ckpt.save(run / ckpt.FILENAME, state, meta)
    target = _sentinel_file(folder, "schedule.json" if command == "evaluate" else "actor.npz")
    before = target.read_bytes()
    argv = (["evaluate", "--agent", run, "--json", "--quiet", "--schedule-out", target] if command == "evaluate"
            else ["export", "--agent", run, "--format", "npz", "--out", target, "--quiet"])
    rc, out, err = _cli(capsys, argv)
    if rc == 0:  # a sealed file whose edits do not matter to the flight (e.g. its wall time)
        assert command == "export" or list(_strict_json(out)) == OUTCOME_KEYS
        VALID["checkpoint bytes"] += 1
    else:
        _assert_usage_error(rc, out, err, (str(run), "config"))
        assert target.read_bytes() == before
    shutil.rmtree(folder)


def test_the_intact_agent_flies_to_a_finite_result_and_a_replayable_schedule(work, capsys, agent_run):
    """The control of the checkpoint properties: the undamaged copy evaluates (exit 0, finite JSON)
    and writes a schedule that the schedule parser accepts."""
    TRIED["checkpoint bytes", "CLI"] += 1
    target = _sentinel_file(_fresh(work), "schedule.json")
    rc, out, err = _cli(capsys, ["evaluate", "--agent", agent_run, "--json", "--quiet", "--schedule-out", target])
    assert rc == 0, err
    result = _strict_json(out)
    assert list(result) == OUTCOME_KEYS and result["escaped"] is True
    _assert_valid_schedule(Schedule.from_json(target, ALPHA_LIMIT_DEG, HEEL_LIMIT_DEG))
    VALID["checkpoint bytes"] += 1


# --- the command line's numeric flags ---------------------------------------------------------------

FLAG_CASES = [
    (("train", "ppo"), "--steps", PPOConfig), (("train", "ppo"), "--lr0", PPOConfig),
    (("train", "ppo"), "--gamma", PPOConfig), (("train", "ppo"), "--arch", PPOConfig),
    (("train", "ppo"), "--num-envs", PPOConfig), (("train", "ppo"), "--seed", None),
    (("refine",), "--sigma", RefineRequest), (("refine",), "--generations", RefineRequest),
    (("refine",), "--seed", RefineRequest),
    (("robustness",), "--samples", None),
    (("optimize",), "--starts", OptimizeConfig), (("optimize",), "--seed", OptimizeConfig),
]
"""(command, flag, the config its value goes to; None: checked by the command itself)."""

FLAG_SPECIAL = st.sampled_from([
    "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e6", "3.5M", "500k", "2G", "3_500_000", "1e308", "1e309",
    "-1e309", "1e-320", "-0", "0", "-1", "+5", "5.0", "5.5", "", " ", "0x10", "1,000", "1e3,1e3", "64,64",
    "16,,16", "0,4", "4096,4097", "64,", ",", "١٢٣", "１２", "²", "nanM", "infk", "1e400M", "9.9e18",
    "9223372036854775807", "9223372036854775808", "-9223372036854775809", "18446744073709551616",
    "9" * 30, "9" * 4400, "1" + "0" * 30 + "k", "0.0001", "1e-3", "1.0000000000000002", "0.9999999999999999",
])
FLAG_TEXT = st.one_of(
    FLAG_SPECIAL,
    st.integers(-(10**25), 10**25).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.tuples(st.integers(-5, 5000), st.sampled_from(["", "k", "M", "G", "e3", ".5"])).map(lambda t: f"{t[0]}{t[1]}"),
    st.lists(st.integers(-2, 5000), min_size=1, max_size=4).map(lambda xs: ",".join(map(str, xs))),
    st.text(st.characters(exclude_characters="\x00"), max_size=8),
)
"""What a user could type after a numeric flag (an argv string cannot hold a NUL)."""


@pytest.fixture(scope="module")
def parser():
    return build_parser()


def _names_a_flag(msg: str, command: tuple[str, ...], parser) -> bool:
    sub = parser
    for word in command:
        sub = {a.dest: a for a in sub._subparsers._group_actions}[
            "command" if sub is parser else "algo"].choices[word]
    options = {s for a in sub._actions for s in a.option_strings} - {"-h", "--help"}
    return any(re.search(re.escape(o) + r"(?![\w-])", msg) for o in options)


@settings(FUZZ, max_examples=EXAMPLES["CLI numeric flags", "parser"])
@given(case=st.sampled_from(FLAG_CASES), text=FLAG_TEXT, joined=st.booleans())
@example(case=(("train", "ppo"), "--seed", None), text="9.9e18", joined=False)
@example(case=(("optimize",), "--seed", OptimizeConfig), text="1e19", joined=True)
@example(case=(("refine",), "--seed", RefineRequest), text="1e19", joined=False)
def test_a_numeric_flag_is_accepted_by_its_config_or_refused_by_name(work, capsys, agent_run, parser, case, text,
                                                                       joined):
    """`--flag VALUE` (or `--flag=VALUE`): argparse refuses it naming the flag (exit 2), the config
    refuses it naming a flag (exit 2, checked through `evade` itself, before any work), or the value is
    one the command can use. Valid values are not run (they would train or optimise)."""
    TRIED["CLI numeric flags", "parser"] += 1
    command, flag, config_cls = case
    folder = _fresh(work)
    out = _sentinel_dir(folder)
    before = _snapshot(out)
    base = {("train", "ppo"): ["--out", out], ("refine",): ["--agent", agent_run, "--out", out],
            ("robustness",): ["--agent", folder / "no-such-run", "--out", out],
            ("optimize",): ["--out", out]}[command]
    argv = [str(a) for a in [*command, *base, *([f"{flag}={text}"] if joined else [flag, text]), "--quiet"]]
    capsys.readouterr()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        err = capsys.readouterr().err
        _assert_usage_error(exc.code, "", err, (f"evade: error: argument {flag}",))
        assert _snapshot(out) == before
        return
    value = getattr(args, {"--steps": "total_steps"}.get(flag, flag[2:].replace("-", "_")))
    note(f"parsed {flag} {text!r} as {value!r}")
    refused = None
    if config_cls is not None:
        try:
            flags.from_args(config_cls, args, **({"agent": str(agent_run)} if config_cls is RefineRequest else {}))
        except ValueError as err:
            refused = flags.name_flags(str(err), config_cls)
            assert _names_a_flag(refused, command, parser), f"{refused!r} names no flag of evade {' '.join(command)}"
    if refused is None and flag != "--samples":  # valid: the command would start its work
        if flag == "--seed":
            jax.random.PRNGKey(value)  # what the command seeds with it: a seed it accepts must fit
        VALID["CLI numeric flags"] += 1
        return
    rc, stdout, err = _cli(capsys, argv)  # refused, or --samples (which stops at the missing agent)
    _assert_usage_error(rc, stdout, err)
    assert _names_a_flag(err, command, parser), err
    assert _snapshot(out) == before


# --- the report -------------------------------------------------------------------------------------


def test_inputs_tried_per_format(request, capsys, record_property):
    """Inputs tried per format by the tests above that ran (printed even without -s; in the JUnit XML
    as properties). When all passed, each property got at least its budget (a failing one stops early
    and shrinks)."""
    if not TRIED:
        pytest.skip("no fuzz test ran before this one")
    per_format = collections.Counter()
    for (fmt, _), n in TRIED.items():
        per_format[fmt] += n
    lines = ["fuzz: inputs tried per format (derandomised; shrinking included)"]
    for fmt, total in per_format.items():
        levels = ", ".join(f"{level} {n}" for (f, level), n in TRIED.items() if f == fmt)
        lines.append(f"fuzz:   {fmt:<18} {total:>4} inputs, {VALID[fmt]:>3} valid, {total - VALID[fmt]:>3} refused  "
                     f"({levels})")
        record_property(f"fuzz {fmt}", total)
    with capsys.disabled():
        print("\n" + "\n".join(lines))
    if request.session.testsfailed == 0:
        for key, n in TRIED.items():
            assert n >= EXAMPLES[key], (key, n)
