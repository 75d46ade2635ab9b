"""`train --seeds K`: K learners in one compiled program, each with its own logdir (runner.run_dirs), checked against
one-run programs of the same seeds through the command line: logs, checkpoints, resume, and the refusals.

Every run here shares one tiny reach configuration, so that after the first compile the others load JAX's
persistent compilation cache (tests/conftest.py).
"""
import json
import os

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from mjx_declutter import checkpoint, train

TINY = ("--task reach --num-envs 2 --episode-length 5 --n-cycles 2 --n-batches 2 --n-test 1 --hidden 16 "
        "--layers 1 --batch-size 8 --buffer-size 1000 --keep-checkpoints 3 --no-progress").split()
TIMING = ("env_steps_per_s", "updates_per_s", "epoch_s", "compile_s", "seed", "runs")


def _lines(logdir):
    with open(os.path.join(logdir, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f]


def _same_lines(a, b):
    """Equal JSONL records but for the timings and the program's own fields, to 1e-5."""
    assert [r["epoch"] for r in a] == [r["epoch"] for r in b]
    for ra, rb in zip(a, b):
        keys = set(ra) - set(TIMING)
        assert keys == set(rb) - set(TIMING)
        for k in keys:
            np.testing.assert_allclose(ra[k], rb[k], rtol=1e-5, atol=1e-5, err_msg=f"epoch {ra['epoch']} {k}")


def _params(logdir, epoch):
    with checkpoint.manager(str(logdir), 1, read_only=True) as mngr:
        state = mngr.restore(epoch, args=ocp.args.Composite(state=ocp.args.StandardRestore()))["state"]
    return jax.tree.leaves((state["actor_params"], state["critic_params"]))


@pytest.fixture(scope="module")
def programs(tmp_path_factory):
    """A 3-run program of seeds 4..6 for 2 epochs, and one-run programs of seeds 4 and 6 for 3 epochs."""
    root = tmp_path_factory.mktemp("multi")
    train.command([*TINY, "--epochs", "2", "--seed", "4", "--seeds", "3", "--logdir", str(root / "many")])
    for seed in (4, 6):
        train.command([*TINY, "--epochs", "3", "--seed", str(seed), "--logdir", str(root / f"one{seed}")])
    return root


def test_each_run_of_a_program_equals_a_one_run_program_of_its_seed(programs):
    many = programs / "many"
    assert sorted(os.listdir(many)) == ["seed4", "seed5", "seed6"]
    for seed in (4, 6):
        run = many / f"seed{seed}"
        lines = _lines(run)
        assert [r["seed"] for r in lines] == [seed, seed] and lines[0]["runs"] == 3
        _same_lines(lines, _lines(programs / f"one{seed}")[:2])
        for a, b in zip(_params(run, 2), _params(programs / f"one{seed}", 2)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
        saved = json.loads(open(run / "checkpoints" / "2" / "config" / "metadata").read())
        assert saved["train"]["seed"] == seed and saved["program"] == {"runs": 3, "run": seed - 4}
    # the runs are independent learners, not copies
    assert _lines(many / "seed4")[-1]["critic_loss"] != _lines(many / "seed5")[-1]["critic_loss"]


def test_a_program_resumes_each_run_from_its_own_checkpoint(programs):
    many = str(programs / "many")
    train.command([*TINY, "--epochs", "3", "--seed", "4", "--seeds", "3", "--logdir", many, "--resume"])
    for seed in (4, 6):
        _same_lines(_lines(os.path.join(many, f"seed{seed}")), _lines(programs / f"one{seed}"))


def test_runs_a_step_apart_resume_together_from_the_step_all_hold(programs, tmp_path, capsys):
    """A kill between two runs' saves leaves one a step ahead: its later steps are set aside, all runs resume from
    the step they share, and their logs end up equal to one-run programs' (the log line past it moved aside)."""
    import shutil
    many = tmp_path / "many"
    shutil.copytree(programs / "many", many)
    checkpoint.set_aside(str(many / "seed6"), 1)  # seed6 at epoch 1; seeds 4 and 5 at epoch 3 (after the resume)
    capsys.readouterr()
    train.command([*TINY, "--epochs", "3", "--seed", "4", "--seeds", "3", "--logdir", str(many), "--resume"])
    err = capsys.readouterr().err
    assert "seed4: its steps after epoch 1, the newest all 3 runs checkpointed, are set aside" in err, err
    for seed in (4, 6):
        _same_lines(_lines(many / f"seed{seed}"), _lines(programs / f"one{seed}"))
        assert checkpoint.saved_epochs(str(many / f"seed{seed}")) == [1, 2, 3]
    assert sorted(os.listdir(many / "seed4" / checkpoint.ASIDE)) == [
        "checkpoints-2", "checkpoints-3", "policy-2", "policy-3"]


def test_a_run_of_a_program_resumes_alone_as_a_one_run_logdir(programs, tmp_path):
    import shutil
    run = tmp_path / "seed6"
    shutil.copytree(programs / "many" / "seed6", run)
    checkpoint.set_aside(str(run), 2)
    train.command([*TINY, "--epochs", "3", "--logdir", str(run), "--resume"])  # its seed comes from its checkpoint
    _same_lines(_lines(run), _lines(programs / "one6"))


def test_a_fine_tuning_stage_of_a_program_starts_each_run_from_its_seed_in_the_source(programs, tmp_path):
    """`--init-from MANY --seeds 3`: run i of the new program starts from the source program's run of the same seed;
    its run of seed 6 equals a one-run stage --init-from that run's folder, and its saved config names that run."""
    import shutil
    source = tmp_path / "many"
    shutil.copytree(programs / "many", source)
    epochs = str(checkpoint.latest_epoch(str(source / "seed4")) + 1)
    stage = [*TINY, "--epochs", epochs, "--action-l2", "0.5"]
    train.command([*stage, "--seed", "4", "--seeds", "3", "--init-from", str(source), "--logdir", str(tmp_path / "ft")])
    train.command([*stage, "--init-from", str(source / "seed6"), "--logdir", str(tmp_path / "ft6")])
    _same_lines(_lines(tmp_path / "ft" / "seed6"), _lines(tmp_path / "ft6"))
    saved = json.loads(open(tmp_path / "ft" / "seed6" / "checkpoints" / epochs / "config" / "metadata").read())
    assert saved["init_from"][-1]["logdir"] == str(source / "seed6") and saved["train"]["action_l2"] == 0.5


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "0"], "--seeds must be >= 1, got 0"),
    (["--seeds", "2", "--init-from", "runs/x"], "--init-from runs/x: no checkpoint in runs/x/seed0/checkpoints"),
    (["--count-every", "episode", "--measure", "step"], "--measure step is the epoch-end loop's: it needs "
                                                        "--count-every epoch"),
    (["--count-every", "episode", "--demo-episodes", "2"], "--demo-episodes 2 is the epoch-end loop's: it needs "
                                                           "--count-every epoch"),
])
def test_bad_seeds_flags_are_refused_in_one_line(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train.main([*TINY, *argv, "--logdir", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and message in err, err


def test_resume_with_more_seeds_than_the_program_ran_names_the_missing_run(programs, capsys):
    many = str(programs / "many")
    with pytest.raises(SystemExit) as e:
        train.main([*TINY, "--epochs", "5", "--seed", "4", "--seeds", "4", "--logdir", many, "--resume"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and f"no checkpoint in {many}/seed7/checkpoints" in err, err
    with pytest.raises(SystemExit):
        train.main([*TINY, "--epochs", "5", "--seeds", "3", "--logdir", many, "--resume"])  # seeds 0..2
    err = capsys.readouterr().err
    assert f"no checkpoint in {many}/seed0/checkpoints ({many} holds seed4, seed5, seed6: --seed names the first)" \
        in err, err


def test_a_vary_program_plays_each_value_as_a_one_run_program_of_it(programs, tmp_path, capsys):
    """`--vary her=future,random --seeds 2`: four runs in one program, LOGDIR/<value>/seed<N>; the future run of
    seed 4 equals the fixture's one-run program of seed 4 (future is the default), and the random run of seed 5 a
    one-run program of --her random --seed 5, to 1e-5 on the logs and the parameters."""
    vary = tmp_path / "vary"
    train.command([*TINY, "--epochs", "2", "--seed", "4", "--seeds", "2", "--vary", "her=future,random",
                   "--logdir", str(vary)])
    assert sorted(os.listdir(vary)) == ["future", "random"] and sorted(os.listdir(vary / "random")) == [
        "seed4", "seed5"]
    train.command([*TINY, "--epochs", "2", "--seed", "5", "--her", "random", "--logdir", str(tmp_path / "one")])
    for run, ref in ((vary / "future" / "seed4", programs / "one4"), (vary / "random" / "seed5", tmp_path / "one")):
        lines = _lines(run)
        assert lines[0]["runs"] == 4
        _same_lines(lines, _lines(ref)[:2])
        for a, b in zip(_params(run, 2), _params(ref, 2)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    saved = json.loads(open(vary / "random" / "seed5" / "checkpoints" / "2" / "config" / "metadata").read())
    assert (saved["train"]["her"], saved["train"]["seed"]) == ("random", 5)
    assert saved["program"] == {"runs": 4, "run": 3, "vary": "her=future,random"}
    # the strategies differ in what they learn from, not only in name
    assert _lines(vary / "future" / "seed5")[-1]["critic_loss"] != _lines(vary / "random" / "seed5")[-1][
        "critic_loss"]
    train.command([*TINY, "--epochs", "3", "--seed", "4", "--seeds", "2", "--vary", "her=future,random",
                   "--logdir", str(vary), "--resume"])  # each value's runs from their own checkpoints
    _same_lines(_lines(vary / "future" / "seed4"), _lines(programs / "one4"))
    with pytest.raises(SystemExit) as e:  # a resume that forgets --vary is told what the logdir holds
        train.main([*TINY, "--epochs", "4", "--logdir", str(vary), "--resume"])
    assert e.value.code == 2 and "(it holds the runs of a --vary program, of values future, random: pass its " \
        "--vary and --seeds)" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--vary", "noise=gaussian,none"], "--vary must be FIELD=V1,V2,... with FIELD one of 'her', 'replay_k'"),
    (["--vary", "her=future"], "--vary 'her=future': needs two or more different values"),
    (["--vary", "her=future,later"], "--vary 'her=future,later': 'later' is not one of 'future', 'episode'"),
    (["--vary", "noise_eps=0.1,lots"], "--vary 'noise_eps=0.1,lots': the values must be floats"),
    (["--vary", "noise_eps=0.1,-1"], "--noise-eps must be >= 0, got -1.0"),
    (["--her", "final", "--vary", "her=future,random"], "--her and --vary her=future,random both set it: pass one"),
    (["--vary", "her=future,random", "--init-from", "runs/x"], "--vary starts new runs: --init-from takes one"),
])
def test_bad_vary_flags_are_refused_in_one_line(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train.main([*TINY, *argv, "--logdir", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and message in err, err
    assert not os.path.exists(tmp_path / "x")


# test_perception's end-to-end flags (so the one-run epoch comes from the disk cache), counting the depth regions
DECLUTTER = ("--episode-length 4 --num-envs 2 --n-cycles 1 --n-batches 1 --layers 1 --hidden 16 --batch-size 8 "
             "--buffer-size 64 --render-height 60 --render-width 80 --no-progress --count-source depth_regions "
             "--perceived-episodes 2 --demo-episodes 1").split()


@pytest.mark.slow
def test_the_epoch_end_loop_of_a_program_plays_each_run_as_a_one_run_program(tmp_path):
    """A declutter program of 2 runs, whose perception loop (runs=2) plays both runs' measured episodes at once (one
    render, HED and count batch of both runs' envs): each run's log, with its perception/* metrics, and its
    params after the second epoch (which learns from the measured episodes) equal a one-run program's."""
    train.command([*DECLUTTER, "--epochs", "2", "--seed", "3", "--seeds", "2", "--logdir", str(tmp_path / "many")])
    for seed in (4,):  # run 1 of the program: its slice of every batch
        one = tmp_path / f"one{seed}"
        train.command([*DECLUTTER, "--epochs", "2", "--seed", str(seed), "--logdir", str(one)])
        lines, ref = _lines(tmp_path / "many" / f"seed{seed}"), _lines(one)
        timing = lambda k: k.endswith(("_s", "_share")) or k in TIMING
        assert {k for k in ref[-1] if k.startswith("perception/depth_regions")} and ref[-1]["perception/demo/return"]
        _same_lines([{k: v for k, v in r.items() if not timing(k)} for r in lines],
                    [{k: v for k, v in r.items() if not timing(k)} for r in ref])
        for a, b in zip(_params(tmp_path / "many" / f"seed{seed}", 2), _params(one, 2)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    assert _lines(tmp_path / "many" / "seed3")[-1] != _lines(tmp_path / "many" / "seed4")[-1]
