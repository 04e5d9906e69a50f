"""Scalar metrics of a run on disk: TensorBoard event files and the same scalars in a CSV, the
files CleanRL and SB3 users open first.

A run directory gets
- `tensorboard/`: event files written with tensorboardX (`tensorboard --logdir RUN`, or the folder
  above several runs, to compare them);
- `metrics.csv`: one row per logged step, columns `step` and then the tags, the TensorBoard tags
  spelled the same (`train/policy_loss`, `episode/evasion_distance_m`, `eval/residual_velocity_mps`,
  `es/best_fitness`).

The step is the x axis of every plot: environment steps for training (CleanRL's `global_step`; an
update's row is at the environment steps done after it, as in episodes.csv), generations for the ES.

The CSV's columns. The tags a run logs are not all known when it starts (evaluations come every few
updates, episode outcomes only once an episode ends), so the columns are the tags in the order they
were first logged: a step that logs a tag not yet in the file rewrites the file (atomically) with the
new column appended, empty in the rows before. Between rewrites a row is appended. A cell is empty
where its tag was not logged at that step, and a logged non-finite value is written `nan`, `inf` or
`-inf` (Python's float spelling, which `float()`, numpy and pandas read back); TensorBoard receives
the same values (it draws no point for NaN).

Resume. A run resumed from a checkpoint at step S recomputes what came after S, so `MetricsLog(run,
start_step=S)` drops the CSV rows past S and opens a new event file that tells TensorBoard to discard
the older files' events past S (tensorboardX's `purge_step` = S + 1: TensorBoard, at that file's
SessionLog START, drops the events read so far whose step is >= S + 1). `read_scalars` reads the
event files back with that rule, without TensorBoard installed.

`chunk_scalars` turns one `train_chunk`'s metrics into rows; `EpisodeReturns` sums the per-step
rewards of the chunks into episode returns.
"""

from __future__ import annotations

import csv
import io
import re
import struct
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from evade.files import atomic_write

CSV_FILENAME = "metrics.csv"
TENSORBOARD_DIR = "tensorboard"
STEP = "step"
"""The CSV's first column."""

TAG = re.compile(r"^[A-Za-z0-9_.\-/]+$")
"""Tags are these characters only: TensorBoard keeps them as they are (it replaces any other by "_"),
so a CSV column and its TensorBoard tag are spelled the same, and none needs quoting in the CSV."""

EPISODE_TAGS = {
    "evasion_distance_m": "episode/evasion_distance_m",
    "residual_velocity_mps": "episode/residual_velocity_mps",
    "escaped": "episode/escaped",
    "episode_return": "episode/return",
}
"""Per-step metrics of `train_chunk` (where `done`) -> the tag of their mean over an update's finished
episodes (for `escaped`, the share that escaped)."""


def _cell(value: bool | int | float) -> str:
    if isinstance(value, (bool, int)):
        return str(int(value))
    return repr(value)  # the shortest exact form; 'nan', 'inf', '-inf' for the non-finite


def _summary_writer_class():
    """tensorboardX's SummaryWriter, imported without torch. tensorboardX imports torch whenever it is
    installed (to accept torch tensors, which we never pass), and that import costs seconds in every
    process that logs (the sweep's group workers, each Ray task); torch is hidden while tensorboardX
    loads (a None in sys.modules makes `import torch` raise ImportError, which tensorboardX catches),
    and importable again at once for whatever else wants it (Stable-Baselines3)."""
    hide = "torch" not in sys.modules
    if hide:
        sys.modules["torch"] = None
    try:
        from tensorboardX import SummaryWriter
    finally:
        if hide and sys.modules.get("torch", 0) is None:
            del sys.modules["torch"]
    return SummaryWriter


