"""Issue 33 (docs/reliability.md): stop when asked, never lose a logged line, and fail before the expensive work.

Each case goes through the command line: ``train.command`` / ``play.command`` with SystemExit and capsys, or a
real subprocess where stderr's cleanliness is the point (TensorStore and asyncio print from their own threads);
section 5 signals real subprocesses. The runs share bench/kill_resume.py's TINY reach configuration, so that
their compiled epoch comes from the persistent compile cache (tests/conftest.py).
"""
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

from conftest import load_bench
from mjx_declutter import checkpoint, config, play, runner, train
from test_reliability import _config_only_checkpoint, snapshot

kill_resume = load_bench("kill_resume")
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = kill_resume.TINY  # --keep-checkpoints 2
ERROR = {train.PROG: "mjx_declutter.train: error: ", play.PROG: "mjx_declutter.play: error: "}


def fails(capsys, command, argv, status=2) -> str:
    """The one stderr line with which ``command(argv)`` exits ``status``."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        command(argv)
    err = capsys.readouterr().err
    assert e.value.code == status, err
    lines = err.strip().splitlines()
    assert lines and lines[-1].startswith(tuple(ERROR.values())) and "Traceback" not in err, err
    return lines[-1]


def cli(module, argv) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", f"mjx_declutter.{module}", *argv], cwd=REPO,
                          env=kill_resume.child_env(), capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def run2(tmp_path_factory):
    """A finished tiny reach run of 2 epochs: checkpoints/1, checkpoints/2, policy/1, policy/2."""
    logdir = tmp_path_factory.mktemp("stop") / "run"
    train.command([*TINY, "--epochs", "2", "--logdir", str(logdir)])
    assert kill_resume.steps_on_disk(str(logdir)) == [1, 2]
    return logdir


def copy(run2, tmp_path):
    shutil.copytree(run2, tmp_path / "run")
    return tmp_path / "run"


# ------------------------------------------------------------------ 1. logs are evidence
@pytest.mark.slow
def test_resume_moves_damaged_lines_aside_keeps_the_valid_ones_and_reports_the_gap(run2, tmp_path, capsys):
    """A garbage first line, then epoch 1's valid line, a torn epoch-2 line and a line past checkpoint 2: the
    resume keeps epoch 1, appends the other three to metrics.jsonl.dropped (after what it held), says so in one
    line, reports the gap at epoch 2 in one more, and appends epoch 3 without making the gap wider."""
    logdir = copy(run2, tmp_path)
    log, side = logdir / "metrics.jsonl", logdir / ("metrics.jsonl" + checkpoint.DROPPED)
    l1, l2 = log.read_text().splitlines(keepends=True)
    garbage, torn, past = "\x00garbage, not JSON\n", l2[:40] + "\n", json.dumps({"epoch": 3, "return": 1.0}) + "\n"
    log.write_text(garbage + l1 + torn + past)
    side.write_text("an earlier resume's line\n")
    capsys.readouterr()
    records = train.command([*TINY, "--epochs", "3", "--logdir", str(logdir), "--resume"])
    err = [x for x in capsys.readouterr().err.splitlines() if "warning" in x]
    assert err == [f"mjx_declutter.train: warning: moved 3 line(s) of {log} to {side} (2 torn, unreadable or out "
                   "of order, 1 of epochs after the restored epoch 2)",
                   f"mjx_declutter.train: warning: {log} has no line for epoch(s) 2 (checkpoint 2 restored): the gap "
                   "stays, and the run appends from epoch 3"]
    assert side.read_text() == "an earlier resume's line\n" + garbage + torn + past
    assert [r["epoch"] for r in records] == [3]
    assert log.read_text().splitlines(keepends=True)[0] == l1 and kill_resume.jsonl(str(logdir))[1] == records[0]


# ------------------------------------------------------------------ 2. non-finite training stops
@pytest.mark.slow
def test_a_diverging_run_stops_before_its_first_checkpoint(tmp_path, capsys):
    """lr 1e30: every loss and parameter is NaN after epoch 1's first updates. No checkpoint, exit 1, one line;
    the epoch's log line stays as the evidence."""
    logdir = tmp_path / "run"
    err = fails(capsys, train.command, [*TINY, "--epochs", "3", "--lr-critic", "1e30", "--lr-actor", "1e30",
                                        "--logdir", str(logdir)], status=1)
    assert err == ("mjx_declutter.train: error: epoch 1 is not finite (q_mean, target_mean, actor_loss, critic_loss, "
                   f"the actor or critic parameters): stopped without its checkpoint; {logdir}/checkpoints holds no "
                   "earlier one")
    assert kill_resume.steps_on_disk(str(logdir)) == [] == checkpoint.saved_epochs(str(logdir), checkpoint.POLICY)
    (line,) = kill_resume.jsonl(str(logdir))
    assert line["epoch"] == 1 and math.isnan(line["critic_loss"]) and math.isnan(line["actor_loss"])


