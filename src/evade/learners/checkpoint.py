"""Checkpoints in a safe format: msgpack (flax.serialization) of arrays plus JSON metadata, no
pickle. Writes go to a temporary file and are renamed into place, so a crash never leaves a
half-written checkpoint and never overwrites a good one with a bad one."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import numpy as np

from evade.files import atomic_write

FORMAT = "evade-checkpoint-v1"
FILENAME = "checkpoint.msgpack"


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or does not match what it is loaded into."""


def save(path: str | Path, tree: Any, meta: dict) -> Path:
    path = Path(path)
    state = jax.tree_util.tree_map(np.asarray, flax.serialization.to_state_dict(jax.device_get(tree)))
    blob = flax.serialization.msgpack_serialize({"format": FORMAT, "meta": json.dumps(meta), "state": state})
    atomic_write(path, blob)
    return path


def read_meta(path: str | Path) -> tuple[dict, dict]:
    """(meta, raw state dict) of a checkpoint file, with clear errors."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        raw = flax.serialization.msgpack_restore(path.read_bytes())
    except Exception as err:  # msgpack raises several types on garbage
        raise CheckpointError(f"{path} is not a readable evade checkpoint (corrupt or truncated): {err}") from err
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an {FORMAT} file")
    try:
        meta = json.loads(raw["meta"])
    except (KeyError, TypeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{path}: its metadata is unreadable: {err}") from err
    return meta, raw["state"]


def restore(path: str | Path, template: Any) -> tuple[Any, dict]:
    """Load into the structure of `template` (a tree of the same shapes); raise CheckpointError on any
    mismatch of structure, shape or dtype."""
    meta, state = read_meta(path)
    target = flax.serialization.to_state_dict(jax.device_get(template))
    t_leaves, t_def = jax.tree_util.tree_flatten(target)
    try:
        s_leaves, s_def = jax.tree_util.tree_flatten(state)
    except Exception as err:
        raise CheckpointError(f"{path}: unreadable state: {err}") from err
    if s_def != t_def:
        raise CheckpointError(f"{path} holds a different structure than this run expects "
                              f"(another algorithm, architecture or config)")
    for a, b in zip(s_leaves, t_leaves):
        if np.shape(a) != np.shape(b) or np.asarray(a).dtype != np.asarray(b).dtype:
            raise CheckpointError(f"{path}: an array has shape {np.shape(a)} {np.asarray(a).dtype}, "
                                  f"expected {np.shape(b)} {np.asarray(b).dtype} (architecture or config differs)")
    return flax.serialization.from_state_dict(jax.device_get(template), state), meta


def resolve(path: str | Path) -> Path:
    """A run directory or a checkpoint file inside it -> the checkpoint file."""
    path = Path(path)
    if path.is_dir():
        path = path / FILENAME
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path} (give a run's --out directory or its {FILENAME})")
    return path