class MetricsLog:
    """Writes scalars of a run to `run_dir/tensorboard` (TensorBoard event files, with tensorboardX)
    and `run_dir/metrics.csv`; see the module docstring for the CSV's columns, non-finite values and
    resume. `start_step`: the step of the checkpoint the run resumes from (0 for a fresh run); rows
    and events past it are dropped. `columns`: tags to put first in a new CSV, in this order.

    `log(step, scalars)` writes one step (the CSV row at once; TensorBoard's events are queued);
    `flush()` writes the queued events, which a run should do before it writes the checkpoint a
    resume would start from (so that the steps up to it are all on disk); `close()` (or the end of
    a `with` block) flushes and closes."""

    def __init__(self, run_dir: str | Path, start_step: int = 0, columns: tuple[str, ...] = ()):
        SummaryWriter = _summary_writer_class()
        self.run_dir = Path(run_dir)
        self.csv_path = self.run_dir / CSV_FILENAME
        self.tensorboard_dir = self.run_dir / TENSORBOARD_DIR
        self.start_step = int(start_step)
        self.tensorboard_dir.mkdir(parents=True, exist_ok=True)
        self.columns: list[str] = []
        self._truncate_csv()
        for tag in columns:
            self._check_tag(tag)
        new = [t for t in columns if t not in self.columns]
        if new:
            self._add_columns(new)
        earlier = sorted(p for p in self.tensorboard_dir.iterdir() if "tfevents" in p.name)
        # tensorboardX names a file by the second it was opened and the host, and truncates a file of
        # the same name: the count of earlier files keeps names unique and in the order written.
        self._writer = SummaryWriter(logdir=str(self.tensorboard_dir),
                                     purge_step=self.start_step + 1 if earlier else None,
                                     filename_suffix=f".{len(earlier):06d}")

    # --- the CSV --------------------------------------------------------------------------------

    def _truncate_csv(self) -> None:
        """Keep the rows of steps <= start_step (and the columns) of an existing metrics.csv. A row
        whose step does not parse (a line cut by a kill) is dropped."""
        if not self.csv_path.exists():
            return
        with open(self.csv_path, newline="") as f:
            lines = list(csv.reader(f))
        if not lines or not lines[0] or lines[0][0] != STEP:
            raise ValueError(f"{self.csv_path} is not a metrics file (its first column is not {STEP!r})")
        self.columns = lines[0][1:]
        kept = []
        for row in lines[1:]:
            try:
                step = int(row[0])
            except (ValueError, IndexError):
                continue
            if step <= self.start_step:
                kept.append((row + [""] * len(self.columns))[: 1 + len(self.columns)])
        self._rewrite(kept)

    def _rewrite(self, rows: list[list[str]]) -> None:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow([STEP] + self.columns)
        w.writerows(rows)
        atomic_write(self.csv_path, buf.getvalue())

    def _add_columns(self, tags: list[str]) -> None:
        rows = []
        if self.csv_path.exists():
            with open(self.csv_path, newline="") as f:
                rows = list(csv.reader(f))[1:]
        self.columns += tags
        self._rewrite([(r + [""] * len(self.columns))[: 1 + len(self.columns)] for r in rows])

    @staticmethod
    def _check_tag(tag) -> None:
        if not isinstance(tag, str) or not TAG.match(tag) or tag == STEP:
            raise ValueError(f"metric tag {tag!r}: use letters, digits and _ . - / (and not {STEP!r})")

    # --- logging --------------------------------------------------------------------------------

    def log(self, step: int, scalars: Mapping[str, float]) -> None:
        """One row at `step`: every tag of `scalars` whose value is not None (a number, a numpy
        scalar or a 0-d array; bools as 0/1)."""
        step = int(step)
        values = {}
        for tag, value in scalars.items():
            self._check_tag(tag)
            if value is None:
                continue
            if not isinstance(value, (bool, int, float)):  # numpy or jax scalars, 0-d arrays
                try:
                    value = np.asarray(value).item()
                except ValueError:
                    pass  # not one number: refused below
            if not isinstance(value, (bool, int, float)):
                raise TypeError(f"metric {tag!r} = {value!r} is not a number")
            values[tag] = value
        new = [t for t in values if t not in self.columns]
        if new:
            self._add_columns(new)
        if not self.csv_path.exists():
            self._rewrite([])
        row = [str(step)] + [_cell(values[t]) if t in values else "" for t in self.columns]
        with open(self.csv_path, "a", newline="") as f:
            csv.writer(f, lineterminator="\n").writerow(row)
        if values:
            from tensorboardX.proto.summary_pb2 import Summary

            # One event per step with every value (TensorBoard reads it as add_scalar's one per tag),
            # written as add_scalar writes it, without its warning on every non-finite value.
            summary = Summary(value=[Summary.Value(tag=t, simple_value=float(v)) for t, v in values.items()])
            self._writer._get_file_writer().add_summary(summary, step)

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------------------------------
# Reading back.


