"""Latency of one guidance command on one CPU core: the exported actor (observation -> action, one
observation at a time, as a guidance loop calls it) for each Table 1 architecture, through
onnxruntime, through the NumPy .npz forward pass, and through JAX (the jitted actor of `PPO.act`). Median and
p99 in microseconds, wall clock per call, including the framework's call overhead.
Run: `.venv/bin/python benchmarks/bench_inference.py [--calls N]` (needs the `export` extra).

One core: the process pins itself to CPU 0 (sched_setaffinity) before any library starts its
threads, sets OMP/MKL/OpenBLAS threads to 1, gives XLA a single-threaded Eigen pool, and runs
onnxruntime with one intra-op and one inter-op thread. The actors have random weights (the latency
does not depend on their values) and a non-trivial observation normalisation, as a PPO run has.
"""

from __future__ import annotations

import os
import sys

CORE = 0
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {CORE})
for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[var] = "1"
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                           " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
                           " --xla_force_host_platform_device_count=1").strip()

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

import evade  # noqa: E402,F401
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _common import machine_info, report  # noqa: E402
from evade.environment.env import EscapeEnv  # noqa: E402
from evade.experiments import export  # noqa: E402
from evade.learners.networks import PAPER_ARCHITECTURES  # noqa: E402
from evade.learners.ppo import PPO, ObsNorm, PPOConfig, normalize  # noqa: E402


def latency_us(fn, obs: np.ndarray, calls: int, warmup: int = 200) -> dict:
    """Median and p99 of `calls` single calls, each on the next observation of a cycle."""
    for i in range(warmup):
        fn(obs[i % len(obs)])
    times = np.empty(calls)
    for i in range(calls):
        x = obs[i % len(obs)]
        t0 = time.perf_counter_ns()
        fn(x)
        times[i] = time.perf_counter_ns() - t0
    times /= 1e3
    return {"median_us": round(float(np.median(times)), 2), "p99_us": round(float(np.percentile(times, 99)), 2),
            "mean_us": round(float(times.mean()), 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--calls", type=int, default=20000, help="timed calls per architecture and runtime")
    args = parser.parse_args()
    import onnxruntime

    rng = np.random.default_rng(0)
    obs = rng.normal(size=(256, 1, 8)).astype(np.float32) * 0.5
    norm = ObsNorm(jnp.asarray(rng.normal(size=8) * 0.1, jnp.float32),
                   jnp.asarray(rng.uniform(0.5, 2.0, size=8), jnp.float32), jnp.float32(1e4))
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for arch in PAPER_ARCHITECTURES:
            ppo = PPO(PPOConfig(arch=arch), EscapeEnv())
            params = {"actor": ppo.actor.init(jax.random.PRNGKey(0), jnp.zeros((1, 8), jnp.float32))}
            actor = export.actor_arrays(ppo, params, norm)
            path = export.write(actor, Path(tmp) / "actor.onnx", "onnx")
            session = export.onnx_session(path, threads=1)
            # The actor alone, as PPO.act computes it (PPO.act also evaluates the critic: not deployed).
            act = jax.jit(lambda p, n, x, ppo=ppo: jnp.clip(ppo.actor.apply(p["actor"], normalize(n, x, True))[0],
                                                             -1.0, 1.0))
            name = "x".join(map(str, arch))
            rows[name] = {
                "parameters": int(sum(w.size + b.size for w, b in zip(actor.weights, actor.biases))),
                "onnxruntime": latency_us(lambda x: session.run(None, {"obs": x}), obs, args.calls),
                "numpy_npz": latency_us(lambda x: export.npz_act(actor, x), obs, args.calls),
                "jax_jit": latency_us(lambda x: act(params, norm, x).block_until_ready(), obs, args.calls),
            }
            print(name, rows[name], file=sys.stderr, flush=True)
    info = machine_info()
    info.update(onnxruntime=onnxruntime.__version__, affinity=sorted(os.sched_getaffinity(0)),
                load_average_1min=os.getloadavg()[0])
    report("bench_inference", {"benchmark": "bench_inference", "calls": args.calls, "batch": 1,
                               "machine": info, "latency_by_architecture": rows})


if __name__ == "__main__":
    main()
