"""What every benchmark records beside its numbers: the machine, the versions, the date."""

from __future__ import annotations

import datetime
import json
import os
import platform
import resource
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def machine_info() -> dict:
    import jax
    import numpy

    import evade
    from evade.experiments.report import cpu_model

    cpu = cpu_model()
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "evade": evade.__version__,
        "jax": jax.__version__,
        "numpy": numpy.__version__,
        "jax_backend": jax.default_backend(),
        "jax_devices": len(jax.devices()),
    }


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def report(name: str, result: dict) -> None:
    """Write benchmarks/results/<name>.json and print the same object as the last stdout line."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result, sort_keys=False)
    (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=1) + "\n")
    print(text)
    sys.stdout.flush()
