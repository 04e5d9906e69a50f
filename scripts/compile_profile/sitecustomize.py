"""Logs every XLA compile of every Python process that imports JAX (docs/testing.md, "Which programs
each test compiles"). Put this folder on PYTHONPATH and set EVADE_PROFILE_LOG to a file:

    PYTHONPATH=scripts/compile_profile EVADE_PROFILE_LOG=/tmp/compiles.jsonl bash scripts/test.sh
    .venv/bin/python scripts/compile_profile/summarize.py /tmp/compiles.jsonl

Each line of the log is one compile that missed the persistent cache ("miss", with its seconds) or
one cache hit ("hit"): the program's name, the end of its cache key, the process and the test that
was running (PYTEST_CURRENT_TEST, which subprocesses inherit). JAX's compiler module is patched when
it is first imported, so a process that never imports JAX (a stand-in worker) is not slowed."""

import importlib.abc
import importlib.util
import json
import os
import sys
import time

_LOG = os.environ.get("EVADE_PROFILE_LOG")


def _record(kind: str, name: str, key: str, seconds: float) -> None:
    with open(_LOG, "a") as f:
        f.write(json.dumps({"kind": kind, "name": name, "key": key[-16:], "dur": seconds, "pid": os.getpid(),
                            "test": os.environ.get("PYTEST_CURRENT_TEST", "")}) + "\n")


def _patch(compiler) -> None:
    compile_and_write, log_hit = compiler._compile_and_write_cache, compiler.log_persistent_cache_hit

    def miss(backend, computation, devices, options, callbacks, module_name, cache_key):
        t0 = time.monotonic()
        try:
            return compile_and_write(backend, computation, devices, options, callbacks, module_name, cache_key)
        finally:
            _record("miss", module_name, cache_key, time.monotonic() - t0)

    def hit(module_name, cache_key):
        _record("hit", module_name, cache_key, 0.0)
        return log_hit(module_name, cache_key)

    compiler._compile_and_write_cache, compiler.log_persistent_cache_hit = miss, hit


class _WhenCompilerLoads(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != "jax._src.compiler":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        run = spec.loader.exec_module

        def exec_module(module):
            run(module)
            _patch(module)

        spec.loader.exec_module = exec_module
        return spec


if _LOG:
    sys.meta_path.insert(0, _WhenCompilerLoads())