def read_csv(run_dir: str | Path) -> tuple[list[str], list[dict[str, float]]]:
    """metrics.csv as (columns without `step`, rows): each row {"step": int, tag: float} with the
    tags logged at that step (empty cells left out; non-finite values as floats)."""
    with open(Path(run_dir) / CSV_FILENAME, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = []
        for r in reader:
            row = {STEP: int(r[0])}
            row.update({t: float(v) for t, v in zip(header[1:], r[1:]) if v != ""})
            rows.append(row)
    return header[1:], rows


def _records(path: Path):
    """The payloads of a TFRecord file (8-byte length, its masked CRC-32C, the data, its masked
    CRC-32C); stops at a record cut short or with a bad checksum (a writer killed mid-write), as
    TensorBoard does."""
    from tensorboardX.record_writer import masked_crc32c

    data = path.read_bytes()
    i = 0
    while i + 12 <= len(data):
        header = data[i:i + 8]
        (length,) = struct.unpack("<Q", header)
        (header_crc,) = struct.unpack("<I", data[i + 8:i + 12])
        end = i + 12 + length + 4
        if header_crc != masked_crc32c(header) or end > len(data):
            return
        payload = data[i + 12:i + 12 + length]
        if struct.unpack("<I", data[end - 4:end])[0] != masked_crc32c(payload):
            return
        yield payload
        i = end


def read_scalars(run_dir: str | Path) -> dict[str, list[tuple[int, float]]]:
    """The scalars TensorBoard shows for a run: {tag: [(step, value), ...]} from the event files under
    `run_dir/tensorboard`, read in name order, with TensorBoard's purge: a SessionLog START at step P
    (a resumed MetricsLog's) drops the values read before it whose step is >= P."""
    from tensorboardX.proto.event_pb2 import Event, SessionLog

    scalars: dict[str, list[tuple[int, float]]] = {}
    folder = Path(run_dir) / TENSORBOARD_DIR
    for path in sorted(p for p in folder.iterdir() if "tfevents" in p.name):
        for payload in _records(path):
            event = Event.FromString(payload)
            if event.HasField("session_log") and event.session_log.status == SessionLog.START:
                scalars = {t: [(s, v) for s, v in pts if s < event.step] for t, pts in scalars.items()}
            if event.HasField("summary"):
                for value in event.summary.value:
                    if value.HasField("simple_value"):
                        scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return {t: pts for t, pts in scalars.items() if pts}


# --------------------------------------------------------------------------------------------------
# Training metrics -> rows.


class EpisodeReturns:
    """Episode returns from the per-step `reward` of successive `train_chunk`s of one run (episodes
    span chunks). The return is the sum of the environment's reward over the episode, with the
    learner's reward weights, before reward_scale and PPO's bootstrap at truncation.

    `complete`: every environment starts a fresh episode (a run from update 0). A resumed run's
    tracker starts with complete=False: the episodes in flight at the checkpoint began before it, so
    their returns are unknown (NaN) and the first return of each environment is that of the first
    episode it begins."""

    def __init__(self, num_envs: int, complete: bool = True):
        self.sums = np.zeros(num_envs, np.float64)
        self.known = np.full(num_envs, bool(complete))

    def __call__(self, metrics: Mapping) -> np.ndarray:
        """The chunk's episode returns, shaped as its `done` (n_updates, steps, num_envs): the return
        where an episode ended (NaN if it began before the tracker), NaN elsewhere."""
        done = np.asarray(metrics["done"], bool)
        reward = np.asarray(metrics["reward"], np.float64).reshape(-1, done.shape[-1])
        ended = done.reshape(reward.shape)
        out = np.full(reward.shape, np.nan)
        for t in range(reward.shape[0]):
            self.sums += reward[t]
            e = ended[t]
            out[t] = np.where(e & self.known, self.sums, np.nan)
            self.sums[e] = 0.0
            self.known |= e
        return out.reshape(done.shape)


def chunk_scalars(metrics: Mapping, first_update: int, batch_size: int) -> list[tuple[int, dict[str, float]]]:
    """One run's `train_chunk` metrics (numpy, after device_get; not a batched sweep's) as
    (env_steps, scalars) rows, one per update, at the environment steps done after it.

    - `train/<key>` for each per-update metric (shape (n_updates,) or more axes, averaged), e.g.
      train/policy_loss, train/approx_kl, train/critic_loss. An update without gradient steps
      (`gradient_steps` 0: SAC and DDPG while the buffer fills) has only train/gradient_steps.
    - `episode/...` (EPISODE_TAGS): the means over the episodes finished in the update, and
      `episode/finished`, their count; left out when none finished. `episode/return` needs
      metrics["episode_return"] (from `EpisodeReturns`); episodes whose return is unknown are left
      out of its mean.
    Per-step metrics (the shape of `done`) other than EPISODE_TAGS' (the `reward`) are not rows."""
    done = np.asarray(metrics["done"], bool)
    n = done.shape[0]
    per_update = {k: np.asarray(v) for k, v in metrics.items()
                  if k != "done" and np.shape(v) != done.shape and np.ndim(v) >= 1 and np.shape(v)[0] == n}
    grads = per_update.get("gradient_steps")
    rows = []
    for u in range(n):
        scalars: dict[str, float] = {}
        learned = grads is None or grads[u] > 0
        for k, v in per_update.items():
            if learned or k == "gradient_steps":
                scalars[f"train/{k}"] = float(np.mean(v[u]))
        finished = done[u]
        if finished.any():
            scalars["episode/finished"] = int(finished.sum())
            for k, tag in EPISODE_TAGS.items():
                if k not in metrics:
                    continue
                x = np.asarray(metrics[k][u])[finished].astype(np.float64)
                if k == "episode_return":
                    x = x[~np.isnan(x)]
                if x.size:
                    scalars[tag] = float(x.mean())
        rows.append(((first_update + u + 1) * batch_size, scalars))
    return rows


def evaluation_scalars(row: Mapping) -> dict[str, float]:
    """An evaluation (a row of evaluations.csv: the deterministic policy's outcome) as `eval/...`
    scalars (bools as 0/1); `update` and `env_steps` are the step, not scalars."""
    return {f"eval/{k}": float(v) for k, v in row.items()
            if k not in ("update", "env_steps") and isinstance(v, (int, float, np.number, np.bool_))}
