"""Where a study's units of work run: one after another on this machine (`local`, the default), or as
Ray tasks on a cluster (`ray`; docs/distributed.md). We schedule nothing ourselves: Ray places each
task by the resources it declares and retries it when its worker or node dies.

A unit of work is one that exists already: a sweep group (evade.experiments.sweep), a block of
engagements (evade.experiments.robustness). It is a module-level function and its keyword
arguments; what it returns comes back to the caller, in the order of the units, on either backend.
On Ray the function and each distinct argument are pickled once (`pickle`, so a unit's function must
be importable by name on every node) and unpickled in the task after `import evade`, so that JAX's
64-bit mode is on before any array is rebuilt; results travel through Ray's object store.

Ray is an optional extra (`evade[distributed]`), imported only when a Ray backend runs.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import pickle
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

BACKENDS = ("local", "ray")
"""The values of --backend."""

INSTALL_HINT = "pip install 'evade[distributed]' (in a checkout: EXTRAS=distributed bash scripts/setup.sh)"

CONNECT_TIMEOUT_S = 10.0
"""How long a cluster's address may take to accept a connection before --backend ray gives up."""
DEFAULT_RETRIES = 3
"""Ray's retries of a unit whose worker process or node died (Ray's own default for tasks)."""


class BackendError(ValueError):
    """A backend that cannot run as asked: Ray missing, a cluster that cannot be reached, or
    --ray-address without --backend ray."""


class UnitError(RuntimeError):
    """Units of work that failed: their exception, or a worker that died more often than the unit's
    retries. The others ran to their end first."""

    def __init__(self, failures: list[tuple[str, str]]):
        self.failures = failures
        super().__init__("; ".join(f"{name} failed: {why}" for name, why in failures))


@dataclass(frozen=True, eq=False)
class Unit:
    """One unit of work: `fn(**kwargs)`, with what it needs of a node."""

    name: str
    """Named in logs and errors, e.g. 'group 64x64'."""
    fn: Callable[..., Any]
    """A module-level function (pickled by name for Ray)."""
    kwargs: dict = field(default_factory=dict)
    """Its arguments: picklable; the same object in several units is sent once."""
    num_cpus: float = 1.0
    """CPUs Ray reserves for it (its share of a node's `--num-cpus`)."""
    gpu: bool = False
    """It takes one GPU when the cluster has GPUs (num_gpus=1), so a multi-GPU node runs one per GPU."""
    retries: int = DEFAULT_RETRIES
    """Ray's max_retries: reruns after its worker or node died (not after an exception it raised)."""
    fresh_process: bool = False
    """Run in a worker process of its own that exits after it (Ray's max_calls=1): its memory is
    given back, nothing compiled for an earlier unit is in it."""
    local: Callable[[], Any] | None = None
    """What the local backend runs instead of fn(**kwargs) (None: fn(**kwargs) in this process)."""


Log = Callable[[str], None]


@dataclass(frozen=True)
class LocalBackend:
    """The units one after another, in this process (or as each unit's `local` says)."""

    name: str = "local"

    def run(self, units: Sequence[Unit], log: Log | None = None, on_start: Callable[[Unit], None] | None = None,
            on_done: Callable[[Unit, Any], None] | None = None) -> list:
        """Each unit's result, in order; a unit's exception propagates as it is."""
        results = []
        for unit in units:
            if on_start:
                on_start(unit)
            result = unit.local() if unit.local is not None else unit.fn(**unit.kwargs)
            if on_done:
                on_done(unit, result)
            results.append(result)
        return results


def require_ray() -> None:
    """A BackendError that says how to install Ray, if it is not installed."""
    if importlib.util.find_spec("ray") is None:
        raise BackendError(f"--backend ray: Ray is not installed; install it with {INSTALL_HINT}")


def import_ray():
    """The `ray` module, or a BackendError that says how to install it."""
    require_ray()
    import ray

    return ray


def _run_unit(fn_blob: bytes, names: tuple[str, ...], *blobs: bytes):
    """A unit in a Ray worker: evade first (x64, devices), then the function and its arguments."""
    import evade  # noqa: F401

    fn = pickle.loads(fn_blob)
    return fn(**{name: pickle.loads(blob) for name, blob in zip(names, blobs)})


