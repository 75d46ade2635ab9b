"""Smoke tests of the experiment scripts at --quick size: each writes its CSV, PNG and card, with numbers that
make sense, and answers bad flags with one line. One variant each, to keep CPU compile time down: exp1's
quick run has the same flags as test_perception's end-to-end run, so its compiled epoch comes from JAX's cache.
"""
import csv
import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from mjx_declutter import checkpoint, rollout, train

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "experiments"))

import common  # noqa: E402
import exp1_rewards  # noqa: E402
import exp6_static_counting  # noqa: E402
import objects_revealed  # noqa: E402


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_exp1_quick_writes_csv_png_card(tmp_path):
    out = str(tmp_path / "exp1")
    rows = common.sweep("exp1_rewards", exp1_rewards.__doc__, "t", ["--preset", "single"], exp1_rewards.VARIANTS,
                        argv=["--quick", "--only", "exp6", "--out", out])
    csv_rows = _rows(os.path.join(out, "exp1_rewards.csv"))
    assert [int(r["epoch"]) for r in csv_rows] == [1, 2] and {r["variant"] for r in csv_rows} == {"exp6"}
    assert len(rows) == 2 and "perception/return" in csv_rows[0] and "perception/contours" in csv_rows[0]
    assert os.path.getsize(os.path.join(out, "exp1_rewards.png")) > 10_000
    with open(os.path.join(out, "card.json")) as f:
        card = json.load(f)
    assert card["device"] and card["quick"] is True
    import mujoco
    assert card["versions"]["mujoco"] == mujoco.__version__ and card["jax"] == jax.__version__ and card["cpu"]
    s = card["summary"]["exp6"]
    assert s["cum_mean"][1] == pytest.approx(s["mean"][0] + s["mean"][1])  # cumulative is the running sum
    assert s["mean"] == pytest.approx([r["perception/return"] for r in rows])
    assert os.path.isdir(os.path.join(out, "runs", "exp6", "seed0", "checkpoints"))
    argv = ["--quick", "--only", "exp6", "--out", out]
    with pytest.raises(SystemExit) as e:  # the run is there: nothing is overwritten without --resume
        common.sweep("exp1_rewards", exp1_rewards.__doc__, "t", ["--preset", "single"], exp1_rewards.VARIANTS,
                     argv=argv + ["--", "--epochs", "3"])
    assert e.value.code == 2 and _rows(os.path.join(out, "exp1_rewards.csv")) == csv_rows
    resumed = common.sweep("exp1_rewards", exp1_rewards.__doc__, "t", ["--preset", "single"],
                           exp1_rewards.VARIANTS, argv=argv + ["--resume", "--", "--epochs", "3"])
    assert [r["epoch"] for r in resumed] == [1, 2, 3] and resumed[:2] == rows  # the earlier epochs read back
    again = common.sweep("exp1_rewards", exp1_rewards.__doc__, "t", ["--preset", "single"],  # at --epochs: read only
                         exp1_rewards.VARIANTS, argv=argv + ["--resume", "--", "--epochs", "3"])
    assert again == resumed


@pytest.mark.slow
def test_variants_of_one_value_train_as_one_program_each_run_as_alone(tmp_path, capsys):
    """exp1's rewards differ in one value: with --jobs 1 they train as one `train --vary reward=...` program (its
    perception loop plays both variants' episodes at once), each run in runs/<label>/seed0, and exp6's run equals
    the one-run program of test_exp1_quick's flags (from the compile cache) on every logged metric and its
    parameters."""
    out = str(tmp_path / "exp1")
    rows = common.sweep("exp1_rewards", exp1_rewards.__doc__, "t", ["--preset", "single"], exp1_rewards.VARIANTS,
                        argv=["--quick", "--only", "exp2", "exp6", "--out", out])
    err = capsys.readouterr().err
    assert "vary-reward, seed 0 of each value in one program" in err and "--vary reward=exp2,exp6" in err, err
    assert [(r["variant"], r["epoch"]) for r in rows] == [("exp2", 1), ("exp2", 2), ("exp6", 1), ("exp6", 2)]
    alone = str(tmp_path / "alone")
    train.command([*common.QUICK, "--preset", "single", "--reward", "exp6", "--seed", "0", "--seeds", "1",
                   "--logdir", alone, "--no-progress"])
    with open(os.path.join(alone, "metrics.jsonl")) as f:
        ref = [json.loads(line) for line in f]
    timing = lambda k: k.endswith(("_s", "_share", "_per_s")) or k in ("seed", "runs", "variant")
    for got, want in zip([r for r in rows if r["variant"] == "exp6"], ref):
        assert {k for k in got if not timing(k)} == {k for k in want if not timing(k)}
        for k in want:
            if not timing(k):
                np.testing.assert_allclose(got[k], want[k], rtol=1e-5, atol=1e-5, err_msg=k)
    # the two rewards pay differently: HER's relabelled goals put registered objects near, which exp6 pays 10x
    assert rows[1]["critic_loss"] != rows[3]["critic_loss"]
    saved = checkpoint.saved_configs(os.path.join(out, "runs", "exp2", "seed0"))[0]
    assert saved.reward == "exp2"
    import orbax.checkpoint as ocp
    params = []
    for logdir in (os.path.join(out, "runs", "exp6", "seed0"), alone):
        with checkpoint.manager(logdir, 1, read_only=True) as mngr:
            state = mngr.restore(2, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
        params.append(jax.tree.leaves(state["actor_params"]))
    for a, b in zip(*params):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def _cached_children(monkeypatch):
    """The children compile through conftest's persistent cache too."""
    import jax
    for name in ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                 "jax_persistent_cache_min_entry_size_bytes"):
        monkeypatch.setenv(name.upper(), str(getattr(jax.config, name)))


