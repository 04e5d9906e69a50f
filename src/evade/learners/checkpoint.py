"""Checkpoints in a safe format: msgpack (flax.serialization) of arrays plus JSON metadata, no
pickle, sealed by a SHA-256 of the payload that every load verifies, so a damaged file (flipped bytes
that still parse) is refused instead of flown. Writes go to a temporary file and are renamed into
place, so a crash never leaves a half-written checkpoint and never overwrites a good one with a bad
one. A training state's checkpoint keeps its predecessor (`keep_previous`): `load_latest` falls back
to it when the latest is missing or damaged.

A file is the msgpack map {"format": FORMAT, "sha256": hex digest of "payload", "payload": the
msgpack map {"meta": JSON text, "state": the state dict}}. Files of the first format (LEGACY_FORMAT:
{"format", "meta", "state"}, before checksums) still load, unverified."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import flax.serialization
import jax
import numpy as np

from evade.files import atomic_write

FORMAT = "evade-checkpoint-v2"
LEGACY_FORMAT = "evade-checkpoint-v1"
FILENAME = "checkpoint.msgpack"


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or does not match what it is loaded into."""


class DamagedCheckpoint(CheckpointError):
    """A checkpoint file whose bytes are damaged: truncated, unparsable, or failing its checksum."""


def previous(path: str | Path) -> Path:
    """Where `save(..., keep_previous=True)` keeps the checkpoint it replaced: checkpoint.prev.msgpack."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def exists(path: str | Path) -> bool:
    """A checkpoint at `path`, or its predecessor (a write interrupted between the two renames)."""
    return Path(path).is_file() or previous(path).is_file()


def save(path: str | Path, tree: Any, meta: dict, keep_previous: bool = False) -> Path:
    """Write `tree` and `meta` to `path`; with `keep_previous` the file it replaces becomes
    `previous(path)`."""
    path = Path(path)
    state = jax.tree_util.tree_map(np.asarray, flax.serialization.to_state_dict(jax.device_get(tree)))
    payload = flax.serialization.msgpack_serialize({"meta": json.dumps(meta), "state": state})
    blob = flax.serialization.msgpack_serialize(
        {"format": FORMAT, "sha256": hashlib.sha256(payload).hexdigest(), "payload": payload})
    atomic_write(path, blob, backup=previous(path) if keep_previous else None)
    return path


def _unpack(path: Path, data: bytes) -> dict:
    """The {"meta", "state"} map of a checkpoint file's bytes, its checksum verified."""
    try:
        raw = flax.serialization.msgpack_restore(data)
    except Exception as err:  # msgpack raises several types on garbage
        raise DamagedCheckpoint(f"{path} is not a readable evade checkpoint (corrupt or truncated): {err}") from err
    if not isinstance(raw, dict) or raw.get("format") not in (FORMAT, LEGACY_FORMAT):
        raise CheckpointError(f"{path} is not an evade checkpoint ({FORMAT} file)")
    if raw["format"] == LEGACY_FORMAT:
        return raw
    payload, digest = raw.get("payload"), raw.get("sha256")
    if not isinstance(payload, bytes) or not isinstance(digest, str):
        raise DamagedCheckpoint(f"{path}: an {FORMAT} file without its payload or checksum (damaged)")
    if hashlib.sha256(payload).hexdigest() != digest:
        hint = f"; its predecessor {previous(path)} is kept beside it" if previous(path).is_file() else ""
        raise DamagedCheckpoint(f"{path} is damaged: its SHA-256 does not match the one stored with it{hint}")
    try:
        inner = flax.serialization.msgpack_restore(payload)
    except Exception as err:
        raise DamagedCheckpoint(f"{path}: its payload is unreadable: {err}") from err
    if not isinstance(inner, dict):
        raise CheckpointError(f"{path}: its payload is not a checkpoint")
    return inner


def read_meta(path: str | Path) -> tuple[dict, dict]:
    """(meta, raw state dict) of a checkpoint file, verified, with clear errors."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    raw = _unpack(path, path.read_bytes())
    try:
        meta = json.loads(raw["meta"])
        state = raw["state"]
    except (KeyError, TypeError, ValueError, RecursionError) as err:  # ValueError: bad JSON, bad UTF-8, huge ints
        raise CheckpointError(f"{path}: its metadata is unreadable: "
                              f"{'nested too deeply' if isinstance(err, RecursionError) else err}") from None
    if not isinstance(meta, dict):
        raise CheckpointError(f"{path}: its metadata is not a mapping")
    return meta, state


def _shape_dtype(x) -> tuple[tuple[int, ...], np.dtype]:
    """The shape and dtype of an array, a number or an abstract array (jax.ShapeDtypeStruct)."""
    return np.shape(x), np.dtype(x.dtype) if hasattr(x, "dtype") else np.asarray(x).dtype


def restore(path: str | Path, template: Any) -> tuple[Any, dict]:
    """Load into the structure of `template` (a tree of the same shapes: arrays, or abstract arrays
    such as `jax.eval_shape` gives); raise CheckpointError on any mismatch of structure, shape or
    dtype."""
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
        if _shape_dtype(a) != _shape_dtype(b):
            raise CheckpointError(f"{path}: an array has shape {np.shape(a)} {_shape_dtype(a)[1]}, "
                                  f"expected {np.shape(b)} {_shape_dtype(b)[1]} (architecture or config differs)")
    return flax.serialization.from_state_dict(jax.device_get(template), state), meta


def load_latest(path: str | Path, template: Any) -> tuple[Any, dict, Path, str | None]:
    """`restore` of a training state's checkpoint, or of its predecessor when the latest is missing or
    damaged: (tree, meta, the file used, why the latest was passed over or None). A checkpoint that
    does not fit `template` is an error, never a reason to fall back."""
    path, prev = Path(path), previous(path)
    if path.is_file() or not prev.is_file():
        try:
            tree, meta = restore(path, template)
            return tree, meta, path, None
        except DamagedCheckpoint as err:
            if not prev.is_file():
                raise
            why = str(err)
    else:
        why = f"no checkpoint at {path} (a write was interrupted)"
    tree, meta = restore(prev, template)
    return tree, meta, prev, why


def resolve(path: str | Path) -> Path:
    """A run directory or a checkpoint file inside it -> the checkpoint file."""
    path = Path(path)
    if path.is_dir():
        path = path / FILENAME
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path} (give a run's --out directory or its {FILENAME})")
    return path