@pytest.mark.slow
def test_a_run_that_diverges_later_keeps_its_finite_checkpoints(tmp_path, capsys):
    """lr_critic 7e8 on TINY: epoch 1 is finite (critic loss ~1e37), epoch 2's critic loss overflows to inf
    (6e8 stays finite for 5 epochs, 8e8 overflows in epoch 1). The run stops with checkpoint 1 alone and names
    it; --resume goes back to it, sets the inf line aside, and stops at epoch 2 again."""
    logdir = tmp_path / "run"
    argv = [*TINY, "--epochs", "3", "--lr-critic", "7e8", "--logdir", str(logdir)]
    message = ("mjx_declutter.train: error: epoch 2 is not finite (critic_loss): stopped without its checkpoint; "
               f"the last good checkpoint is epoch 1 in {logdir}/checkpoints")
    assert fails(capsys, train.command, argv, status=1) == message
    first, second = kill_resume.jsonl(str(logdir))
    assert math.isfinite(first["critic_loss"]) and first["critic_loss"] > 1e30 and second["critic_loss"] == math.inf
    assert kill_resume.steps_on_disk(str(logdir)) == [1] and checkpoint.saved_epochs(str(logdir), "policy") == [1]
    assert fails(capsys, train.command, [*argv, "--resume"], status=1) == message
    assert [r["epoch"] for r in kill_resume.dropped(str(logdir))[0]] == [2]
    assert kill_resume.steps_on_disk(str(logdir)) == [1] and len(kill_resume.jsonl(str(logdir))) == 2


# ------------------------------------------------------------------ 3. damaged checkpoints; a finished run
def damage(step_dir) -> None:
    """Overwrite every data file of a step's arrays (what a bad disk or a cut copy leaves)."""
    for f in (step_dir / "state" / "d").iterdir():
        f.write_bytes(b"garbage")


def one_clean_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1, proc.stderr  # no TensorStore spec, no asyncio traceback, no warnings
    for noise in ("Traceback", "tensorstore", "TensorStore", "Event loop", "asyncio"):
        assert noise not in proc.stderr
    return proc.stderr.strip()


@pytest.mark.slow
def test_train_resume_on_a_damaged_checkpoint_says_how_to_go_on_and_that_works(run2, tmp_path):
    logdir = copy(run2, tmp_path)
    damage(logdir / "checkpoints" / "2")
    err = one_clean_line(cli("train", [*TINY, "--epochs", "3", "--logdir", str(logdir), "--resume"]))
    assert err.startswith(f"mjx_declutter.train: error: cannot restore checkpoint 2 in {logdir}/checkpoints into "
                          "this run's training state (ValueError: reading array '"), err
    advice = re.search(r"the newest step that restores is 1: set the steps after it aside \((.*)\) and run this "
                       r"command again$", err)
    assert advice, err
    subprocess.run(advice[1], shell=True, check=True)  # the advice, as printed
    assert kill_resume.steps_on_disk(str(logdir)) == [1] and (logdir / checkpoint.ASIDE / "checkpoints-2").is_dir()
    proc = cli("train", [*TINY, "--epochs", "3", "--logdir", str(logdir), "--resume"])
    assert proc.returncode == 0, proc.stderr
    assert [r["epoch"] for r in kill_resume.jsonl(str(logdir))] == [1, 2, 3]
    assert kill_resume.check_checkpoints(str(logdir)) == []


