"""The learner benchmarks (push_to_success, train_throughput, scaling) share job.bench_configs: every flag of
the train command plus their own, and a bad flag is one line on stderr and exit 2, before anything compiles."""
import pytest

from conftest import load_bench
from mjx_declutter import job, rollout

@pytest.mark.parametrize("name, argv, message", [
    ("push_to_success", ["--num-envs", "0"], "push_to_success: error: --num-envs must be > 0, got 0"),
    ("train_throughput", ["--task", "lift"], "train_throughput: error: argument --task: invalid choice: 'lift'"),
    ("train_throughput", ["--preset", "single"], "train_throughput: error: --task 'push' needs --n-objects == 1"),
    ("scaling", ["--devices-list", "9999"], "scaling: error: --devices-list 9999:"),
    ("clone_gap", ["--checkpoint", "/nonexistent/run"], "clone_gap: error: --checkpoint /nonexistent/run: no such"),
    ("clone_gap", ["--checkpoint", "/tmp", "--scenes", "0"], "clone_gap: error: --scenes must be >= 1, got 0"),
    ("sb3_peer", ["--target", "2"], "sb3_peer: error: --target must be in (0, 1], got 2.0"),
    ("sb3_peer", ["--only", "sb4"], "sb3_peer: error: --only must be ours or sb3, got 'sb4'"),
])
def test_bad_flag_is_one_line(name, argv, message, capsys):
    main = load_bench(name).main
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and err[0].startswith(message), err


def test_bench_configs_takes_train_flags():
    bench_cls = load_bench("push_to_success").Bench
    env_cfg, cfg, bench = job.bench_configs("b", "d", bench_cls, ["--num-envs", "3", "--replay-k", "2",
                                                                    "--target", "0.5", "--episode-length", "7"])
    assert env_cfg.task == "push" and env_cfg.preset == "push" and env_cfg.episode_length == 7
    assert cfg.num_envs == 3 and cfg.replay_k == 2 and bench.target == 0.5
    env_cfg, _, _ = job.bench_configs("b", "d", bench_cls, ["--task", "reach"])
    assert env_cfg.task == "reach" and env_cfg.n_objects == 0


def test_determinism_compare_by_hand():
    """bench/determinism.py's per-metric differences on two hand-written logs: timings ignored, NaN = NaN."""
    det = load_bench("determinism")
    a = [{"epoch": 1, "q_mean": -2.0, "epoch_s": 3.0, "x": float("nan")}, {"epoch": 2, "q_mean": -4.0, "epoch_s": 1.0}]
    b = [{"epoch": 1, "q_mean": -2.5, "epoch_s": 9.0, "x": float("nan")}, {"epoch": 2, "q_mean": -4.0, "epoch_s": 2.0}]
    d = det.compare(a, b)
    assert "epoch_s" not in d
    assert d["epoch"] == {"abs": 0.0, "rel": 0.0} and d["x"] == {"abs": 0.0, "rel": 0.0}
    assert d["q_mean"] == {"abs": 0.5, "rel": 0.2}  # |−2 − (−2.5)| / 2.5
    assert det.compare([{"y": 1.0}], [{"y": float("nan")}])["y"]["abs"] == float("inf")  # NaN in one run only


def test_determinism_refuses_a_used_workdir(tmp_path, capsys):
    det = load_bench("determinism")
    (tmp_path / "old.txt").write_text("keep")
    with pytest.raises(SystemExit) as e:
        det.main(["--workdir", str(tmp_path)])
    assert e.value.code == 2 and "is not empty" in capsys.readouterr().err
    assert (tmp_path / "old.txt").read_text() == "keep"


def test_clone_gap_measures_against_the_sweep():
    """A policy that never moves: on the sweep's states its gap is the sweep's own |action|, and driving itself the
    gripper stays where it started while the sweep's moves."""
    import jax
    import numpy as np
    from mjx_declutter import config
    from mjx_declutter.env import DeclutterEnv
    env = DeclutterEnv(config.preset("single", episode_length=4))
    res = load_bench("clone_gap").measure(env, rollout.noop_policy(env), rollout.sweep_policy(env), 2,
                                          jax.random.PRNGKey(0))
    np.testing.assert_allclose(res["sweep"]["gap"], res["sweep"]["sweep"], atol=1e-6)
    np.testing.assert_array_equal(res["sweep"]["policy"], 0.0)
    z = res["policy"]["grip_z"]
    assert np.ptp(z) < 1e-3 and np.ptp(res["sweep"]["grip_z"]) > 0.01, (z, res["sweep"]["grip_z"])


