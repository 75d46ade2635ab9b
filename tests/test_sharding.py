"""Data parallelism (sharding.py): the replay layout by hand, then 4-device vs 1-device training, and two processes.

The four-device checks need ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` before JAX starts, and the
other test modules must keep their one device, so they run in one subprocess: this file run as a script,
``python tests/test_sharding.py OUT``, trains the ``reach`` task with one scene per device and the toy env of
test_ddpg.py on meshes of 1 and 4 CPU devices, writes and resumes checkpoints across the two, and saves what the
tests below assert on in OUT. ``--process`` runs one of two jax.distributed processes of 2 CPU devices each.

Tolerance: 4 devices split the loss, normaliser and metric sums over devices, so they add in another order;
everything else (env resets, actions, replay draws, buffer contents) is the same computation. Measured (CPU,
jax 0.10.2): epoch metrics (losses, Q means, returns) differ by ≤ 7.1e-7 on reach and ≤ 3.6e-7 on the toy env;
the tests allow ``ATOL`` = 1e-5 (``RTOL`` 1e-4), and ask equality of counts, ``valid``, ``insert_at``, keys and
success rates. A wrong minibatch, per-device normaliser statistics or misplaced episodes move the losses by
~1e-2. The training state (params, Adam moments, normalisers, stored episodes) differs by ≤ 5.1e-6 on reach and
≤ 6.1e-5 on the toy env (the normaliser's m2, a large sum; relative 1e-6). Adam can turn a rounding-level
gradient of a near-zero weight into a ±lr step (4.5e-4 was seen on a longer reach config), so the state bound
is one such step: ``STATE_ATOL`` = 1e-3, with ``STATE_RTOL`` = 1e-4 for the large sums.
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ATOL, RTOL = 1e-5, 1e-4  # epoch metrics
STATE_ATOL, STATE_RTOL = 1e-3, 1e-4  # params, optimiser states, normalisers, stored episodes
# reach: 4 scenes (one per device on 4), 3-step episodes, an 8-episode buffer that the second epoch fills.
# MJX under vmap is slow on XLA:CPU (~1 s per batched step here), so the real env runs 2 short epochs ...
REACH = ("--task reach --episode-length 3 --num-envs 4 --n-cycles 1 --n-batches 4 --batch-size 16 --layers 1 "
         "--hidden 16 --buffer-size 24 --n-test 1 --epochs 2").split()
# ... and the toy point-mass env of test_ddpg.py (pure jnp, fast) runs 3 longer ones, with a buffer that wraps
# (5 inserts of 8 episodes), and the checkpoint round trips.
TOY = dict(num_envs=8, n_cycles=3, n_batches=5, batch_size=64, layers=1, hidden=32, buffer_size=400, epochs=3)
STATE = ("actor_params", "critic_params", "target_actor_params", "target_critic_params", "actor_opt_state",
         "critic_opt_state", "obs_norm", "goal_norm")
TIMING = ("env_steps_per_s", "updates_per_s", "epoch_s", "compile_s")


def _record_key(rec: dict, k: str) -> str:
    """The name runner.epoch_record logs an epoch metric under."""
    return k if k in rec or k.startswith("train/") else f"test/{k}"


# ------------------------------------------------------------------ the replay layout (one device is enough)
def test_layout_keeps_each_devices_envs_in_its_block():
    from mjx_declutter.replay import Layout
    lay, capacity = Layout(shards=4, insert_size=8), 32
    logical = np.arange(capacity)
    slots = np.asarray(lay.physical(logical, capacity))
    assert sorted(slots) == list(logical)                                       # a permutation
    env = logical % 8
    np.testing.assert_array_equal(slots // (capacity // 4), env // 2)            # env e's slot is on device e // 2
    placed = np.asarray(lay.from_logical(logical))
    np.testing.assert_array_equal(placed[slots], logical)                       # physical() agrees with the arrays
    np.testing.assert_array_equal(lay.to_logical(placed), logical)
    assert Layout().physical(7, capacity) == 7                                  # one device: insertion order


def test_insert_and_sample_do_not_depend_on_the_layout():
    import jax
    import jax.numpy as jnp
    from mjx_declutter import replay

    n, horizon, capacity = 8, 3, 16
    lay = replay.Layout(4, n)
    key = jax.random.PRNGKey(0)
    example = replay.Episodes(obs=jnp.zeros((1, horizon + 1, 2)), ag=jnp.zeros((1, horizon + 1, 2)),
                              g=jnp.zeros((1, horizon, 2)), u=jnp.zeros((1, horizon, 1)),
                              info={"x": jnp.zeros((1, horizon))})
    flat, split = replay.init(capacity, example, key), replay.init(capacity, example, key)
    for i in range(3):  # the third insert wraps around
        k = jax.random.split(jax.random.fold_in(key, i), 5)
        eps = replay.Episodes(obs=jax.random.normal(k[0], (n, horizon + 1, 2)),
                              ag=jax.random.normal(k[1], (n, horizon + 1, 2)),
                              g=jax.random.normal(k[2], (n, horizon, 2)), u=jax.random.normal(k[3], (n, horizon, 1)),
                              info={"x": jax.random.normal(k[4], (n, horizon))})
        blowup = jnp.zeros((n, horizon), bool).at[i].set(True)
        flat, split = replay.insert(flat, eps, blowup), replay.insert(split, eps, blowup, lay)
    assert not np.array_equal(flat.episodes.obs, split.episodes.obs)           # the slots do differ ...
    for a, b in zip(jax.tree.leaves(flat.episodes), jax.tree.leaves(split.episodes)):
        np.testing.assert_array_equal(a, lay.to_logical(b))                     # ... by the layout's permutation
    np.testing.assert_array_equal(flat.valid, split.valid)
    reward = lambda ag, g, info: -jnp.linalg.norm(ag - g, axis=-1) + info["x"]
    for strategy in replay.STRATEGIES:
        _, a = replay.sample(flat, 64, strategy, 4, reward)
        _, b = replay.sample(split, 64, strategy, 4, reward, lay)
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
            np.testing.assert_array_equal(x, y)                                # the same minibatch, bit for bit


def test_num_envs_must_divide_over_devices():
    from mjx_declutter import sharding
    sharding.check_divisible(8, 256, 4)
    with pytest.raises(ValueError, match=r"^--num-envs 6 must be divisible by the device count 4"):
        sharding.check_divisible(6, 256, 4)
    with pytest.raises(ValueError, match=r"^--batch-size 100 must be divisible by the device count 8"):
        sharding.check_divisible(64, 100, 8)


# ------------------------------------------------------------------ 4 CPU devices, in a subprocess
@pytest.fixture(scope="module")
def four(tmp_path_factory):
    out = tmp_path_factory.mktemp("sharding")
    env = {**os.environ, "PYTHONPATH": os.path.dirname(os.path.dirname(os.path.abspath(__file__)))}
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, __file__, str(out)], env=env, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    with open(out / "results.json") as f:
        res = json.load(f)
    return res, dict(np.load(out / "arrays.npz"))


@pytest.mark.parametrize("case, epochs, cycles, envs, horizon, capacity", [
    ("reach", 2, 1, 4, 3, 8), ("toy", 3, 3, 8, 10, 40)])
def test_four_devices_match_one_device(four, case, epochs, cycles, envs, horizon, capacity):
    res, arr = four
    assert res["devices"] == 4
    m1, m4 = res["metrics"][case]["1"], res["metrics"][case]["4"]
    assert len(m1) == len(m4) == epochs
    for a, b in zip(m1, m4):
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_allclose(b[k], a[k], rtol=RTOL, atol=ATOL, err_msg=k)
        assert a["success_rate"] == b["success_rate"] and a["train/success_rate"] == b["train/success_rate"]
    assert m1[-1]["critic_loss"] != m1[0]["critic_loss"]                          # it did train
    names = [k[len(case) + 3:] for k in arr if k.startswith(f"{case}/1/")]
    for part in ("actor_params", "critic_opt_state", "obs_norm", "goal_norm", "replay/episodes/obs"):
        assert any(n.startswith(part) for n in names), part
    for name in names:
        a, b = arr[f"{case}/1/{name}"], arr[f"{case}/4/{name}"]
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(b, a, rtol=STATE_RTOL, atol=STATE_ATOL, err_msg=name)
        else:  # counts, valid, insert_at, keys: equal
            np.testing.assert_array_equal(b, a, err_msg=name)
    # the normalisers saw every env of every device
    for norm in ("obs_norm", "goal_norm"):
        assert float(arr[f"{case}/4/{norm}/count"]) == epochs * cycles * envs * horizon
    assert int(arr[f"{case}/4/replay/insert_at"]) == (epochs * cycles * envs) % capacity


def test_env_state_and_buffer_are_sharded(four):
    res, arr = four
    sh = res["shardings"]
    for name in ("env_state", "replay_obs", "replay_u", "replay_valid", "actor_params"):
        assert name in sh, name
    for name in ("env_state", "replay_obs", "replay_u"):
        assert sh[name]["spec"] == ["data"], (name, sh[name])
        assert sh[name]["devices"] == 4 and not sh[name]["replicated"], (name, sh[name])
    assert [s[0] for s in sh["env_state"]["shard_shapes"]] == [1, 1, 1, 1]       # one scene per device
    assert [s[0] for s in sh["replay_obs"]["shard_shapes"]] == [2, 2, 2, 2]      # 8 episodes / 4 devices
    for name in ("replay_valid", "actor_params"):
        assert sh[name]["replicated"] and sh[name]["spec"] == [], (name, sh[name])
    # device d's block of the buffer holds the episodes of the scene it stepped (env d), in insertion order:
    # compare with the one-device buffer, whose slot j*4 + e holds insert j's env e
    flat = arr["reach/1/replay/episodes/obs"]
    assert flat.shape[0] == 8 and not np.allclose(flat[0], flat[1])
    for d in range(4):
        np.testing.assert_allclose(arr[f"reach/4/obs_shard{d}"], flat[d::4], rtol=STATE_RTOL, atol=STATE_ATOL)


@pytest.mark.parametrize("written, resumed", [("4", "1"), ("1", "4")])
def test_checkpoints_resume_across_device_counts(four, written, resumed):
    res, _ = four
    m1, m4 = res["metrics"]["toy"]["1"], res["metrics"]["toy"]["4"]
    first, rest = res["runs"][f"{written}to{resumed}"]
    assert res["saved_shards"][f"{written}to{resumed}"] == int(written)
    assert [r["epoch"] for r in first] == [1] and [r["epoch"] for r in rest] == [2, 3]
    ref = m1 if written == "1" else m4
    for k in ref[0]:  # the run's first epoch is the reference run's, exactly (same program, same devices)
        assert first[0][_record_key(first[0], k)] == ref[0][k], k
    for rec, a, b in zip(rest, m1[1:], m4[1:]):  # resumed on the other device count: it goes on like both
        for k in a:
            np.testing.assert_allclose(rec[_record_key(rec, k)], a[k], rtol=RTOL, atol=ATOL, err_msg=k)
            np.testing.assert_allclose(rec[_record_key(rec, k)], b[k], rtol=RTOL, atol=ATOL, err_msg=k)
    assert rest[-1]["critic_loss"] != first[0]["critic_loss"]


def test_cli_refuses_num_envs_not_divisible_by_devices(four):
    res, _ = four
    assert res["cli"]["code"] == 2
    err = res["cli"]["stderr"]
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("mjx_declutter.train: error: --num-envs 6 must be divisible by the device count 4"), err


# ------------------------------------------------------------------ two processes (jax.distributed, gloo on CPU)
def _launch_two(logdir, epochs, resume):
    """Two processes of 2 CPU devices each, joined by sharding.initialize() from the JAX_* variables."""
    import socket
    with socket.socket() as sock:
        sock.bind(("localhost", 0))
        port = sock.getsockname()[1]
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    procs = []
    for i in range(2):
        env = {**os.environ, "PYTHONPATH": root, "JAX_COORDINATOR_ADDRESS": f"localhost:{port}",
               "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": str(i)}
        env.pop("XLA_FLAGS", None)
        procs.append(subprocess.Popen([sys.executable, __file__, "--process", str(logdir), str(epochs), str(resume)],
                                      env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err[-4000:]
    return [json.loads(out.strip().splitlines()[-1]) for out, _ in outs]


def test_two_processes_train_like_one_and_only_process_0_logs(four, tmp_path):
    res, _ = four
    logdir = tmp_path / "two"
    first = _launch_two(logdir, 2, False)
    rest = _launch_two(logdir, 3, True)  # resumed by two new processes
    for i, (a, b) in enumerate(zip(first, rest)):
        assert a["process"] == i and a["devices"] == 4 and a["local_devices"] == 2
        assert [r["epoch"] for r in a["records"]] == [1, 2] and [r["epoch"] for r in b["records"]] == [3]
    strip = lambda recs: [{k: v for k, v in r.items() if k not in TIMING} for r in recs]
    assert strip(first[0]["records"]) == strip(first[1]["records"])                # one program, one result
    ref = res["metrics"]["toy"]["4"]  # the one-process, four-device run
    for rec, m in zip(first[0]["records"] + rest[0]["records"], ref):
        for k in m:
            np.testing.assert_allclose(rec[_record_key(rec, k)], m[k], rtol=RTOL, atol=ATOL, err_msg=k)
    with open(logdir / "metrics.jsonl") as f:
        lines = [json.loads(line) for line in f]
    assert [r["epoch"] for r in lines] == [1, 2, 3]                               # written once, by process 0
    assert sorted(int(d) for d in os.listdir(logdir / "checkpoints") if d.isdigit()) == [2, 3]


def _process_worker(logdir: str, epochs: int, resume: bool) -> None:
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from mjx_declutter import sharding
    assert sharding.initialize()  # before any other JAX use
    import conftest  # noqa: F401
    import jax
    from test_ddpg import PointReach

    from mjx_declutter import config, job, runner
    from mjx_declutter.ddpg_her import TrainConfig

    cfg = TrainConfig(**{**TOY, "epochs": epochs})
    run_cfg = job.RunConfig(logdir=logdir, progress=False, keep_checkpoints=2, resume=resume)
    records = runner.run(config.preset("reach"), cfg, run_cfg, env=PointReach())
    print(json.dumps({"process": jax.process_index(), "devices": jax.device_count(),
                      "local_devices": jax.local_device_count(), "records": records}))


# ------------------------------------------------------------------ the subprocess
def _worker(out: str) -> None:
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import conftest  # noqa: F401  (CPU platform and the persistent compilation cache)
    import contextlib
    import dataclasses
    import io
    import time

    import jax
    import orbax.checkpoint as ocp
    from test_ddpg import PointReach

    from mjx_declutter import checkpoint, cli, job, runner, sharding, train
    from mjx_declutter.ddpg_her import TrainConfig, make_train
    from mjx_declutter.env import make_env

    t0 = time.perf_counter()
    say = lambda what: print(f"[{time.perf_counter() - t0:6.1f}s] {what}", file=sys.stderr, flush=True)
    assert jax.device_count() == 4
    meshes = {"1": sharding.make_mesh(jax.devices()[:1]), "4": sharding.make_mesh(jax.devices())}
    res = {"devices": jax.device_count(), "metrics": {}, "runs": {}, "saved_shards": {}}
    arrays = {}

    def describe(x):
        return {"spec": list(x.sharding.spec), "replicated": bool(x.sharding.is_fully_replicated),
                "devices": len({s.device for s in x.addressable_shards}),
                "shard_shapes": [list(s.data.shape) for s in x.addressable_shards]}

    def train_both(case, env, cfg):
        """cfg.epochs epochs on 1 and on 4 devices, the same global batch and seed; the 4-device trainer and state."""
        res["metrics"][case] = {}
        for d, mesh in meshes.items():
            trainer = make_train(env, cfg, mesh)
            ts = trainer.init(jax.random.PRNGKey(cfg.seed))
            metrics = []
            for _ in range(cfg.epochs):
                ts, m = trainer.epoch(ts)
                metrics.append({k: float(v) for k, v in jax.device_get(m).items()})
            res["metrics"][case][d] = metrics
            logical = ts.replace(replay=ts.replay.replace(
                episodes=jax.tree.map(trainer.layout.to_logical, ts.replay.episodes)))
            for name in (*STATE, "replay", "updates", "env_steps"):
                for path, leaf in jax.tree_util.tree_flatten_with_path(getattr(logical, name))[0]:
                    key = "/".join(str(getattr(p, "name", getattr(p, "key", p))) for p in path)
                    arrays[f"{case}/{d}/{name}" + (f"/{key}" if key else "")] = np.asarray(leaf)
            say(f"{case}: {cfg.epochs} epochs on {d} device(s)")
        return trainer, ts

    configs = job.configs(cli.given(job.parser(), REACH))
    env_cfg, cfg = configs.env, configs.train
    trainer, ts = train_both("reach", make_env(env_cfg, num_envs=cfg.num_envs), cfg)
    obs = ts.replay.episodes.obs
    order = meshes["4"].devices.tolist()
    for shard in obs.addressable_shards:
        arrays[f"reach/4/obs_shard{order.index(shard.device)}"] = np.asarray(shard.data)
    states = trainer.reset(jax.random.PRNGKey(1))
    res["shardings"] = {"env_state": describe(states.data.qpos), "replay_obs": describe(obs),
                        "replay_u": describe(ts.replay.episodes.u), "replay_valid": describe(ts.replay.valid),
                        "actor_params": describe(jax.tree.leaves(ts.actor_params)[0])}

    toy, toy_cfg = PointReach(), TrainConfig(**TOY)
    train_both("toy", toy, toy_cfg)
    for written, resumed in (("4", "1"), ("1", "4")):  # write on one device count, resume on the other
        logdir = os.path.join(out, f"run{written}to{resumed}")
        run_cfg = job.RunConfig(logdir=logdir, progress=False, keep_checkpoints=2)
        first = runner.run(env_cfg, dataclasses.replace(toy_cfg, epochs=1), run_cfg, env=toy, mesh=meshes[written])
        with checkpoint.manager(logdir, 1, read_only=True) as mngr:
            saved = mngr.restore(1, args=ocp.args.Composite(config=ocp.args.JsonRestore()))["config"]
        res["saved_shards"][f"{written}to{resumed}"] = saved["replay_shards"]
        rest = runner.run(env_cfg, toy_cfg, dataclasses.replace(run_cfg, resume=True), env=toy, mesh=meshes[resumed])
        res["runs"][f"{written}to{resumed}"] = [first, rest]
        say(f"checkpoint written on {written} device(s), resumed on {resumed}")

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            train.command([*REACH, "--num-envs", "6", "--logdir", os.path.join(out, "bad")])
            code = 0
        except SystemExit as e:
            code = e.code
    res["cli"] = {"code": code, "stderr": err.getvalue()}

    np.savez(os.path.join(out, "arrays.npz"), **arrays)
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(res, f)


if __name__ == "__main__":
    if sys.argv[1] == "--process":
        _process_worker(sys.argv[2], int(sys.argv[3]), sys.argv[4] == "True")
    else:
        _worker(sys.argv[1])
