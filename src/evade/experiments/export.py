"""Deployment: a trained agent's actor alone, as ONNX or as a NumPy .npz, mapping the raw 8-number
observation of the environment (scenario page, "The learning interface": relative position / 2000 m,
relative velocity / 200 m/s, alpha / 16 deg, heel / 90 deg) to the deterministic action in [-1, 1]^2,
the change of (alpha, heel) as a fraction of the 0.01 deg per-step rate limit. (An agent trained with
an observation option, evade.environment.env.OBSERVATIONS, takes its longer observation.)

What the exported actor contains is exactly what `learner.act(params, obs_norm, obs)` computes:
- PPO: the running observation normalisation (obs - mean) / sqrt(var + 1e-8) when the run used it,
  the mean head of the GaussianActor (Dense-ReLU layers, then a Dense to 2), and the clip to [-1, 1]
  (a Beta policy, `--distribution beta`: its mean, the tanh of that head);
- SAC: the mean half of the actor's output, squashed by tanh;
- DDPG: the actor's output, squashed by tanh.
No critic, no log-std, no optimiser state. Everything is float32, as the networks are.

The ONNX graph is built with `onnx.helper` from MatMul, Add, Relu, Sub, Div and Clip or Tanh (opset
17), so no deep-learning framework is needed to write or run it. The .npz holds the same arrays
(W0, b0, W1, b1, ..., obs_mean, obs_std, output) and `npz_act` is its reference forward pass in NumPy.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from evade.files import atomic_write
from evade.environment.env import ACTION_SIZE

FORMATS = ("onnx", "npz")
ONNX_OPSET = 17
ONNX_IR_VERSION = 8
"""IR version 8 (ONNX 1.10+) with opset 17: readable by every onnxruntime since 1.13."""
NORM_EPS = 1e-8
"""The epsilon of evade.learners.ppo.normalize: (obs - mean) / sqrt(var + 1e-8)."""
NPZ_FORMAT_VERSION = 1


class ExportError(ValueError):
    """The agent cannot be exported (unknown learner or network layout, bad format or path)."""


@dataclass
class ActorArrays:
    """The actor as plain float32 arrays: x = (obs - obs_mean) / obs_std, then for each layer
    x = relu(x W + b) (no relu after the last), then the output squash ("clip" or "tanh")."""

    weights: list  # (in, out) float32 each
    biases: list  # (out,) float32 each
    obs_mean: np.ndarray  # (obs_size,) float32; zeros when the run did not normalise
    obs_std: np.ndarray  # (obs_size,) float32, sqrt(var + 1e-8); ones when the run did not normalise
    output: str  # "clip" or "tanh"
    meta: dict = field(default_factory=dict)

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(int(w.shape[1]) for w in self.weights[:-1])


def _dense_layers(actor_params) -> list[tuple[np.ndarray, np.ndarray]]:
    """The Dense layers of a flax actor's MLP, in order, as (kernel, bias)."""
    tree = actor_params.get("params", actor_params)
    mlp = tree.get("MLP_0")
    if mlp is None:
        raise ExportError(f"the actor has no MLP_0 (keys: {', '.join(tree)}); not a network of evade.learners")
    names = sorted((k for k in mlp if k.startswith("Dense_")), key=lambda k: int(k.split("_")[1]))
    if not names:
        raise ExportError("the actor's MLP has no Dense layers")
    return [(np.asarray(mlp[k]["kernel"], np.float32), np.asarray(mlp[k]["bias"], np.float32)) for k in names]


def actor_arrays(learner, params: dict, obs_norm=None, meta: dict | None = None) -> ActorArrays:
    """The deterministic actor of a PPO, SAC or DDPG learner as arrays (module docstring)."""
    from evade.learners.ddpg import DDPG
    from evade.learners.ppo import PPO
    from evade.learners.sac import SAC

    layers = _dense_layers(params["actor"])
    weights, biases = [w for w, _ in layers], [b for _, b in layers]
    obs_size = learner.env.obs_size  # the paper's 8, or more with an observation option
    mean = np.zeros(obs_size, np.float32)
    std = np.ones(obs_size, np.float32)
    if isinstance(learner, PPO):
        output = "tanh" if learner.beta else "clip"
        if learner.config.normalize_obs:
            if obs_norm is None:
                raise ExportError("this PPO run normalises observations but no obs_norm was given")
            mean = np.asarray(obs_norm.mean, np.float32)
            # As PPO computes it, in float32: sqrt(var + 1e-8).
            std = np.sqrt(np.asarray(obs_norm.var, np.float32) + np.float32(NORM_EPS))
    elif isinstance(learner, SAC):
        output = "tanh"
        # The actor's last layer gives (mean, log_std); act uses tanh(mean), the first half.
        weights[-1], biases[-1] = weights[-1][:, :ACTION_SIZE], biases[-1][:ACTION_SIZE]
    elif isinstance(learner, DDPG):
        output = "tanh"
    else:
        raise ExportError(f"cannot export a {type(learner).__name__}: PPO, SAC and DDPG actors only")
    if weights[0].shape[0] != obs_size or weights[-1].shape[1] != ACTION_SIZE:
        raise ExportError(f"the actor maps {weights[0].shape[0]} -> {weights[-1].shape[1]}, not "
                          f"{obs_size} -> {ACTION_SIZE}")
    return ActorArrays(weights, biases, mean, std, output, dict(meta or {}))


