"""What a user meets when things go wrong (the hardening issue): damaged checkpoints are refused and
fall back to their predecessor, Ctrl-C saves and says how to resume, a finished run extends, a
non-finite update stops the run, output paths are checked before any work, JSON holds no NaN, and the
command line reads step counts as people write them."""

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

import evade  # noqa: F401
from evade.cli import main
from evade.cli.flags import count
from evade.engagement.scenario import build_scenario
from evade.experiments import training
from evade.experiments.progress import Progress
from evade.experiments.reproduce import ReproduceError, load_budgets
from evade.experiments.training import NonFiniteError, TrainingInterrupted, train_ppo
from evade.learners import checkpoint as ckpt
from evade.learners.ppo import PPOConfig

TINY = PPOConfig(arch=(16, 16), total_steps=4 * 8 * 16, num_envs=8, rollout_steps=16, minibatches=2, epochs=2)
"""Four updates of 128 steps (test_learners' TINY: its compiled functions are shared)."""


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


def _leaves(result):
    return jax.tree_util.tree_leaves(jax.device_get(result["state"].params))


@pytest.fixture(scope="module")
def straight(tmp_path_factory, scenario):
    """TINY trained straight through, seed 3, a checkpoint every update."""
    return train_ppo(tmp_path_factory.mktemp("straight") / "run", scenario, TINY, 1e-3, 2.0, seed=3,
                     checkpoint_every=1, progress=False)


def _flip_a_byte(path):
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10  # inside the arrays: the file still parses
    path.write_bytes(bytes(data))


def test_a_damaged_checkpoint_is_refused_and_resume_falls_back(tmp_path, scenario, straight, capsys):
    run = tmp_path / "run"
    train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=3, checkpoint_every=1, progress=False, stop_after_updates=3)
    prev = ckpt.previous(run / ckpt.FILENAME)
    assert ckpt.read_meta(prev)[0]["update"] == 2 and ckpt.read_meta(run / ckpt.FILENAME)[0]["update"] == 3
    _flip_a_byte(run / ckpt.FILENAME)
    flax_parses = ckpt.flax.serialization.msgpack_restore((run / ckpt.FILENAME).read_bytes())
    assert flax_parses["format"] == ckpt.FORMAT  # the damage is invisible to the parser ...
    with pytest.raises(ckpt.DamagedCheckpoint, match="SHA-256 does not match"):  # ... not to the checksum
        ckpt.read_meta(run / ckpt.FILENAME)
    assert main(["evaluate", "--agent", str(run)]) == 2
    assert "is damaged" in capsys.readouterr().err
    notes = []
    resumed = training.train_run(run, training.PPO(TINY, training.EscapeEnv()), scenario,
                                 training.LearningRateSchedule(np.float32(1e-3), np.float32(2.0)), 3, resume=True,
                                 checkpoint_every=1, progress=False, log=notes.append)
    assert "resuming from checkpoint.prev.msgpack (update 2)" in notes[0]
    for x, y in zip(_leaves(straight), _leaves(resumed)):  # update 3 is redone: the straight run's numbers
        np.testing.assert_array_equal(x, y)


def test_a_missing_latest_checkpoint_falls_back(tmp_path, scenario):
    """A write interrupted between its two renames leaves only the predecessor."""
    run = tmp_path / "run"
    train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=3, checkpoint_every=1, progress=False, stop_after_updates=2)
    (run / ckpt.FILENAME).unlink()
    assert ckpt.exists(run / ckpt.FILENAME)
    with pytest.raises(training.RunError, match="already holds a run"):
        train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=3, progress=False)
    result = train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=3, checkpoint_every=1, progress=False, resume=True)
    assert result["updates"] == TINY.num_updates


