"""`evade reproduce`: the paper's pipeline, stage by stage, under one output folder.

Stages so far: the scenario calibration (the Table 4 analogue) and the reference engagements (the
Fig. 4 analogue). The learning stages (PPO sweep, SAC/DDPG, ES refinement) and the report are later
issues; they are listed as not run, never faked.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Callable

import jax

import evade
from evade.engagement.scenario import Scenario
from evade.experiments import engagements, tables

NOT_YET_BUILT = ("ppo_sweep", "sac_ddpg", "es_refinement", "report")


def reproduce(out_dir: Path, scenario: Scenario, log: Callable[[str], None] = print) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stages = {}
    log("[1/2] calibration and reference engagements: start")
    t0 = time.perf_counter()
    outcomes = engagements.run_engagement_stage(scenario, out_dir)
    stages["engagements"] = {"status": "done", "wall_s": round(time.perf_counter() - t0, 2)}
    for name, o in outcomes.items():
        log(f"      {name}: evasion {o['evasion_distance_m']:.3f} m, residual {o['residual_velocity_mps']:.3f} m/s, "
            f"escaped {o['escaped']}")
    log(f"[1/2] done in {stages['engagements']['wall_s']:.1f} s")
    for name in NOT_YET_BUILT:
        stages[name] = {"status": "not run: not built yet"}
    summary = {
        "evade": evade.__version__,
        "jax": jax.__version__,
        "python": platform.python_version(),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "scenario": scenario.config.to_dict(),
        "stages": stages,
        "outcomes": outcomes,
    }
    tables.atomic_write(out_dir / "summary.json", json.dumps(summary, indent=1) + "\n")
    log(f"[2/2] wrote {out_dir / 'summary.json'}; stages not built yet: {', '.join(NOT_YET_BUILT)}")
    return summary