def agent_arrays(agent) -> ActorArrays:
    """`actor_arrays` of a loaded agent (`evade.learners.registry.load_agent`), with the run's
    description as metadata."""
    meta = {"source": str(agent.path), "algo": agent.algo, "update": agent.meta.get("update"),
            "observation": "8 float32: relative position (launch axes) / 2000 m, relative velocity / 200 m/s, "
                           "alpha / alpha_limit, heel / heel_limit",
            "action": "2 float32 in [-1, 1]: change of (alpha, heel) per 0.01 s step as a fraction of the "
                      f"{agent.scenario.config.efv.rate_limit_deg_per_step:g} deg rate limit"}
    return actor_arrays(agent.learner, agent.params, agent.obs_norm, meta)


def npz_act(actor: ActorArrays, obs) -> np.ndarray:
    """The reference forward pass in NumPy (float32): obs (..., 8) -> action (..., 2)."""
    x = (np.asarray(obs, np.float32) - actor.obs_mean) / actor.obs_std
    for i, (w, b) in enumerate(zip(actor.weights, actor.biases)):
        x = x @ w + b
        if i < len(actor.weights) - 1:
            x = np.maximum(x, np.float32(0.0))
    return np.clip(x, -1.0, 1.0) if actor.output == "clip" else np.tanh(x)


def onnx_model(actor: ActorArrays):
    """The actor as an onnx.ModelProto: input "obs" (batch, 8) float32, output "action" (batch, 2)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    inits = [numpy_helper.from_array(actor.obs_mean, "obs_mean"), numpy_helper.from_array(actor.obs_std, "obs_std")]
    nodes = [helper.make_node("Sub", ["obs", "obs_mean"], ["centred"]),
             helper.make_node("Div", ["centred", "obs_std"], ["x0"])]
    x = "x0"
    last = len(actor.weights) - 1
    for i, (w, b) in enumerate(zip(actor.weights, actor.biases)):
        inits += [numpy_helper.from_array(w, f"W{i}"), numpy_helper.from_array(b, f"b{i}")]
        nodes += [helper.make_node("MatMul", [x, f"W{i}"], [f"mm{i}"]),
                  helper.make_node("Add", [f"mm{i}", f"b{i}"], [f"pre{i}"])]
        x = f"pre{i}"
        if i < last:
            nodes.append(helper.make_node("Relu", [x], [f"h{i}"]))
            x = f"h{i}"
    if actor.output == "clip":
        inits += [numpy_helper.from_array(np.float32(-1.0).reshape(()), "lo"),
                  numpy_helper.from_array(np.float32(1.0).reshape(()), "hi")]
        nodes.append(helper.make_node("Clip", [x, "lo", "hi"], ["action"]))
    else:
        nodes.append(helper.make_node("Tanh", [x], ["action"]))
    graph = helper.make_graph(
        nodes, "evade_actor",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", len(actor.obs_mean)])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", ACTION_SIZE])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)],
                              producer_name="evade", doc_string=__doc__.split("\n\n")[0])
    model.ir_version = ONNX_IR_VERSION
    helper.set_model_props(model, {k: json.dumps(v) for k, v in
                                   {**actor.meta, "hidden": list(actor.hidden), "output": actor.output}.items()})
    onnx.checker.check_model(model)
    return model


def write(actor: ActorArrays, path: str | Path, fmt: str) -> Path:
    """Write the actor as ONNX or .npz (atomically)."""
    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt!r}; choose one of {', '.join(FORMATS)}")
    path = Path(path)
    if fmt == "onnx":
        return atomic_write(path, onnx_model(actor).SerializeToString())
    import io

    arrays = {f"W{i}": w for i, w in enumerate(actor.weights)}
    arrays.update({f"b{i}": b for i, b in enumerate(actor.biases)})
    arrays.update(obs_mean=actor.obs_mean, obs_std=actor.obs_std, output=np.asarray(actor.output),
                  layers=np.asarray(len(actor.weights)), format_version=np.asarray(NPZ_FORMAT_VERSION),
                  meta=np.asarray(json.dumps(actor.meta)))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic_write(path, buf.getvalue())


def read_npz(path: str | Path) -> ActorArrays:
    """An actor written by `write(..., "npz")` (no pickle: every array is numeric or a string)."""
    try:
        with np.load(Path(path), allow_pickle=False) as z:
            n = int(z["layers"])
            return ActorArrays([z[f"W{i}"] for i in range(n)], [z[f"b{i}"] for i in range(n)], z["obs_mean"],
                               z["obs_std"], str(z["output"]), json.loads(str(z["meta"])))
    except (OSError, KeyError, ValueError) as err:
        raise ExportError(f"{path}: not an evade actor .npz ({err})") from err


def export_agent(agent, path: str | Path, fmt: str) -> Path:
    """`evade export`: the loaded agent's actor to `path` in `fmt`."""
    return write(agent_arrays(agent), path, fmt)


def onnx_session(path: str | Path, threads: int = 1):
    """An onnxruntime CPU session of an exported actor, single-threaded by default (guidance runs one
    command at a time)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