@pytest.mark.slow
def test_play_on_a_damaged_policy_names_the_intact_epoch(run2, tmp_path):
    logdir = copy(run2, tmp_path)
    damage(logdir / checkpoint.POLICY / "2")
    err = one_clean_line(cli("play", ["--checkpoint", str(logdir)]))
    assert err.startswith(f"mjx_declutter.play: error: cannot restore checkpoint 2 in {logdir}/policy (ValueError: ")
    assert err.endswith("damaged or written by another version; the newest step that restores is 1: pass --epoch 1")
    assert checkpoint.load_checkpoint(str(logdir), 1).epoch == 1  # what play --epoch 1 acts with: the advice works
    damage(logdir / checkpoint.POLICY / "1")
    err = one_clean_line(cli("play", ["--checkpoint", str(logdir)]))
    assert err.endswith("no older step restores either")


@pytest.mark.slow
def test_resume_of_a_finished_run_compiles_nothing(run2, capsys, monkeypatch):
    monkeypatch.setattr(runner, "run", lambda *a, **k: pytest.fail("--resume of a finished run built the learner"))
    before = snapshot(run2)
    capsys.readouterr()
    assert train.command([*TINY, "--epochs", "2", "--logdir", str(run2), "--resume"]) == []
    assert capsys.readouterr().err == (f"mjx_declutter.train: {run2} is already at epoch 2 of 2: nothing to train "
                                       "(pass --epochs above 2 to continue)\n")
    assert train.command(["--logdir", str(run2), "--resume"]) == []  # the checkpointed --epochs
    assert snapshot(run2) == before


# ------------------------------------------------------------------ 4. small confusions
@pytest.mark.parametrize("argv, message", [
    (["--fps", "-5"], "--fps must be > 0 and finite, got -5"),
    (["--fps", "0"], "--fps must be > 0 and finite, got 0"),
    (["--fps", "nan"], "--fps must be > 0 and finite, got nan"),
    (["--height", "0"], "--height must be at least 8, got 0"),
    (["--width", "4"], "--width must be at least 8, got 4"),
])
@pytest.mark.parametrize("policy", [["--policy", "sweep"], ["--checkpoint", "RUN"]])
def test_play_refuses_bad_video_flags_before_any_work(capsys, monkeypatch, tmp_path, argv, message, policy):
    for name in ("load_checkpoint", "export"):
        monkeypatch.setattr(checkpoint, name, lambda *a, **k: pytest.fail("loaded a checkpoint first"))
    monkeypatch.setattr(play, "frames", lambda *a, **k: pytest.fail("rolled out first"))
    monkeypatch.setattr(play, "make_env", lambda *a, **k: pytest.fail("built an env first"))
    policy = [str(tmp_path) if x == "RUN" else x for x in policy]
    assert fails(capsys, play.command, [*policy, *argv]) == ERROR[play.PROG] + message


def test_play_names_its_own_flag(capsys, tmp_path):
    err = fails(capsys, play.command, ["--checkpoint", str(tmp_path)])
    assert err == (f"{ERROR[play.PROG]}no checkpoint in {tmp_path}/checkpoints or {tmp_path}/policy (--checkpoint "
                   "takes a train run's logdir)") and "--logdir" not in err