def check_address(address: str) -> None:
    """A BackendError if a cluster's HOST:PORT does not accept a connection (ray.init would retry it for
    ever); 'local', 'auto' and ray:// addresses are left to Ray."""
    host, _, port = address.rpartition(":")
    if host and port.isdigit() and "://" not in address:
        try:
            socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
        except OSError as err:
            raise BackendError(f"--backend ray: no Ray cluster answers at {address} ({err}); start one "
                               f"(ray start --head, docs/distributed.md) or correct --ray-address") from err


@dataclass(frozen=True)
class RayBackend:
    """The units as Ray tasks, all submitted at once; Ray places them by their resources and retries
    the ones whose worker or node died.

    The cluster: `address` (a running cluster's, e.g. 10.0.0.1:6379, or 'auto'), else $RAY_ADDRESS,
    else a new Ray instance on this machine that lives as long as the run. A cluster must run the
    same Python, Ray and evade on every node (docs/distributed.md)."""

    address: str | None = None
    name: str = "ray"

    def resolved_address(self) -> str:
        return self.address or os.environ.get("RAY_ADDRESS") or "local"

    def _connect(self, ray, log: Log | None) -> None:
        address = self.resolved_address()
        check_address(address)
        kwargs = {"include_dashboard": False} if address == "local" else {}
        try:
            with warnings.catch_warnings():  # a new instance forks its processes, which exec at once
                warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called")
                ray.init(address=address, logging_level=logging.WARNING, log_to_driver=True, **kwargs)
        except Exception as err:  # an AuthenticationError, a version mismatch...
            where = "a new local Ray instance" if address == "local" else f"the Ray cluster at {address}"
            raise BackendError(f"--backend ray: cannot start or join {where}: {err}") from err
        if log:
            nodes = [n for n in ray.nodes() if n.get("Alive")]
            res = ray.cluster_resources()
            where = "a new local instance" if address == "local" else address
            log(f"ray: {where}: {len(nodes)} node(s), {res.get('CPU', 0):g} CPUs, {res.get('GPU', 0):g} GPUs")

    def run(self, units: Sequence[Unit], log: Log | None = None, on_start: Callable[[Unit], None] | None = None,
            on_done: Callable[[Unit, Any], None] | None = None) -> list:
        """Each unit's result, in order, once all have ended; UnitError names those that failed."""
        if not units:
            return []
        ray = import_ray()
        connected_here = not ray.is_initialized()
        if connected_here:
            self._connect(ray, log)
        pending: dict = {}
        try:
            nodes = [n["Resources"] for n in ray.nodes() if n.get("Alive")]
            has_gpus = any(r.get("GPU", 0) >= 1 for r in nodes)
            most_cpus = max((r.get("CPU", 0) for r in nodes), default=0)
            wanted = max(unit.num_cpus for unit in units)
            if log and wanted > most_cpus:  # an autoscaler may yet add such a node: wait, do not fail
                log(f"ray: no node has {wanted:g} CPUs yet (the largest has {most_cpus:g}); the tasks wait for "
                    f"one (ray start --num-cpus, or the autoscaler)")
            # max_calls is not an option of .options(): one remote function per kind of worker process
            tasks = {False: ray.remote(_run_unit), True: ray.remote(max_calls=1)(_run_unit)}
            sent: dict[int, object] = {}  # id(argument) -> its ObjectRef: one copy of a shared argument
            keep = []  # the arguments sent, so that no id is reused while we look them up

            def ref(value):
                if id(value) not in sent:
                    sent[id(value)] = ray.put(pickle.dumps(value))
                    keep.append(value)
                return sent[id(value)]

            for i, unit in enumerate(units):
                options = {"num_cpus": unit.num_cpus, "num_gpus": 1 if unit.gpu and has_gpus else 0,
                           "max_retries": unit.retries, "name": unit.name}
                names = tuple(unit.kwargs)
                obj = tasks[unit.fresh_process].options(**options).remote(pickle.dumps(unit.fn), names,
                                                                          *[ref(unit.kwargs[n]) for n in names])
                pending[obj] = i
                if on_start:
                    on_start(unit)
            results: list = [None] * len(units)
            failures = []
            while pending:
                (obj,), _ = ray.wait(list(pending), num_returns=1)
                i = pending.pop(obj)
                try:
                    results[i] = ray.get(obj)
                except ray.exceptions.RayTaskError as err:  # the unit raised: its own exception's message
                    cause = err.cause if getattr(err, "cause", None) is not None else err
                    failures.append((units[i].name, f"{type(cause).__name__}: {cause}"))
                    continue
                except ray.exceptions.RayError as err:  # its worker or node died once more than its retries
                    failures.append((units[i].name, f"{type(err).__name__}: {err}"))
                    continue
                if on_done:
                    on_done(units[i], results[i])
            if failures:
                raise UnitError(failures)
            return results
        finally:
            for obj in pending:  # Ctrl-C or an error here: stop what still runs (its checkpoints stay)
                try:
                    ray.cancel(obj, force=True)
                except Exception:  # the cluster is gone too: nothing left to stop
                    pass
            if connected_here:
                ray.shutdown()