def test_legacy_checkpoints_still_load():
    """The shipped agents predate checksums (evade-checkpoint-v1): they load, unverified."""
    import flax.serialization

    path = "docs/results/agents/ppo_sweep_best/checkpoint.msgpack"
    raw = flax.serialization.msgpack_restore(open(path, "rb").read())
    assert raw["format"] == ckpt.LEGACY_FORMAT
    meta, state = ckpt.read_meta(path)
    assert meta["run"]["algo"] == "ppo" and "params" in state


def _interrupt_after(monkeypatch, calls: int):
    """The training loop's compiled chunk, raising KeyboardInterrupt (Ctrl-C) on call number `calls`
    after it has run: the chunk's result is lost, the state before it is saved."""
    real = training.compiled

    def compiled(learner, batched=False):
        init, chunk = real(learner, batched)
        seen = []

        def interrupted(*args):
            out = chunk(*args)
            seen.append(1)
            if len(seen) == calls:
                raise KeyboardInterrupt
            return out

        return init, interrupted

    monkeypatch.setattr(training, "compiled", compiled)


def test_ctrl_c_saves_and_the_resume_is_the_straight_run(tmp_path, scenario, straight, monkeypatch):
    run = tmp_path / "run"
    _interrupt_after(monkeypatch, 3)  # in the third chunk of one update (straight's compiled chunk): update 3 is lost
    with pytest.raises(TrainingInterrupted) as exc:
        train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=3, checkpoint_every=1, progress=False)
    assert exc.value.update == 2 and exc.value.env_steps == 2 * TINY.batch_size
    assert ckpt.read_meta(run / ckpt.FILENAME)[0]["update"] == 2
    monkeypatch.undo()
    resumed = train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=3, checkpoint_every=1, progress=False, resume=True)
    for x, y in zip(_leaves(straight), _leaves(resumed)):
        np.testing.assert_array_equal(x, y)
    assert (run / "episodes.csv").read_text() == (Path(straight["out"]) / "episodes.csv").read_text()


def test_ctrl_c_on_the_command_line_exits_130_with_the_resume_command(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    argv = ["train", "ppo", "--arch", "16,16", "--steps", "512", "--num-envs", "8", "--rollout-steps", "16",
            "--minibatches", "2", "--epochs", "2", "--checkpoint-every", "1", "--out", str(run), "--quiet"]
    _interrupt_after(monkeypatch, 2)
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err and "saved update 1 (128 steps)" in err
    assert err.strip().endswith("resume with: evade " + " ".join(argv) + " --resume")
    monkeypatch.undo()
    assert main(argv + ["--resume"]) == 0
    assert ckpt.read_meta(run / ckpt.FILENAME)[0]["update"] == 4


def test_a_finished_run_extends_with_more_steps_and_refuses_fewer(tmp_path, scenario):
    run = tmp_path / "run"  # a checkpoint every update, as `straight`: its compiled chunk serves both runs here
    train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=3, checkpoint_every=1, progress=False)
    longer = dataclasses.replace(TINY, total_steps=2 * TINY.total_steps)
    notes = []
    result = training.train_run(run, training.PPO(longer, training.EscapeEnv()), scenario,
                                training.LearningRateSchedule(np.float32(1e-3), np.float32(2.0)), 3, resume=True,
                                checkpoint_every=1, progress=False, log=notes.append)
    assert result["updates"] == 8 and "extending the run from 512 to 1,024 steps" in notes[0]
    assert json.loads((run / "run.json").read_text())["config"]["total_steps"] == 1024
    assert ckpt.read_meta(run / ckpt.FILENAME)[0]["run"]["config"]["total_steps"] == 1024
    with pytest.raises(ckpt.CheckpointError, match="started for 1,024 steps; --steps 512 cannot shorten it"):
        train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=3, progress=False, resume=True)


