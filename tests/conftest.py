"""Fixtures shared by the whole session (docs/testing.md, "Suite wall time").

The suite's most expensive setup is one `evade reproduce --preset smoke` (every stage, from the
calibration to the report). It runs once per session here, and every test that reads its outputs
shares it; a test that reruns or changes a folder works on a copy (`smoke_copy`), so no test sees
another's edits and the order of the tests does not matter.

Compiled functions are shared within the session by the persistent compile cache that evade turns on
(EVADE_JAX_CACHE, which scripts/test.sh points at a fresh folder per session): a function compiled by
one test file, or by the `python -m evade.cli` subprocesses the tests start, is loaded, not
recompiled, by the next that needs it.
"""

import shutil
import time
from pathlib import Path

import pytest

SMOKE = ["reproduce", "--preset", "smoke"]
"""The command line of the shared smoke run (without --out)."""

SLOWEST_FIRST = ("test_reproduce.py", "test_optimum.py", "test_escapability.py", "test_distributed.py",
                 "test_sweep.py", "test_learners.py", "test_shield.py", "test_offpolicy.py", "test_es.py",
                 "test_robustness.py", "test_environment.py", "test_metrics.py", "test_objective.py", "test_gym.py",
                 "test_robust_es.py", "test_distill.py", "test_fuzz.py", "test_retreat.py", "test_hardening.py")
"""Test files by measured wall time, longest first (docs/testing.md), except that test_optimum.py comes
second: its optimiser has the smoke preset's shapes and, started beside the smoke run, compiles the
gradient before the smoke run's optimum stage needs it. scripts/test.sh hands whole files to two
pytest-xdist workers in collection order (`--dist loadfile --no-loadscope-reorder`): longest first, the
two workers finish close together."""


def pytest_collection_modifyitems(items):
    """The slowest files first, every file's tests in their own order (a stable sort)."""
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.fixture(scope="session")
def smoke(tmp_path_factory) -> tuple[Path, float]:
    """The session's one smoke run: its output folder (read it, do not change it: use smoke_copy)
    and its wall time in seconds."""
    from evade.cli import main

    out = tmp_path_factory.mktemp("fresh") / "results"
    t0 = time.perf_counter()
    assert main(SMOKE + ["--out", str(out)]) == 0
    return out, time.perf_counter() - t0


@pytest.fixture
def smoke_copy(smoke, tmp_path) -> Path:
    """A copy of the smoke run's folder (files and their modification times) for a test to change."""
    out = tmp_path / "results"
    shutil.copytree(smoke[0], out)
    return out