def test_a_batch_larger_than_memory_is_refused_before_anything_is_written(capsys, tmp_path):
    """--num-envs 1000000000 (it hung for 300 s before): one line naming the flags and the memory, status 2,
    before the logdir exists or anything compiles; a batch that fits is sized the same way and passes."""
    logdir = tmp_path / "huge"
    line = fails(capsys, train.command, ["--task", "reach", "--num-envs", "1000000000", "--logdir", str(logdir)])
    assert re.search(r"--num-envs 1000000000 with --buffer-size 1000000 needs [\d.]+ GiB \(training state .*\), "
                     r"more than the [\d.]+ GiB of .*: lower --num-envs or --buffer-size$", line), line
    assert not logdir.exists()
    from mjx_declutter import ddpg_her, env as env_lib
    cfg = ddpg_her.TrainConfig(num_envs=2, buffer_size=1000, batch_size=8)
    trainer = ddpg_her.make_train(env_lib.make_env(config.preset("reach"), num_envs=2), cfg)
    assert 0 < runner.check_memory(trainer, cfg) < 2**30


@pytest.mark.parametrize("argv, message", [
    (["--render-height", "4"], "--render-height must be >= 8, got 4"),
    (["--contour-threshold", "2"], "--contour-threshold must be in (0, 1), got 2.0"),
    (["--lr-actor", "inf"], "--lr-actor must be finite, got inf"),
    (["--demo-fraction", "0.5"], "--demo-fraction 0.5 reads demonstrations"),  # a rule between configs
])
def test_config_errors_come_before_the_logdirs(capsys, tmp_path, monkeypatch, argv, message):
    """The default logdir (runs/declutter-seed0 under cwd) holds checkpoints: a bad flag is still the error named."""
    monkeypatch.chdir(tmp_path)
    single = json.loads(json.dumps(config.preset("single").__dict__))
    _config_only_checkpoint(str(tmp_path / "runs" / "declutter-seed0"), single, {"epochs": 2})
    before = snapshot(tmp_path)
    assert "already holds checkpoints" in fails(capsys, train.command, [])  # what it says without a bad flag
    assert message in fails(capsys, train.command, argv)
    assert snapshot(tmp_path) == before