def test_a_non_finite_update_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, scenario, monkeypatch):
    real = training.compiled

    def compiled(learner, batched=False):
        init, chunk = real(learner, batched)

        def poisoned(ts, *args):
            ts, metrics = chunk(ts, *args)
            if int(ts.update) == 3:
                ts = ts._replace(params=jax.tree_util.tree_map(lambda x: x * np.nan, ts.params))
            return ts, metrics

        return init, poisoned

    monkeypatch.setattr(training, "compiled", compiled)
    run = tmp_path / "run"
    with pytest.raises(NonFiniteError, match="updates 3-3: parameters turned non-finite .* keeps update 2"):
        train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=3, checkpoint_every=1, progress=False)
    assert ckpt.read_meta(run / ckpt.FILENAME)[0]["update"] == 2


@pytest.mark.parametrize("text, value", [("3500000", 3_500_000), ("3.5M", 3_500_000), ("1e6", 1_000_000),
                                         ("500k", 500_000), ("3_500_000", 3_500_000), ("2G", 2 * 10**9)])
def test_step_counts_read_as_people_write_them(text, value):
    assert count(text) == value


@pytest.mark.parametrize("text", ["1.5", "3.5k5", "nan", "inf", "M", "1e400", ""])
def test_a_count_that_is_not_whole_is_refused(text):
    with pytest.raises(Exception, match="is not a whole number"):
        count(text)


def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"evade {evade.__version__}"


@pytest.mark.parametrize("argv, needle", [
    (["train", "ppo", "--out", "{file}"], "--out {file}: exists and is not a directory"),
    (["train", "ppo", "--out", "{file}/sub"], "--out {file}/sub: {file} is a file"),
    (["export", "--agent", "docs/results/agents/ppo_sweep_best", "--out", "{dir}"], "--out {dir}: is a directory"),
    (["simulate", "--plot", "{file}"], "--plot {file}: exists and is not a directory"),
    (["simulate", "--acmi", "{dir}"], "--acmi {dir}: is a directory"),
    (["optimize", "--schedule-out", "{dir}"], "--schedule-out {dir}: is a directory"),
])
def test_output_paths_are_checked_before_any_work(tmp_path, capsys, argv, needle):
    (tmp_path / "file").write_text("keep me")
    (tmp_path / "dir").mkdir()
    sub = {"file": str(tmp_path / "file"), "dir": str(tmp_path / "dir")}
    assert main([a.format(**sub) for a in argv]) == 2
    assert needle.format(**sub) in capsys.readouterr().err
    assert (tmp_path / "file").read_text() == "keep me" and not any((tmp_path / "dir").iterdir())


def test_json_output_holds_no_nan(capsys):
    from evade.cli import _print_json

    _print_json({"a": float("nan"), "b": [1.0, float("inf")], "c": {"d": -float("inf"), "e": 2}})
    assert json.loads(capsys.readouterr().out) == {"a": None, "b": [1.0, None], "c": {"d": None, "e": 2}}


@pytest.mark.parametrize("content, needle", [
    (b"\x89PNG\r\n\x1a\n\x00\xff", "is not text"),
    (b'{"t_s": [0, 1e9], "alpha_deg": [1, 2], "heel_deg": [0, 0]}', "t_s[1] = 1e+09 s is past any flight"),
])
def test_a_schedule_that_is_no_schedule_exits_2(tmp_path, capsys, content, needle):
    path = tmp_path / "s.json"
    path.write_bytes(content)
    assert main(["simulate", "--schedule", str(path)]) == 2
    assert needle in capsys.readouterr().err


@pytest.mark.parametrize("toml, needle", [
    ("[es]\nsigma = nan\n", "es.sigma = nan must be a finite number"),
    ("[ppo]\nsteps = 1.5\n", "ppo.steps = 1.5 must be a whole number like 16384"),
    ("[optimum]\nlearning_rate = [0.1, inf]\n", "must hold finite numbers"),
])
def test_budgets_refuse_non_finite_and_read_as_english(tmp_path, toml, needle):
    path = tmp_path / "b.toml"
    path.write_text(toml)
    with pytest.raises(ReproduceError, match=needle.replace("[", r"\[").replace(".", r"\.")):
        load_budgets("smoke", str(path))
    assert load_budgets("smoke", overrides=["ppo.steps=1e5"]).ppo.steps == 100_000