Backend = LocalBackend | RayBackend


def make_backend(name: str = "local", address: str | None = None) -> Backend:
    """The backend of --backend NAME [--ray-address ADDR]; a BackendError for a bad combination, a
    missing Ray or a cluster address nothing answers at (before any work)."""
    if name == "local":
        if address:
            raise BackendError(f"--ray-address {address}: needs --backend ray")
        return LocalBackend()
    if name == "ray":
        require_ray()
        backend = RayBackend(address)
        check_address(backend.resolved_address())
        return backend
    raise BackendError(f"--backend {name!r}: choose one of {', '.join(BACKENDS)}")


def backend_or_local(backend: Backend | None) -> Backend:
    return LocalBackend() if backend is None else backend


def run_resumable(backend: Backend, units: Sequence[Unit], error: type[Exception], **callbacks) -> None:
    """backend.run(units, **callbacks), its failures raised as `error`: a failed unit's with the advice
    that a rerun of the same command resumes (its checkpoints are kept), a backend's as it is."""
    try:
        backend.run(units, **callbacks)
    except UnitError as err:
        raise error(f"{err}; rerun the same command to resume") from err
    except BackendError as err:
        raise error(str(err)) from err


def where() -> dict:
    """This process's host, pid and (in a Ray task) Ray node id: where an attempt of a unit ran."""
    out = {"host": socket.gethostname(), "pid": os.getpid()}
    if "ray" in sys.modules:
        import ray

        if ray.is_initialized():
            out["node_id"] = ray.get_runtime_context().get_node_id()
    return out


# --------------------------------------------------------------------------------------------------
# A cluster of several Ray nodes on this machine: for the tests, the benchmark, and a first try.


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


STOP_WITH_PARENT = ("import ctypes, os, signal, sys\n"
                    "try:\n"
                    "    ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG (Linux)\n"
                    "except (OSError, AttributeError):\n"
                    "    pass\n"
                    "os.execv(sys.argv[1], sys.argv[1:])\n")
"""Run argv[1:] so that it gets SIGTERM when the thread that started it ends: a killed driver leaves
no node behind. A fresh interpreter does it before exec (a preexec_fn in a threaded process could
deadlock)."""