# ------------------------------------------------------------------ 5. interruption in seconds
class Child:
    """``train`` in a real subprocess (bench/kill_resume.py's child: ``slow_end`` seconds of sleep open each epoch
    end, after it prints kill_resume.EPOCH_END), its stderr read by a thread so that the test can wait for a line."""

    def __init__(self, argv, slow_end=0.0, env=None):
        cmd = [sys.executable, kill_resume.__file__, "child", "--slow-end", str(slow_end), "--", *argv]
        self.proc = subprocess.Popen(cmd, cwd=REPO, env={**kill_resume.child_env(), **(env or {})},
                                     stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        self.lines = []
        threading.Thread(target=lambda: self.lines.extend(self.proc.stderr), daemon=True).start()

    def wait_for(self, text: str, timeout=600.0) -> None:
        t0 = time.monotonic()
        while not any(text in line for line in self.lines):
            assert self.proc.poll() is None, f"exited {self.proc.returncode} before {text!r}: {self.lines}"
            assert time.monotonic() - t0 < timeout, f"no {text!r} in {timeout} s: {self.lines}"
            time.sleep(0.01)

    def signal(self, signum) -> float:
        """Send ``signum``; the seconds until the process exits."""
        t0 = time.monotonic()
        self.proc.send_signal(signum)
        self.proc.wait(timeout=120)
        time.sleep(0.2)  # the reader thread takes the last lines
        return time.monotonic() - t0

    @property
    def err(self) -> str:
        return "".join(self.lines)


def stopped(child: Child, status: int) -> str:
    """The one line a signalled run ends with (after the line that acknowledged the signal), no traceback."""
    assert child.proc.returncode == status, child.err
    assert "Traceback" not in child.err, child.err
    return child.err.strip().splitlines()[-1]


def resume_hint(logdir) -> str:
    return f"resume with: python -m mjx_declutter.train --logdir {logdir} --resume"


@pytest.mark.slow
def test_sigint_while_compiling_exits_in_a_second(tmp_path):
    """The compile runs in a thread (minutes on a CPU), so the handler is not deferred to its end. The persistent
    cache is off here: the compile is real."""
    logdir = tmp_path / "run"
    child = Child([*TINY, "--epochs", "2", "--logdir", str(logdir)], env={"JAX_ENABLE_COMPILATION_CACHE": "false"})
    child.wait_for("compiling the training epoch")
    time.sleep(1.0)
    seconds = child.signal(signal.SIGINT)
    assert stopped(child, 130) == ("mjx_declutter.train: SIGINT while compiling; nothing is checkpointed yet: run "
                                   "the command again to start over")
    assert seconds < 5, seconds
    assert kill_resume.steps_on_disk(str(logdir)) == [] and kill_resume.jsonl(str(logdir)) == []


@pytest.mark.slow
def test_sigterm_mid_epoch_stops_at_a_cycle_boundary_and_the_run_resumes(tmp_path):
    """501 cycles of milliseconds an epoch: SIGTERM in epoch 2 stops it a few cycles later (status 143), the epoch
    dropped, epoch 1 logged and checkpointed; the printed resume finishes the run with each epoch logged once."""
    logdir = tmp_path / "run"
    argv = [*TINY, "--n-cycles", "500", "--epochs", "2", "--logdir", str(logdir)]
    child = Child(argv)
    child.wait_for("compiled in")
    t0 = time.monotonic()
    while kill_resume.steps_on_disk(str(logdir)) != [1]:
        assert child.proc.poll() is None and time.monotonic() - t0 < 300, child.err
        time.sleep(0.01)
    time.sleep(0.2)
    seconds = child.signal(signal.SIGTERM)
    last = stopped(child, 143)
    done = re.fullmatch(r"mjx_declutter.train: SIGTERM in epoch 2, (\d+) of its 501 cycles in \(the epoch is "
                        r"dropped\); epoch 1 is checkpointed; " + re.escape(resume_hint(logdir)), last)
    assert done and 0 < int(done[1]) < 501, last
    assert "SIGTERM: stopping at the next cycle boundary (SIGTERM again to exit at once)" in child.err
    assert seconds < 10, seconds
    epoch_s = kill_resume.jsonl(str(logdir))[0]["epoch_s"]
    assert kill_resume.steps_on_disk(str(logdir)) == [1] and len(kill_resume.jsonl(str(logdir))) == 1
    train.command([*argv, "--resume"])
    assert [r["epoch"] for r in kill_resume.jsonl(str(logdir))] == [1, 2]
    assert kill_resume.dropped(str(logdir)) == ([], 0), "nothing of the dropped epoch was logged"
    print(f"stopped {seconds:.2f} s after SIGTERM, {int(done[1])} cycles into an epoch of {epoch_s:.1f} s")


@pytest.mark.slow
def test_sigint_in_an_epoch_end_logs_and_checkpoints_that_epoch_first(tmp_path):
    logdir = tmp_path / "run"
    child = Child([*TINY, "--epochs", "3", "--logdir", str(logdir)], slow_end=3.0)
    child.wait_for(kill_resume.EPOCH_END)
    child.signal(signal.SIGINT)
    assert stopped(child, 130) == f"mjx_declutter.train: SIGINT after epoch 1 of 3; epoch 1 is checkpointed; " \
                                  f"{resume_hint(logdir)}"
    assert kill_resume.steps_on_disk(str(logdir)) == [1] and [r["epoch"] for r in kill_resume.jsonl(str(logdir))] == [1]


@pytest.mark.slow
def test_a_second_sigint_exits_at_once(tmp_path):
    """In a 60 s epoch end: the first SIGINT would wait for it; the second exits now, before epoch 1's line and
    checkpoint (none existed: nothing on disk is torn)."""
    logdir = tmp_path / "run"
    child = Child([*TINY, "--epochs", "3", "--logdir", str(logdir)], slow_end=60.0)
    child.wait_for(kill_resume.EPOCH_END)
    child.proc.send_signal(signal.SIGINT)
    child.wait_for("SIGINT: stopping at the next cycle boundary")
    seconds = child.signal(signal.SIGINT)
    assert stopped(child, 130) == "mjx_declutter.train: SIGINT again: exiting now"
    assert seconds < 5, seconds
    assert kill_resume.steps_on_disk(str(logdir)) == [] and kill_resume.jsonl(str(logdir)) == []