def test_the_eta_counts_from_after_the_compile():
    bar = Progress(1000, enabled=False)
    bar.advance(100, 10.0)  # the compile: 10 units/s
    assert bar.rate == 10.0
    bar.advance(100, 0.5)
    bar.advance(100, 0.25)
    assert bar.rate == pytest.approx(300.0)  # the median of 200 and 400, the compile left out
    assert bar.eta_s == pytest.approx(700 / 300.0)


def test_a_failed_write_leaves_no_temporary_file(tmp_path):
    from evade.files import atomic_write

    (tmp_path / "target").mkdir()  # a directory where the file should go
    with pytest.raises(OSError):
        atomic_write(tmp_path / "target", "data")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["target"]


def test_an_os_error_mid_command_is_a_message_not_a_traceback(tmp_path, capsys, monkeypatch):
    from evade.engagement import simulate

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device", str(tmp_path / "fig"))

    monkeypatch.setattr(simulate, "fly", full_disk)
    assert main(["simulate", "--plot", str(tmp_path / "fig")]) == 2
    err = capsys.readouterr().err
    assert err.endswith(f"\nevade: error: cannot write {tmp_path / 'fig'}: No space left on device\n")
    assert "Traceback" not in err


def test_result_files_are_strict_json(tmp_path):
    from evade.files import write_json

    write_json(tmp_path / "r.json", {"median": float("nan"), "rows": [(1.0, float("-inf"))]})
    text = (tmp_path / "r.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"median": None, "rows": [[1.0, None]]}


# --- the sweep's stall guard (sweep._run_worker) ----------------------------------------------------

_FAKE_WORKER = """
import sys, time
from pathlib import Path
gdir, behaviour = Path(sys.argv[1]), sys.argv[2]
n = len(list(gdir.glob("attempt-*")))
(gdir / f"attempt-{n}").write_text("")
if behaviour == "fail":
    sys.exit(3)
if behaviour == "stall" or n == 0:  # stalled: alive, no heartbeat
    time.sleep(60)
(gdir / "heartbeat").write_text("beat")
"""


@pytest.mark.parametrize("behaviour, restarts, error", [
    ("stall-once", 1, None),  # stalls, is killed, the restart finishes
    ("stall", 2, "stalled 2 times"),  # never beats: killed max_restarts + 1 times, then an error
    ("fail", 0, "failed (exit 3)"),  # an exit code is reported, not retried
])
def test_a_stalled_sweep_worker_is_killed_and_restarted(tmp_path, monkeypatch, behaviour, restarts, error):
    """A worker with no heartbeat for stall_timeout_s is killed and started again (from its
    checkpoint, in the real worker), at most max_restarts times; a worker that exits with an error is
    reported by its exit code. The worker here is a stand-in process that stalls or fails on cue."""
    import subprocess
    import sys

    from evade.experiments import sweep

    real = subprocess.Popen
    monkeypatch.setattr(sweep.subprocess, "Popen", lambda cmd: real([sys.executable, "-c", _FAKE_WORKER, cmd[3], behaviour]))
    lines = []
    if error is None:
        sweep._run_worker(tmp_path, False, stall_timeout_s=1.0, log=lines.append, max_restarts=1)
    else:
        with pytest.raises(sweep.SweepError, match=error.replace("(", r"\(").replace(")", r"\)")):
            sweep._run_worker(tmp_path, False, stall_timeout_s=1.0, log=lines.append, max_restarts=1)
    assert len(list(tmp_path.glob("attempt-*"))) == restarts + (behaviour != "stall")
    assert sum("made no progress for 1 s: killed" in x for x in lines) == restarts