def test_jobs_failed_runs_end_in_one_line(tmp_path, capsys):
    out = str(tmp_path / "exp1")
    with pytest.raises(SystemExit) as e:  # a flag train rejects: every child exits 2 before it builds anything
        common.sweep("exp1_rewards", exp1_rewards.__doc__, "t", ["--preset", "single"], exp1_rewards.VARIANTS,
                     argv=["--quick", "--only", "exp5", "exp6", "--jobs", "2", "--out", out, "--", "--no-such-flag"])
    last = capsys.readouterr().err.splitlines()[-1]
    assert e.value.code == 2 and last.startswith("experiments/exp1_rewards.py: error: 2 variant(s) failed"), last
    for label in ("exp5", "exp6"):
        log = os.path.join(out, "runs", label, "train.log")
        assert log in last and "--no-such-flag" in open(log).read()
    assert not os.path.exists(os.path.join(out, "exp1_rewards.csv"))  # no run succeeded: nothing to write


def _procs_naming(text):
    """The pids of live processes whose command line holds ``text``."""
    pids = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if text in f.read().decode(errors="replace"):
                    pids.append(int(pid))
        except OSError:  # ended while we looked
            pass
    return pids


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads /proc")
def test_jobs_sigterm_stops_every_child_and_resume_continues_them(tmp_path, monkeypatch):
    """A SIGTERM to a --jobs parent (as `timeout` sends) stops its running children (each a program of both seeds
    of a variant), starts no more, and still writes the CSV of the epochs they logged. The same command with
    --resume then continues a stopped variant's runs from their checkpoints in a subprocess of its own, its
    train.log appended, and the CSV and summary hold every epoch of both invocations once."""
    _cached_children(monkeypatch)
    out = str(tmp_path / "exp1")
    script = [sys.executable, os.path.join(ROOT, "experiments", "exp1_rewards.py"), "--quick", "--seeds", "2",
              "--jobs", "2", "--out", out]
    parent = subprocess.Popen(script + ["--only", "exp4", "exp5", "exp6", "--", "--epochs", "1000"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        started = _sigterm_after_a_checkpoint(parent, out)
    finally:  # a failure must not leave trainings behind
        for pid in _procs_naming(out):
            os.kill(pid, signal.SIGKILL)
    exp5 = started["exp5"]
    before = {d: _epochs_logged(d) for d in exp5}
    log_path = os.path.join(out, "runs", "exp5", "train.log")
    log = open(log_path).read()
    target = max(e[-1] for e in before.values()) + 1
    done = subprocess.run(script + ["--only", "exp5", "--resume", "--", "--epochs", str(target)],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    rows = _rows(os.path.join(out, "exp1_rewards.csv"))
    assert "perception/return" in rows[0] and list(rows[0])[:3] == ["variant", "seed", "epoch"]
    for seed, d in enumerate(exp5):
        assert _epochs_logged(d) == list(range(1, target + 1)), (d, before[d])
        assert [int(r["epoch"]) for r in rows if int(r["seed"]) == seed] == list(range(1, target + 1))
    resumed = open(log_path).read()
    assert resumed.startswith(log) and resumed.count("compiling the training epoch") == 2  # the first part kept
    assert "exp5: started, seeds 0-1 in one program" in done.stderr and "exp5: ended after" in done.stderr
    assert done.stderr.count("exit status 0") == 1
    with open(os.path.join(out, "card.json")) as f:  # the summary is the mean over the seeds of the CSV
        summary = json.load(f)["summary"]["exp5"]
    by_seed = [[float(r["perception/return"]) for r in rows if int(r["seed"]) == seed] for seed in (0, 1)]
    assert summary["mean"] == pytest.approx(np.mean(by_seed, axis=0))
    assert summary["ci95"] == pytest.approx(12.706 * np.std(by_seed, axis=0, ddof=1) / np.sqrt(2))


@pytest.mark.slow
def test_ctrl_c_of_an_in_process_grid_is_one_line_and_keeps_the_epochs(tmp_path, monkeypatch):
    """Without --jobs the variants train in the script's own process: a Ctrl-C once a run holds a checkpoint ends
    the script in one line and status 130, with no traceback; the CSV holds the epochs logged, and the run its
    checkpoint for --resume."""
    _cached_children(monkeypatch)
    out = str(tmp_path / "exp1")
    script = [sys.executable, os.path.join(ROOT, "experiments", "exp1_rewards.py"), "--quick", "--only", "exp5",
              "--out", out, "--", "--epochs", "1000"]
    parent = subprocess.Popen(script, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    run = os.path.join(out, "runs", "exp5", "seed0")
    deadline = time.monotonic() + 600
    try:
        while not checkpoint.latest_epoch(run):
            assert parent.poll() is None and time.monotonic() < deadline, parent.stderr.read() if parent.poll() else ""
            time.sleep(0.2)
        parent.send_signal(signal.SIGINT)
        err = parent.communicate(timeout=120)[1]
    finally:
        if parent.poll() is None:
            parent.kill()
    last = err.splitlines()[-1]
    assert parent.returncode == 130 and "Traceback" not in err, err
    assert last.startswith("experiments/exp1_rewards.py: exp5: SIGINT") and "--resume continues" in last, last
    epochs = [int(r["epoch"]) for r in _rows(os.path.join(out, "exp1_rewards.csv"))]
    assert epochs == _epochs_logged(run) and epochs[0] == 1 and checkpoint.latest_epoch(run) == epochs[-1]


def _epochs_logged(logdir):
    try:
        with open(os.path.join(logdir, "metrics.jsonl")) as f:
            return [json.loads(line)["epoch"] for line in f]
    except FileNotFoundError:
        return []


def _sigterm_after_a_checkpoint(parent, out):
    """SIGTERM once both seeds of the first two of three variants each hold a checkpoint; checks what the stop
    left, and returns those variants' logdirs."""
    started = {label: [os.path.join(out, "runs", label, f"seed{seed}") for seed in (0, 1)] for label in ("exp4",
                                                                                                        "exp5")}
    deadline = time.monotonic() + 600
    while not all(checkpoint.latest_epoch(d) for ds in started.values() for d in ds):
        assert parent.poll() is None and time.monotonic() < deadline, parent.stderr.read() if parent.poll() else ""
        time.sleep(0.2)
    parent.send_signal(signal.SIGTERM)
    err = parent.communicate(timeout=120)[1]
    assert parent.returncode == 128 + signal.SIGTERM, err
    assert err.splitlines()[-1] == ("experiments/exp1_rewards.py: stopped by SIGTERM: 2 variant(s) ended or "
                                    "stopped, 1 never started; the same command with --resume continues them"), err
    while _procs_naming(out):  # no training is left running on its own
        assert time.monotonic() < deadline, f"children survive: {_procs_naming(out)}"
        time.sleep(0.2)
    rows = _rows(os.path.join(out, "exp1_rewards.csv"))
    for label, logdirs in started.items():  # each stopped run's epochs, as far as it got, and none of exp6
        for seed, logdir in enumerate(logdirs):
            mine = [int(r["epoch"]) for r in rows if r["variant"] == label and int(r["seed"]) == seed]
            assert mine == _epochs_logged(logdir) and mine[0] == 1 and mine[-1] < 1000, (label, seed, mine)
    assert {r["variant"] for r in rows} == {"exp4", "exp5"}
    assert not os.path.exists(os.path.join(out, "runs", "exp6"))
    return started


def test_exp6_quick_counts(tmp_path):
    out = str(tmp_path / "exp6")
    table = exp6_static_counting.main(["--quick", "--only", "3", "--out", out])
    scenes = _rows(os.path.join(out, "exp6_static_counting.csv"))
    assert len(scenes) == 2 and len(table) == 1
    for r in scenes:
        # one view never shows more objects than the table holds; tree retrieval counts at least external's
        assert 0 <= int(r["visible"]) <= 3
        assert int(r["contours_tree"]) >= int(r["contours_external"]) >= 1
    assert os.path.getsize(os.path.join(out, "exp6_static_counting.png")) > 10_000


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """Two toy epochs of a declutter run, trained with Table 7.2's goal sides; logdir/policy keeps both."""
    logdir = str(tmp_path_factory.mktemp("tiny") / "run")
    train.command(["--episode-length", "4", "--num-envs", "2", "--n-cycles", "1", "--n-batches", "1", "--layers", "1",
                   "--hidden", "16", "--batch-size", "8", "--buffer-size", "64", "--epochs", "2", "--no-progress",
                   "--no-perceive", "--goal-side", "registered", "--logdir", logdir])
    return logdir


@pytest.mark.slow
def test_objects_revealed_sees_scenes_as_the_checkpoint_was_trained(tiny_run, tmp_path):
    """The held-out scenes are the preset's, but the policy's goal layout (here Table 7.2's sides) is its run's."""
    logdir = tiny_run
    out = str(tmp_path / "rev")
    objects_revealed.main(["--quick", "--preset", "single", "--policies", "trained", "--checkpoint", logdir,
                           "--scenes", "2", "--out", out])
    with open(os.path.join(out, "card.json")) as f:
        card = json.load(f)
    assert card["policy_view"]["goal_side"] == "registered" and card["checkpoint"] == logdir
    assert card["trained_start_count"] is None  # a --no-perceive run: its policy never saw a measured count
    assert {r["policy"] for r in _rows(os.path.join(out, "objects_revealed.csv"))} == {"trained"}


@pytest.mark.slow
def test_select_epoch_chooses_on_validation_scenes_and_reads_back(tiny_run, tmp_path, capsys):
    """Each epoch's policy is played on the validation scenes by objects_revealed itself; the chosen epoch is the
    one whose own CSV shows the most revealed, and a second call reads the evaluations back instead."""
    import select_epoch
    out = str(tmp_path / "sel")
    argv = ["--quick", "--checkpoint", f"{tiny_run}:1-2", "--scene-key", "7", "--scenes", "2", "--out", out]
    best = select_epoch.main(argv)
    revealed = {}
    for e in (1, 2):
        rows = _rows(os.path.join(out, f"run-epoch{e}", "objects_revealed.csv"))
        assert len(rows) == 2 and {r["policy"] for r in rows} == {"trained"}
        revealed[e] = sum(int(r["revealed"]) for r in rows) / 2
    want = max((1, 2), key=lambda e: (revealed[e], -e))
    assert best["epoch"] == want and best["revealed"] == revealed[want]
    with open(os.path.join(out, "card.json")) as f:
        card = json.load(f)
    assert card["chosen"]["epoch"] == want and card["held_out_key"] == 7
    assert [r["epoch"] for r in _rows(os.path.join(out, "select_epoch.csv"))] == ["1", "2"]
    assert os.path.getsize(os.path.join(out, "select_epoch.png")) > 5_000
    capsys.readouterr()
    assert select_epoch.main(argv)["epoch"] == want
    assert capsys.readouterr().err.count("read back from") == 2
    for bad, message in ((f"{tiny_run}:1-5", "keeps no epoch 3, 4, 5"), (f"{tiny_run}:x", "must read like")):
        with pytest.raises(SystemExit) as e:
            select_epoch.main(["--quick", "--checkpoint", bad, "--scene-key", "7", "--out", out])
        assert e.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit):
        select_epoch.main(["--quick", "--checkpoint", tiny_run, "--scene-key", str(objects_revealed.HELD_OUT_KEY),
                           "--out", out])
    assert "default report scenes" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.slow
def test_objects_revealed_measures_a_shipped_policy_into_the_working_directory(tmp_path, monkeypatch):
    """--pretrained NAME plays the package's policy at its card's epoch, seeded with the count it trained on, and
    writes its table to objects_revealed-NAME in the working directory, never over docs/results."""
    monkeypatch.chdir(tmp_path)
    objects_revealed.main(["--quick", "--pretrained", "declutter-camera", "--policies", "trained", "--scenes", "2"])
    with open(tmp_path / "objects_revealed-declutter-camera" / "card.json") as f:
        card = json.load(f)
    assert card["pretrained"] == "declutter-camera" and card["checkpoint_epoch"] == 18
    assert card["trained_start_count"] == "depth_regions" and card["policy_view"]["obs_time"]
    assert [r["policy"] for r in _rows(tmp_path / "objects_revealed-declutter-camera" / "objects_revealed.csv")] \
        == ["trained", "trained"]


def test_objects_revealed_quick_noop(tmp_path, capsys):
    out = str(tmp_path / "rev")
    objects_revealed.main(["--quick", "--preset", "single", "--policies", "noop", "--scenes", "2", "--out", out])
    rows = _rows(os.path.join(out, "objects_revealed.csv"))
    assert [r["policy"] for r in rows] == ["noop", "noop"]
    for r in rows:
        assert int(r["revealed"]) == int(r["visible_end"]) - int(r["visible_start"])
        assert r["blowup"] == "False" and r["off_table"] == "0"
    # doing nothing for 4 steps reveals nothing: the objects rest where the reset put them
    assert all(int(r["revealed"]) == 0 for r in rows)
    text = open(os.path.join(out, "objects_revealed.md")).read()
    assert "| noop | +0.000 [+0.000, +0.000]" in text
    assert os.path.getsize(os.path.join(out, "objects_revealed.png")) > 5_000
    # --baselines: the same scenes' rows come back from the folder instead of being played again
    again = str(tmp_path / "again")
    capsys.readouterr()
    objects_revealed.main(["--quick", "--preset", "single", "--policies", "noop", "--scenes", "2",
                           "--baselines", out, "--out", again])
    assert _rows(os.path.join(again, "objects_revealed.csv")) == rows
    assert "noop: revealed" not in capsys.readouterr().err  # nothing was rolled out
    table = lambda d: [line for line in open(os.path.join(d, "objects_revealed.md")) if line.startswith("|")]
    assert table(again) == table(out)
    with open(os.path.join(again, "card.json")) as f:
        assert json.load(f)["baselines_from"] == out
    with pytest.raises(SystemExit) as e:  # other scenes: refused in one line
        objects_revealed.main(["--quick", "--preset", "single", "--policies", "noop", "--scenes", "3",
                               "--baselines", out, "--out", str(tmp_path / "other")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "played other scenes: its scenes is 2, this run's 3" in err, err
    with pytest.raises(SystemExit) as e:  # the same seeds split per batch are other scenes too
        objects_revealed.main(["--quick", "--preset", "single", "--policies", "noop", "--scenes", "2", "--batch", "1",
                               "--baselines", out, "--out", str(tmp_path / "other")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "its scene_batches is 1, this run's 2" in err, err
    with pytest.raises(SystemExit) as e:  # so are another root key's
        objects_revealed.main(["--quick", "--preset", "single", "--policies", "noop", "--scenes", "2", "--scene-key",
                               "0x7", "--baselines", out, "--out", str(tmp_path / "other")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"its held_out_key is {objects_revealed.HELD_OUT_KEY}, this run's 7" in err, err


@pytest.mark.slow
def test_a_cut_run_keeps_its_policies_and_parts_merge(tmp_path, monkeypatch, capsys):
    """objects_revealed rewrites its table after every policy, so a run stopped during its second policy keeps
    the first; bench/merge_revealed.py joins parts that played the same scenes and refuses one that did not."""
    import shutil
    from conftest import load_bench
    evaluate, played = objects_revealed.evaluate, []

    def cut_after_one(*args, **kw):
        if played:
            raise KeyboardInterrupt  # as a device call's timeout would stop it
        played.append(1)
        return evaluate(*args, **kw)
    monkeypatch.setattr(objects_revealed, "evaluate", cut_after_one)
    part = str(tmp_path / "part")
    with pytest.raises(KeyboardInterrupt):
        objects_revealed.main(["--quick", "--preset", "single", "--policies", "random", "noop", "--scenes", "2",
                               "--out", part])
    rows = _rows(os.path.join(part, "objects_revealed.csv"))
    assert [r["policy"] for r in rows] == ["random", "random"]
    assert "| random |" in open(os.path.join(part, "objects_revealed.md")).read()
    other = str(tmp_path / "other")  # the same scenes, as another call's policy would have played them
    shutil.copytree(part, other)
    with open(os.path.join(other, "objects_revealed.csv"), "w", newline="") as f:
        wr = csv.DictWriter(f, list(rows[0]))
        wr.writeheader()
        wr.writerows({**r, "policy": "noop", "visible_end": r["visible_start"], "revealed": 0} for r in rows)
    merge = load_bench("merge_revealed")
    merge.main([str(tmp_path / "merged"), part, other])
    merged = _rows(os.path.join(tmp_path, "merged", "objects_revealed.csv"))
    assert [r["policy"] for r in merged] == ["random", "random", "noop", "noop"]
    assert merged[:2] == rows and all(r["revealed"] == "0" for r in merged[2:])
    with open(os.path.join(other, "objects_revealed.csv"), "w", newline="") as f:
        wr = csv.DictWriter(f, list(rows[0]))
        wr.writeheader()
        wr.writerows({**r, "policy": "noop", "visible_start": int(r["visible_start"]) + 1} for r in rows)
    for parts, message in (([part, other], "started from other visible counts"), ([part, part], "in two parts")):
        with pytest.raises(SystemExit) as e:
            merge.main([str(tmp_path / "bad"), *parts])
        assert message in str(e.value)
    assert not os.path.exists(tmp_path / "bad")


@pytest.mark.slow
def test_baselines_play_the_same_episodes_without_ray_counts():
    """objects_revealed plays the baselines in an env without the per-step ray count, which they never read, and
    measures each batch's start once for all policies: the per-scene results are those of the env with it."""
    from mjx_declutter import config
    from mjx_declutter.env import DeclutterEnv
    from mjx_declutter.perception import Perception, PerceptionConfig
    rays, blind = (DeclutterEnv(config.preset("single", episode_length=4, ray_count=r), num_envs=2) for r in (6, 0))
    start, end = rollout.run_episode(rays, rollout.sweep_policy(rays), jax.random.PRNGKey(3), 2)
    start0, end0 = rollout.run_episode(blind, rollout.sweep_policy(blind), jax.random.PRNGKey(3), 2)
    np.testing.assert_array_equal(np.asarray(end.data.qpos), np.asarray(end0.data.qpos))
    assert not np.allclose(np.asarray(start.data.qpos), np.asarray(end.data.qpos))  # the sweep moved
    assert not np.array_equal(np.asarray(end.obs["observation"]), np.asarray(end0.obs["observation"]))  # counted
    perception = Perception(rays, PerceptionConfig(render_height=60, render_width=80))
    try:
        starts = {}
        want = objects_revealed.evaluate(rays, rollout.sweep_policy(rays), perception, 3, 2, 7)
        for _ in range(2):  # the first call fills `starts`, the second reads it
            got = objects_revealed.evaluate(blind, rollout.sweep_policy(blind), perception, 3, 2, 7, starts)
            for k in objects_revealed.COLUMNS:
                np.testing.assert_array_equal(got[k], want[k], err_msg=k)
        assert sorted(starts) == [0, 1]
    finally:
        perception.close()


def test_a_resumed_grids_rows_keep_the_variants_order():
    """train_variants reads the runs already at their --epochs before those trained now; the rows still come in the
    variants' order, then the seeds', with each run's epochs in theirs."""
    def run(label, seed, epochs):
        return [{"variant": label, "seed": seed, "epoch": e} for e in epochs]
    done = run("exp6", 0, [1, 2, 3]) + run("exp2", 1, [1, 2, 3])
    trained = run("exp2", 0, [1, 2, 3]) + run("exp1", 1, [2, 3]) + run("exp1", 0, [3])
    rows = common.in_order(done + trained, exp1_rewards.VARIANTS, seeds=2)
    assert [(r["variant"], r["seed"], r["epoch"]) for r in rows] == [
        ("exp1", 0, 3), ("exp1", 1, 2), ("exp1", 1, 3), ("exp2", 0, 1), ("exp2", 0, 2), ("exp2", 0, 3),
        ("exp2", 1, 1), ("exp2", 1, 2), ("exp2", 1, 3), ("exp6", 0, 1), ("exp6", 0, 2), ("exp6", 0, 3)]


def _logs_only(out, label, seed, returns):
    """A run held only as its metrics.jsonl, as a device call's archive brings it back."""
    d = os.path.join(out, "runs", label, f"seed{seed}")
    os.makedirs(d)
    with open(os.path.join(d, "metrics.jsonl"), "w") as f:
        f.writelines(json.dumps({"epoch": e, "perception/return": r}) + "\n" for e, r in enumerate(returns, 1))


def test_redraw_rebuilds_the_figures_from_logs_and_keeps_the_runs_card(tmp_path):
    out = str(tmp_path / "exp1")
    _logs_only(out, "exp6", 0, [1.0, 3.0, 5.0])
    _logs_only(out, "exp6", 1, [3.0, 5.0])  # stopped an epoch earlier: the summary covers the epochs both reached
    _logs_only(out, "exp1", 1, [0.0, 2.0])
    with open(os.path.join(out, "card.json"), "w") as f:
        json.dump({"device": "NVIDIA H100 80GB HBM3", "platform": "gpu", "jax": "0.11.2", "extra_flags": ["-x"],
                   "note": "cut by the call's limit", "summary": {"exp6": "stale"}}, f)
    argv = ["--seeds", "2", "--out", out, "--redraw"]
    rows = common.sweep("exp1_rewards", exp1_rewards.__doc__, "t", [], exp1_rewards.VARIANTS, argv=argv)
    assert [(r["variant"], r["seed"], r["epoch"]) for r in rows] == [
        ("exp1", 1, 1), ("exp1", 1, 2), ("exp6", 0, 1), ("exp6", 0, 2), ("exp6", 0, 3), ("exp6", 1, 1), ("exp6", 1, 2)]
    assert len(_rows(os.path.join(out, "exp1_rewards.csv"))) == 7
    assert os.path.getsize(os.path.join(out, "exp1_rewards.png")) > 10_000
    with open(os.path.join(out, "card.json")) as f:
        card = json.load(f)
    assert (card["device"], card["jax"], card["device_count"], card["extra_flags"]) == (
        "NVIDIA H100 80GB HBM3", "0.11.2", "not recorded", ["-x"]) and card["redrawn"] and card["cpu"] == "not recorded"
    assert card["note"] == "cut by the call's limit"
    assert card["summary"]["exp6"]["mean"] == [2.0, 4.0] and card["summary"]["exp6"]["cum_mean"] == [2.0, 6.0]
    assert card["summary"]["exp6"]["seeds"] == 2 and card["summary"]["exp1"]["seeds"] == 1


def test_a_run_held_only_as_its_logs_is_read_back_or_refused(tmp_path, capsys):
    """--resume reads a logs-only run back where it reached --epochs, and refuses one it would have to continue
    (nothing to continue it from); without --resume it is a run already there. Nothing trains in any case."""
    out = str(tmp_path / "exp1")
    _logs_only(out, "exp6", 0, [1.0, 3.0, 5.0])
    before = open(os.path.join(out, "runs", "exp6", "seed0", "metrics.jsonl")).read()
    argv = ["--quick", "--only", "exp6", "--out", out]
    rows = common.sweep("exp1_rewards", exp1_rewards.__doc__, "t", [], exp1_rewards.VARIANTS,
                        argv=argv + ["--resume", "--", "--epochs", "3"])
    assert [r["perception/return"] for r in rows] == [1.0, 3.0, 5.0]
    for extra, message in [(["--resume", "--", "--epochs", "4"], "holds the logs of 3 epochs but no checkpoint"),
                           (["--", "--epochs", "3"], "already holds a run; pass --resume")]:
        capsys.readouterr()
        with pytest.raises(SystemExit) as e:
            common.sweep("exp1_rewards", exp1_rewards.__doc__, "t", [], exp1_rewards.VARIANTS, argv=argv + extra)
        err = capsys.readouterr().err
        assert e.value.code == 2 and message in err and err.count("\n") == 1, err
    assert open(os.path.join(out, "runs", "exp6", "seed0", "metrics.jsonl")).read() == before
    assert sorted(os.listdir(os.path.join(out, "runs"))) == ["exp6"]
    assert os.listdir(os.path.join(out, "runs", "exp6")) == ["seed0"]


def test_ci95_is_students_t_interval_of_the_mean():
    from scipy import stats
    rng = np.random.default_rng(3)
    for n in (2, 3, 5, 8, 31):
        x = rng.normal(size=(n, 4))
        lo, hi = stats.t.interval(0.95, n - 1, loc=x.mean(0), scale=stats.sem(x, axis=0))
        np.testing.assert_allclose(common.ci95(x), (hi - lo) / 2, rtol=2e-3 if n < 31 else 3e-2)  # 31: the df-30 row
    assert np.isnan(common.ci95(np.ones((1, 3)))).all()  # one seed: no interval
    s = common.summarise([{"variant": "a", "seed": seed, "epoch": e, common.REWARD: float(seed + e)}
                          for seed in range(3) for e in range(1, 21)])["a"]
    assert s["final"] == pytest.approx(np.mean([seed + 19.5 for seed in range(3)]))  # the last 2 of 20 epochs
    assert s["final_ci95"] == pytest.approx(stats.t.ppf(0.975, 2) * 1.0 / np.sqrt(3), rel=1e-3)


def test_bootstrap_ci():
    mean, lo, hi = objects_revealed.bootstrap_ci([0, 1, 2, 3, 4, 5, 6, 7, 8, 9])
    assert mean == 4.5 and 2.5 < lo < 4.5 < hi < 6.5
    assert objects_revealed.bootstrap_ci([2, 2, 2]) == (2.0, 2.0, 2.0)


@pytest.mark.parametrize("script,argv,message", [
    ("exp1_rewards.py", ["--seeds", "0"], "--seeds must be >= 1"),
    ("exp1_rewards.py", ["--only", "exp9"], "invalid choice"),
    ("objects_revealed.py", ["--checkpoint", "/nonexistent/run"], "no such directory"),
    ("objects_revealed.py", ["--policies", "trained", "noop"], "needs --checkpoint"),
    ("objects_revealed.py", ["--scenes", "1"], "--scenes must be >= 2"),
])
def test_user_errors_are_one_line(tmp_path, script, argv, message):
    _assert_one_line_error(tmp_path, script, argv, message)


def test_bad_jobs_is_one_line_before_any_training(tmp_path):
    _assert_one_line_error(tmp_path, "exp1_rewards.py", ["--quick", "--jobs", "0"], "--jobs must be >= 1, got 0")
    assert not os.path.exists(tmp_path / "o")  # nothing trained, nothing written


def _assert_one_line_error(tmp_path, script, argv, message):
    env = {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu"}
    p = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", script), *argv, "--out",
                        str(tmp_path / "o")], capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    err = [line for line in p.stderr.splitlines() if "warp" not in line]
    assert p.returncode == 2 and len(err) == 1 and message in err[0] and "Traceback" not in p.stderr, p.stderr


def test_exp6_every_clutter_level_builds_its_scene():
    """Each level's objects fit its spawn area: the generator raises at build time, not at the level's turn."""
    from mjx_declutter.env import DeclutterEnv
    for n in exp6_static_counting.LEVELS:
        cfg = exp6_static_counting.clutter(n)
        assert cfg.n_objects == n and cfg.n_stacks == n // 4
        DeclutterEnv(cfg)


def test_exp5_static_quick_measures_the_same_episodes_at_each_scale(tmp_path):
    out = str(tmp_path / "exp5s")
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", "exp5_hed_scales.py"), "--static", "--quick",
                        "--out", out], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = _rows(os.path.join(out, "exp5_static.csv"))
    scales = _rows(os.path.join(out, "exp5_static_scales.csv"))
    assert [s["scale"] for s in scales] == ["60x80", "72x96"] and len(rows) == 2 * 3
    for s in scales:  # the table is the mean of the rows of its scale
        rs = [x for x in rows if x["scale"] == s["scale"]]
        gain = sum(int(x["contours_end"]) - int(x["contours_start"]) for x in rs) / len(rs)
        assert float(s["contour_gain"]) == pytest.approx(gain)
        assert float(s["hed_ms_per_image"]) > 0 and float(s["render_ms_per_image"]) > 0
    # The same episodes at both scales: the ground-truth visibility (area-scaled threshold) hardly depends on size.
    vis = {s["scale"]: [int(x["visible_end"]) for x in rows if x["scale"] == s["scale"]] for s in scales}
    assert sum(abs(a - b) for a, b in zip(vis["60x80"], vis["72x96"])) <= 1
    assert min(vis["60x80"]) > 0
    with open(os.path.join(out, "card.json")) as f:
        card = json.load(f)
    assert card["static"] is True and card["scenes"] == 3
    assert os.path.getsize(os.path.join(out, "exp5_static.png")) > 10_000


def test_objects_revealed_aim_needs_the_paired_ci_above_zero(tmp_path):
    """A hand-built case: 2.5x random by the means, but 3 more objects in 40 scenes is within the noise, so the
    aim is missed; 30 in 40 meets it. Beating the sweep needs its paired CI above 0 as well."""
    import argparse
    import numpy as np
    from mjx_declutter import config
    from mjx_declutter.env import DeclutterEnv
    env = DeclutterEnv(config.preset("single"))
    a = argparse.Namespace(preset="single", quick=True, checkpoint=None, baselines=None, batch=128,
                           scene_key=objects_revealed.HELD_OUT_KEY, epoch=None, pretrained=None)

    def verdict(trained, random, sweep, name):
        res = {}
        for k, rev in (("trained", trained), ("random", random), ("sweep", sweep)):
            z = np.zeros(len(rev), int)
            res[k] = {"visible_start": z + 3, "visible_end": 3 + np.asarray(rev), "contours_start": z,
                      "contours_end": z, "blowup": z.astype(bool), "off_table": z}
        objects_revealed.report(str(tmp_path / name), res, a, len(trained), (60, 80), env)
        with open(tmp_path / name / "card.json") as f:
            return json.load(f)["verdict"]

    near = verdict([1] * 5 + [0] * 35, [1] * 2 + [0] * 38, [1] * 4 + [0] * 36, "near")
    assert near["trained_over_random"] == pytest.approx(2.5) and not near["aim_2x_random"]
    assert not near["aim_beats_sweep"]  # ahead of the sweep by one scene in 40: a CI from 0
    clear = verdict([1] * 30 + [0] * 10, [1] * 2 + [0] * 38, [1] * 10 + [0] * 30, "clear")
    assert clear["aim_2x_random"] and clear["aim_beats_sweep"]


@pytest.mark.parametrize("argv, message", [
    (["exp6_static_counting.py", "--jobs", "2"], "unrecognized arguments: --jobs 2"),
    (["exp6_static_counting.py", "--", "--epochs", "2"], "trains nothing"),
    (["exp5_hed_scales.py", "--static", "--seeds", "2"], "unrecognized arguments: --seeds 2"),
])
def test_scripts_that_train_nothing_refuse_train_flags(argv, message):
    r = subprocess.run([sys.executable, os.path.join(ROOT, "experiments", argv[0]), *argv[1:]], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and message in r.stderr and "Traceback" not in r.stderr


def test_exp5_per_scale_says_how_many_epochs_each_scale_reached(tmp_path):
    """The scales reach different epochs in the same time, so each row of exp5_scales.csv carries its count,
    averages its own epochs, and compares the return over the epochs every scale reached. Its costs leave out
    epoch 1 (the HED compile) where it has later epochs."""
    import exp5_hed_scales
    base = {c: 0.0 for c in exp5_hed_scales.COLUMNS}
    rows = [{**base, "variant": "60x80", "seed": 0, "epoch": e, "perception/return": r, "perception/hed_s": h}
            for e, r, h in ((1, 2.0, 10.0), (2, 4.0, 1.0), (3, 9.0, 3.0))]
    rows.append({**base, "variant": "72x96", "seed": 0, "epoch": 1, "perception/return": 5.0, "perception/hed_s": 7.0})
    exp5_hed_scales.per_scale(common.Args(False, str(tmp_path), 1, (), [], "exp5", 1), rows)
    with open(tmp_path / "exp5_scales.csv") as f:
        table = {r["scale"]: r for r in csv.DictReader(f)}
    assert {s: int(t["epochs"]) for s, t in table.items()} == {"60x80": 3, "72x96": 1}
    assert float(table["60x80"]["perception/return"]) == pytest.approx(5.0)  # (2 + 4 + 9) / 3
    assert {s: float(t["return_common"]) for s, t in table.items()} == {"60x80": 2.0, "72x96": 5.0}  # epoch 1
    assert {s: float(t["perception/hed_s"]) for s, t in table.items()} == {"60x80": 2.0, "72x96": 7.0}
    assert {s: int(t["cost_from_epoch"]) for s, t in table.items()} == {"60x80": 2, "72x96": 1}
    assert (tmp_path / "exp5_scales.png").stat().st_size > 0