def test_the_sb3_peer_without_its_extra_names_it(capsys):
    """bench/sb3_peer.py on an install without the [peers] extra (CI's): one line naming the extra, exit 2."""
    import importlib.util
    if importlib.util.find_spec("stable_baselines3") is not None:
        pytest.skip("stable-baselines3 is installed here")
    with pytest.raises(SystemExit) as e:
        load_bench("sb3_peer").main(["--max-minutes", "0.01", "--out", "/nonexistent/peer.json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and err == ["sb3_peer: error: the SB3 peer needs stable_baselines3, which is not "
                                         "installed: pip install -e '.[peers]'"], err


def _revealed_folder(path, card, policies):
    """An objects_revealed.py output folder written by hand: card.json and one CSV row per policy and scene."""
    import csv
    import json
    path.mkdir()
    (path / "card.json").write_text(json.dumps(card))
    with open(path / "objects_revealed.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["policy", "scene", "visible_start", "visible_end", "revealed", "contours_start", "contours_end",
                    "blowup", "off_table"])
        for name, (start, end) in policies.items():
            for i, (a, b) in enumerate(zip(start, end)):
                w.writerow([name, i, a, b, b - a, 5, 5, False, 0])


def test_revealed_over_seeds_by_hand(tmp_path, capsys):
    """bench/revealed_seeds.py on two hand-written seeds of three scenes: per-seed means, the mean over seeds with
    Student's t interval (t = 12.706 at one degree of freedom), worked out by hand; other scenes are refused."""
    import json
    seeds = load_bench("revealed_seeds")
    card = {"scenes": 3, "scene_batches": 1, "preset": "multi", "episode_length": 50, "render": [240, 320],
            "held_out_key": 7}
    start, sweep, rand = [8, 9, 9], [9, 10, 9], [8, 9, 9]  # the baselines reveal +1, +1, 0 and nothing
    _revealed_folder(tmp_path / "s0", card, {"trained": (start, [9, 9, 11]), "random": (start, rand),
                                             "sweep": (start, sweep)})
    _revealed_folder(tmp_path / "s1", card, {"trained": (start, [8, 9, 10]), "random": (start, rand),
                                             "sweep": (start, sweep)})
    out = str(tmp_path / "seeds")
    seeds.main([out, str(tmp_path / "s0"), str(tmp_path / "s1")])
    s = json.load(open(out + ".json"))
    assert s["per_seed"]["trained"] == pytest.approx([1.0, 1 / 3])
    assert s["per_seed"]["trained - sweep"] == pytest.approx([1 / 3, -1 / 3])
    assert s["baselines"] == pytest.approx({"random": 0.0, "sweep": 2 / 3})
    o = s["over_seeds"]
    assert o["trained"]["mean"] == pytest.approx(2 / 3) and o["trained - sweep"]["mean"] == pytest.approx(0.0)
    assert o["trained"]["ci95"] == pytest.approx(12.706 * (2 / 3) / 2)  # t * sd / sqrt(2), sd = (2/3) / sqrt(2)
    assert "| **mean** | **+0.667** [-3.569, +4.902]" in open(out + ".md").read()
    _revealed_folder(tmp_path / "other", {**card, "held_out_key": 8},
                     {"trained": (start, start), "random": (start, rand)})
    _revealed_folder(tmp_path / "drift", card, {"trained": (start, start), "random": (start, sweep)})
    for folder, message in (("other", "played other scenes: its held_out_key is 8"),
                            ("drift", "its random baseline differs")):
        with pytest.raises(SystemExit) as e:
            seeds.main([str(tmp_path / "bad"), str(tmp_path / "s0"), str(tmp_path / folder)])
        err = capsys.readouterr().err.strip().splitlines()
        assert e.value.code == 2 and len(err) == 1 and message in err[0], err
    assert not list(tmp_path.glob("bad*"))
