"""evade: learned evasion guidance for an escape flight vehicle (Hu et al., IEEE Access 2024).

The physics runs in float64: positions in the geocentric frame are of order 6.4e6 m, where float32's
spacing is 0.5 m, far coarser than the millimetre the miss distance must keep. Importing evade turns
on JAX's 64-bit mode for that reason; learners choose their own (float32) dtypes explicitly.
"""

import os
import sys

if "jax" not in sys.modules and "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    # One XLA host device per core, so that batched engagements can be spread over all of them
    # (evade.engagement.simulate.shard_batch). Single computations still run on device 0.
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={os.cpu_count() or 1}"
    ).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"

import gymnasium  # noqa: E402

if "evade/Escape-v0" not in gymnasium.registry:
    gymnasium.register("evade/Escape-v0", entry_point="evade.environment.gym:EscapeGymEnv")


def cache_min_compile_s(text: str) -> float:
    """The EVADE_JAX_CACHE_MIN_COMPILE_S value: seconds, finite and >= 0, or a ValueError naming it."""
    try:
        seconds = float(text)
    except ValueError:
        seconds = float("nan")
    if not 0.0 <= seconds < float("inf"):
        raise ValueError(f"EVADE_JAX_CACHE_MIN_COMPILE_S={text!r}: expected a finite number of seconds >= 0")
    return seconds


_cache_dir = os.environ.get("EVADE_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "evade", "jax"))
if _cache_dir.lower() not in ("", "off", "0", "none"):
    # Compiled engagements are kept between processes: a second `evade simulate` skips the compile.
    # EVADE_JAX_CACHE=off disables it; any path moves it.
    # Only compiles of at least EVADE_JAX_CACHE_MIN_COMPILE_S seconds (default 0.5) are kept; the test
    # script keeps every one (0), so that the suite's many processes compile each small program once.
    jax.config.update("jax_compilation_cache_dir", _cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      cache_min_compile_s(os.environ.get("EVADE_JAX_CACHE_MIN_COMPILE_S", "0.5")))