def _stat(pid: int) -> tuple[int, int] | None:
    """(parent pid, start time in clock ticks) of a process, None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return int(fields[1]), int(fields[19])
    except (OSError, IndexError, ValueError):
        return None


def _descendants(pid: int) -> list[tuple[int, int]]:
    """(pid, start time) of pid and of every process below it (from /proc), parents first; the start
    time tells a process from a later one that got its pid."""
    children: dict[int, list[tuple[int, int]]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (st := _stat(int(entry))) is not None:
            children.setdefault(st[0], []).append((int(entry), st[1]))
    me = _stat(pid)
    if me is None:
        return []
    out, todo = [], [(pid, me[1])]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children.get(p[0], [])
    return out


def _kill(processes: list[tuple[int, int]]) -> None:
    """SIGKILL each (pid, start time) that is still that process."""
    for pid, start in processes:
        st = _stat(pid)
        if st is not None and st[1] == start:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


FAST_FAILURE_DETECTION = {"RAY_health_check_initial_delay_ms": "500", "RAY_health_check_period_ms": "500",
                          "RAY_health_check_timeout_ms": "1000", "RAY_health_check_failure_threshold": "2"}
"""The head's health checks of the other nodes, tightened from Ray's defaults (a check every 3 s, dead
after 5 missed: about 30 s here) to a dead node noticed within about 2 s: a local cluster's nodes
share one machine, where a missed check is a dead node, not a slow network."""


class LocalCluster:
    """`nodes` Ray nodes on this machine, each a `ray start --block` with `cpus` CPUs: the head and
    workers joined by `ray start --address`, in a private temporary folder, on free ports, with a
    token of their own (Ray's default token authentication needs one: RAY_AUTH_TOKEN_PATH), and node
    i holding a custom resource `node<i>` (1) so that a task can be placed on it. Each node's
    processes descend from its `ray start`, so `kill_node` and `stop` end exactly those.

    Use it as a context manager, made in the thread that outlives it: a node ends when that thread
    does (so that a killed driver leaves no node behind). A driver joins with `env` in its
    environment and `address`."""

    def __init__(self, nodes: int = 2, cpus: int = 1, object_store_mib: int = 100, start_timeout_s: float = 60.0):
        """Start every node's `ray start` (the others wait for the head); `ready()` (or entering the
        context) waits for them, so that what the caller does meanwhile overlaps their start."""
        require_ray()
        exe = Path(sys.executable).with_name("ray")
        self.ray_cli = str(exe) if exe.exists() else shutil.which("ray") or "ray"
        self.root = Path(tempfile.mkdtemp(prefix="evade-ray-"))  # short: Ray's socket paths have a limit
        token = self.root / "token"
        token.write_text(secrets.token_hex(32))
        token.chmod(0o600)
        self.env = {"RAY_AUTH_TOKEN_PATH": str(token), **FAST_FAILURE_DETECTION}
        self.port = _free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.nodes, self.timeout_s = nodes, start_timeout_s
        self.procs: list[subprocess.Popen] = []
        self._common = ["--num-cpus", str(cpus), "--object-store-memory", str(object_store_mib * 2**20),
                        "--disable-usage-stats", "--node-ip-address", "127.0.0.1", "--block"]
        self._ready = False
        self._launch(["--head", "--port", str(self.port), "--include-dashboard=false",
                      "--dashboard-port", str(_free_port()), "--ray-client-server-port", str(_free_port())])
        for _ in range(1, nodes):
            self._launch(["--address", self.address])

    def _launch(self, args: list[str]) -> None:
        i = len(self.procs)
        with open(self.root / f"node{i}.log", "wb") as log:
            argv = [self.ray_cli, "start", "--temp-dir", str(self.root / f"node{i}"), "--resources", f'{{"node{i}": 1}}']
            self.procs.append(subprocess.Popen([sys.executable, "-c", STOP_WITH_PARENT] + argv + args + self._common,
                                               stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **self.env},
                                               start_new_session=True))

    def _started(self, i: int, deadline: float) -> None:
        path = self.root / f"node{i}.log"
        while "Ray runtime started" not in path.read_text(errors="replace"):
            if self.procs[i].poll() is not None or time.time() > deadline:
                raise RuntimeError(f"ray start (node {i}) failed: {path.read_text(errors='replace')[-2000:]}")
            time.sleep(0.2)

    def ready(self) -> "LocalCluster":
        """Every node up and joined (`ray start --address` reports once its node has joined); on a
        failure the cluster is stopped."""
        if self._ready:
            return self
        deadline = time.time() + self.timeout_s
        try:
            for i in range(self.nodes):
                self._started(i, deadline)
        except BaseException:
            self.stop()
            raise
        self._ready = True
        return self

    def node_processes(self, i: int) -> list[tuple[int, int]]:
        """Node i's processes, (pid, start time): its `ray start`, the raylet, agents and task workers."""
        return _descendants(self.procs[i].pid) if self.procs[i].poll() is None else []

    def kill_node(self, i: int) -> list[int]:
        """kill -9 every process of node i at once (a node lost, not stopped); the pids killed."""
        processes = self.node_processes(i)
        _kill(processes)
        self.procs[i].wait()
        return [pid for pid, _ in processes]

    def stop(self) -> None:
        """Every node's processes ended (SIGTERM, then SIGKILL for any left), the last node first, and
        the temporary folder removed."""
        for i in reversed(range(len(self.procs))):
            processes = self.node_processes(i)
            if not processes:
                continue
            self.procs[i].terminate()  # `ray start --block` stops its node's processes on SIGTERM
            try:
                self.procs[i].wait(timeout=15)
            except subprocess.TimeoutExpired:
                pass
            _kill(processes)  # what did not stop (a task worker, a stuck agent)
            self.procs[i].wait()
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> "LocalCluster":
        return self.ready()

    def __exit__(self, *exc) -> None:
        self.stop()
