"""The perception loop on the real renderer, the real HED weights and OpenCV (tiny scenes, 60x80 renders).

What is checked: the pipeline equals its parts composed by hand; counts follow the scene; the episode
semantics of docs/perception.md hold in what the loop stores in the HER buffer (starting count from the reset
render, the end count on the last transition only, or a new count after every step); HER relabelling leaves
the contour terms alone; and `python -m mjx_declutter.train` runs the loop by default and logs it.
"""
import dataclasses
import json
import os
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_declutter import checkpoint, config, contours, ddpg_her, hed_flax, replay, rollout, train
from mjx_declutter.ddpg_her import TrainConfig, make_train
from mjx_declutter.env import DeclutterEnv
from mjx_declutter.perception import Perception, PerceptionConfig, PerceptionLoop

H, W, T, N = 60, 80, 4, 2
PCFG = PerceptionConfig(render_height=H, render_width=W)
TCFG = TrainConfig(num_envs=N, layers=1, hidden=16, batch_size=8, buffer_size=N * T * 8, n_cycles=1,
                   n_batches=1)


@pytest.fixture(scope="module")
def env():
    return DeclutterEnv(config.preset("single", episode_length=T), num_envs=N)


@pytest.fixture(scope="module")
def params():
    return hed_flax.load_params()


@pytest.fixture(scope="module")
def states(env):
    return jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(5), N))


class Recording(Perception):
    """The real pipeline, keeping each measurement so that tests can compare what the loop stored."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.log = []

    def measure(self, states, keep_images=False, count_source="contours"):
        m = super().measure(states, keep_images, count_source)
        self.log.append(m)
        return m


@pytest.fixture(scope="module")
def perception(env, params):
    p = Recording(env, PCFG, params)
    yield p
    p.close()


def test_pipeline_is_render_hed_count(perception, states, params):
    m = perception.measure(states, keep_images=True)
    rgb, seg = perception.renderer.render(states)
    np.testing.assert_array_equal(m.rgb, rgb)
    prob = np.asarray(hed_flax.make_hed_fn(params, jnp.bfloat16)(rgb))
    # XLA:CPU's threaded convolutions may round differently from call to call, so a pixel at the threshold
    # can flip between two HED calls: the counts are checked against the pipeline's own map.
    np.testing.assert_allclose(m.prob, prob, atol=1e-5)
    np.testing.assert_array_equal(m.counts, contours.count_contours(m.prob, PCFG.contour_config()))
    np.testing.assert_array_equal(m.visible, perception.renderer.visible_objects(seg))
    assert m.counts.shape == (N,) and (m.counts >= 1).all()  # the table's edge and the objects give contours
    assert (m.visible >= 1).all() and (m.visible <= 3).all()
    assert perception.seconds["render"] > 0 and perception.seconds["hed"] > 0


def test_hed_chunks_equal_one_batch(env, params, states):
    one = Perception(env, PerceptionConfig(render_height=H, render_width=W, hed_batch=3), params)
    try:
        rgb, _ = one.renderer.render(states)
        rgb3 = np.concatenate([rgb, rgb[:1]])  # 3 images: one chunk of 3, or chunks of 2 (last one padded)
        chunked = Perception.edges(one, rgb3)
        one.cfg = PerceptionConfig(render_height=H, render_width=W, hed_batch=2)
        np.testing.assert_allclose(Perception.edges(one, rgb3), chunked, atol=1e-6)
        assert chunked.shape == (3, H, W)
    finally:
        one.close()


def test_counts_follow_the_scene(states, env, params):
    """Objects parked under the floor: no object is visible and the count falls. At 120x160 HED resolves the
    objects (at 60x80 they are a few pixels); "tree" counts the outlines inside the table's, "external" only
    the table's and the floor's (docs/perception.md), so it may stay put but must not rise."""
    qpos = states.data.qpos
    for adr in env.ids.obj_qpos:
        qpos = qpos.at[:, adr:adr + 3].set(jnp.array([0.0, 0.0, -5.0]))
    gone = states.replace(data=states.data.replace(qpos=qpos))
    p = Perception(env, PerceptionConfig(render_height=120, render_width=160, contour_mode="tree"), params)
    try:
        full, empty = p.measure(states, keep_images=True), p.measure(gone, keep_images=True)
    finally:
        p.close()
    assert (empty.visible == 0).all() and (full.visible > 0).all()
    assert (empty.counts < full.counts).all(), (empty.counts, full.counts)
    external = lambda m: contours.count_contours(m.prob, contours.ContourConfig(mode="external"))
    assert (external(empty) <= external(full)).all()


@pytest.fixture(scope="module")
def trainer_state(env):
    trainer = make_train(env, TCFG)
    return trainer, trainer.init(jax.random.PRNGKey(0))


def _stored(ts, i0):
    """The N episodes inserted at replay slot i0, as NumPy."""
    return jax.tree.map(lambda x: np.asarray(x[i0:i0 + N]), ts.replay.episodes)


@pytest.mark.parametrize("measure", ["episode", "step"])
def test_episode_semantics(env, trainer_state, perception, measure):
    trainer, ts = trainer_state
    loop = PerceptionLoop(env, TCFG, PerceptionConfig(render_height=H, render_width=W, measure=measure),
                          perception=perception)
    ts = jax.tree.map(jnp.copy, ts)  # the loop donates its input
    at = int(ts.replay.insert_at)
    perception.log.clear()
    ts, stats = loop.episode(ts, jax.random.PRNGKey(11))
    log = perception.log
    assert len(log) == (2 if measure == "episode" else T + 1)  # reset render, then end or every step
    ep = _stored(ts, at)
    assert np.asarray(ts.replay.valid[at:at + N]).all() and int(ts.replay.insert_at) == (at + N)
    assert int(ts.env_steps) == N * T
    start = log[0].counts.astype(np.float32)
    info = ep.info
    # starting count: the reset render, on every transition
    np.testing.assert_array_equal(info["contours_start"], np.repeat(start[:, None], T, 1))
    # the count after step t is the latest measurement; the previous is the one before it
    measured = [m.counts.astype(np.float32) for m in log]
    after = ([start] * (T - 1) + [measured[-1]]) if measure == "episode" else measured[1:]
    before = [start] + after[:-1] if measure == "step" else [start] * T
    np.testing.assert_array_equal(info["contours"], np.stack(after, 1))
    np.testing.assert_array_equal(info["contours_prev"], np.stack(before, 1))
    # obs / goals (structure 3): the contour entry of the achieved goal is the current count, the desired
    # goal's is the maximum so far
    r = env.n_registered
    np.testing.assert_array_equal(ep.ag[:, :, 3 * r], np.stack([start] + after, 1))
    np.testing.assert_array_equal(ep.obs[:, :, -1], np.stack([start] + after, 1))
    running_max = np.maximum.accumulate(np.stack([start] + after, 1), axis=1)
    np.testing.assert_array_equal(ep.g[:, :, 3 * r], running_max[:, :T])
    # the logged stats are those of the stored episodes
    assert stats["contours_start"] == pytest.approx(start.mean())
    assert stats["contours"] == pytest.approx(measured[-1].mean())
    assert stats["revealed"] == pytest.approx((log[-1].visible - log[0].visible).mean())
    rew = np.asarray(env.compute_reward(ep.ag[:, 1:], ep.g, info))
    assert stats["return"] == pytest.approx(rew.sum(1).mean(), rel=1e-5, abs=1e-5)


def test_unmeasured_steps_scan_like_the_step_loop(env, trainer_state, perception):
    """measure="episode" plays its T-1 unmeasured steps as one compiled scan: the stored actions and states are
    those of a host loop over the jitted step from the same keys, the way measure="step" plays them."""
    trainer, ts = trainer_state
    loop = PerceptionLoop(env, TCFG, PCFG, perception=perception)
    key = jax.random.PRNGKey(14)
    states, noise, k_steps, _ = loop._begin(key)  # the episode's own reset and keys
    states = loop._set(states, jnp.asarray(perception.measure(states).counts))
    us, ags = [], [states.obs["achieved_goal"]]
    for t in range(T - 1):  # the jitted step of a measured step (what measure="step" plays), one at a time
        states, u, _ = loop._step_at(ts, states, noise, k_steps, t, jnp.asarray(True), False)
        us.append(u)
        ags.append(states.obs["achieved_goal"])
    at = int(ts.replay.insert_at)
    ep = _stored(loop.episode(jax.tree.map(jnp.copy, ts), key)[0], at)
    np.testing.assert_allclose(ep.u[:, :T - 1], np.stack(us, 1), atol=1e-5)
    np.testing.assert_allclose(ep.ag[:, :T], np.stack(ags, 1), atol=1e-5)
    assert np.abs(np.diff(ep.ag[:, :T, :3], axis=1)).max() > 1e-4, "the steps must move something"


def test_her_relabelling_leaves_the_contour_terms(env, trainer_state, perception):
    """compute_reward reads the current count from the achieved goal and previous/start from info: a
    relabelled desired goal changes the near term only (docs/perception.md)."""
    trainer, ts = trainer_state
    loop = PerceptionLoop(env, TCFG, PCFG, perception=perception)
    ts, _ = loop.episode(jax.tree.map(jnp.copy, ts), jax.random.PRNGKey(12))
    ep = _stored(ts, 0)
    ag2, g = ep.ag[:, 1:], ep.g
    relabelled = np.repeat(ep.ag[:, -1:], T, 1)  # HER "final"
    a, b = env.compute_terms(ag2, g, ep.info), env.compute_terms(ag2, relabelled, ep.info)
    for k in ("contours_vs_prev", "contours_vs_start", "increase"):
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
    # relabelling to the final achieved goal puts the registered objects at "the gripper": all near at T-1
    assert (np.asarray(b["near_registered"])[:, -1] == env.n_registered).all()


def test_count_source_visible_writes_the_ground_truth(env, trainer_state, perception):
    """--count-source visible (the oracle ablation, docs/perception.md): set_contours gets the segmentation's
    visible objects instead of the HED count; the logged contour stats stay the HED counts. depth_regions writes
    the depth render's region count (depth_count.py), and logs it beside them."""
    trainer, ts0 = trainer_state
    written = {}
    for source in ("contours", "visible", "depth_regions"):
        loop = PerceptionLoop(env, TCFG, PerceptionConfig(render_height=H, render_width=W, measure="step",
                                                          count_source=source), perception=perception)
        ts = jax.tree.map(jnp.copy, ts0)
        at = int(ts.replay.insert_at)
        perception.log.clear()
        ts, stats = loop.episode(ts, jax.random.PRNGKey(13))
        log, info = list(perception.log), _stored(ts, at).info
        counts = np.stack([m.counts for m in log], 1).astype(np.float32)
        visible = np.stack([m.visible for m in log], 1).astype(np.float32)
        stored = np.concatenate([info["contours_start"][:, :1], info["contours"]], 1)
        want = {"contours": counts, "visible": visible}.get(source)
        if source == "depth_regions":
            want = np.stack([m.depth_count for m in log], 1).astype(np.float32)
            assert stats["depth_regions_gain"] == pytest.approx((want[:, -1] - want[:, 0]).mean())
        np.testing.assert_array_equal(stored, want)
        np.testing.assert_array_equal(info["contours_prev"], stored[:, :-1])
        assert stats["contours"] == pytest.approx(log[-1].counts.mean())  # the HED count, logged as before
        assert (counts != visible).any(), "the fixture must tell the two sources apart"
        written[source] = (stored, counts, visible)
    # each run wrote its own source, not the other one
    stored, counts, visible = written["visible"]
    assert (stored != counts).any()
    stored, counts, visible = written["contours"]
    assert (stored != visible).any()


def test_demo_episodes_store_the_sweep(env, trainer_state, perception):
    """--demo-episodes: after the learner's measured episodes, the loop plays the scripted sweep in every slot,
    measures it the same way and stores it: its actions are the sweep's response to the stored observations."""
    from types import SimpleNamespace
    trainer, ts = trainer_state
    loop = PerceptionLoop(env, TCFG, PerceptionConfig(render_height=H, render_width=W, demo_episodes=1),
                          perception=perception)
    ts = jax.tree.map(jnp.copy, ts)
    at, steps = int(ts.replay.insert_at), int(ts.env_steps)
    perception.log.clear()
    ts, out = loop(env, ts)
    assert len(perception.log) == 4  # reset and end renders of the learner's episode, then of the demo
    assert int(ts.replay.insert_at) == at + 2 * N and int(ts.env_steps) == steps + 2 * N * T
    demo = _stored(ts, at + N)
    sweep = rollout.sweep_policy(env)
    for t in range(T):
        seen = SimpleNamespace(obs={"observation": jnp.asarray(demo.obs[:, t])}, info={"t": jnp.full(N, t)})
        np.testing.assert_allclose(demo.u[:, t], np.asarray(sweep(seen, None)) * TCFG.max_u, atol=1e-6)
    learner = _stored(ts, at)
    assert not np.allclose(learner.u, demo.u)  # the first slot holds the learner's episode, not a second sweep
    # the demo's own stats are logged apart, from its own renders
    assert out["perception/demo/revealed"] == pytest.approx((perception.log[3].visible
                                                             - perception.log[2].visible).mean())
    assert out["perception/revealed"] == pytest.approx((perception.log[1].visible - perception.log[0].visible).mean())
    np.testing.assert_array_equal(demo.info["contours_start"][:, 0], perception.log[2].counts.astype(np.float32))


def _config_checkpoint(logdir, perception=None, **env):
    import orbax.checkpoint as ocp
    values = {"env": json.loads(json.dumps(config.preset("single", **env).__dict__)), "train": {"epochs": 2}}
    if perception is not None:
        values["perception"] = perception
    with ocp.CheckpointManager(os.path.join(logdir, "checkpoints")) as mngr:
        mngr.save(3, args=ocp.args.Composite(state=ocp.args.StandardSave({"x": jnp.zeros(2)}),
                                             config=ocp.args.JsonSave(values)))


def test_count_source_is_saved_and_restored(tmp_path, capsys):
    """The checkpoint's perception section is restored on --resume; a checkpoint without the section, or
    without count_source, is a contour-count run; a --count-source that differs from the saved one is refused."""
    saved = dataclasses.asdict(PerceptionConfig(count_source="visible", perceived_episodes=3))
    _config_checkpoint(str(tmp_path / "new"), saved)
    cfg = train.resume_configs({}, str(tmp_path / "new"))[2]
    assert cfg.count_source == "visible" and cfg.perceived_episodes == 3
    assert train.resume_configs({"hed_batch": 8}, str(tmp_path / "new"))[2].hed_batch == 8
    old_field = {k: v for k, v in saved.items() if k != "count_source"}
    _config_checkpoint(str(tmp_path / "old_field"), old_field)
    assert train.resume_configs({}, str(tmp_path / "old_field"))[2].count_source == "contours"
    _config_checkpoint(str(tmp_path / "old"))
    cfg = train.resume_configs({"perceived_episodes": 2}, str(tmp_path / "old"))[2]
    assert cfg.count_source == "contours" and cfg.perceived_episodes == 2  # old runs: flags as before
    for logdir, flag in (("new", "contours"), ("old", "visible")):
        with pytest.raises(SystemExit) as e:
            train.main(["--logdir", str(tmp_path / logdir), "--resume", "--count-source", flag])
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.count("\n") == 1 and f"--count-source {flag} differs" in err, err


def test_measured_count_names_what_the_policy_saw(tmp_path):
    """checkpoint.measured_count, what objects_revealed seeds a trained policy's start with: the saved count
    source when perception ran, none when it did not (a run without the perception loop saves no perception
    section) or when the env ray-casts its own count."""
    cases = {"depth": ({"count_source": "depth_regions"}, {}, "depth_regions"),
             "off": ({"perceive": False}, {}, None),
             "rays": ({}, {"ray_count": 8}, None),
             "none saved": (None, {}, None)}
    for name, (fields, env, want) in cases.items():
        saved = None if fields is None else dataclasses.asdict(PerceptionConfig(**fields))
        _config_checkpoint(str(tmp_path / name), saved, **env)
        assert checkpoint.measured_count(str(tmp_path / name)) == want, name
        assert checkpoint.measured_count(str(tmp_path / name), 3) == want, name
    with pytest.raises(ValueError, match="holds no epoch 4"):
        checkpoint.measured_count(str(tmp_path / "depth"), 4)


@pytest.mark.parametrize("argv,message", [
    ("--render-height 4", "--render-height must be >= 8, got 4"),
    ("--perceived-episodes 0", "--perceived-episodes"),
    ("--demo-episodes -1", "--demo-episodes must be >= 0"),
    ("--contour-threshold 1.5", "threshold"),
    ("--measure sometimes", "invalid choice"),
    ("--count-source oracle", "invalid choice"),
    ("--bc-weight 1", "--bc-weight 1.0 reads demonstrations: it needs --demo-envs >= 1, or --demo-episodes >= 1"),
    ("--demo-fraction 0.25", "--demo-fraction 0.25 reads demonstrations: it needs --demo-envs"),
    ("--task push --demo-envs 1", "--demo-envs 1 plays the declutter sweep: it needs --task declutter"),
    ("--demo-envs 64", "--demo-envs must be in [0, --num-envs=64)"),
    ("--demo-fraction 1 --demo-episodes 1", "--demo-fraction must be in [0, 1)"),
])
def test_bad_perception_flags_are_one_line(capsys, argv, message):
    with pytest.raises(SystemExit) as e:
        train.main(argv.split())
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and message in err and "Traceback" not in err


@pytest.mark.slow
def test_train_runs_the_loop_by_default(tmp_path):
    logdir = str(tmp_path / "run")
    records = train.command(
        f"--episode-length {T} --num-envs {N} --n-cycles 1 --n-batches 1 --layers 1 --hidden 16 --batch-size 8 "
        f"--buffer-size 64 --epochs 2 --render-height {H} --render-width {W} --no-progress "
        f"--logdir {logdir}".split())
    with open(os.path.join(logdir, "metrics.jsonl")) as f:
        lines = [json.loads(line) for line in f]
    assert lines == records and len(lines) == 2
    last = lines[-1]
    for key in ("perception/contours", "perception/contours_max", "perception/contours_start",
                "perception/visible_start", "perception/visible_end", "perception/revealed", "perception/return",
                "perception/reward/contours_vs_start", "perception/reward/near_registered",
                "perception/hed_s", "perception/render_s", "epoch_end_share"):
        assert key in last, key
    assert 0.0 < last["epoch_end_share"] < 1.0
    assert last["perception/contours_max"] >= last["perception/contours"] >= 1
    # env steps: one training and one test rollout are compiled; the training one and the measured one count
    assert last["env_steps"] == 2 * (N * T + N * T)
    env_cfg, _ = checkpoint.saved_configs(logdir)
    assert env_cfg.task == "declutter" and env_cfg.preset == "single"


def test_bc_weight_flags_the_demos_and_clones_them(env, perception):
    """--bc-weight: the demo episodes go into the buffer flagged 1 and the learner's 0, and an update pays the
    Q-filtered cloning term on what it samples."""
    tcfg = dataclasses.replace(TCFG, bc_weight=1.0)
    trainer = make_train(env, tcfg)
    ts = trainer.init(jax.random.PRNGKey(0))
    loop = PerceptionLoop(env, tcfg, PerceptionConfig(render_height=H, render_width=W, demo_episodes=1),
                          perception=perception)
    ts, _ = loop(env, ts)
    learner, demo = _stored(ts, 0), _stored(ts, N)
    assert (learner.info["demo"] == 0).all() and (demo.info["demo"] == 1).all()
    ts, m = jax.jit(trainer.update)(ts)
    share, bc = float(m["bc_share"]), float(m["bc_loss"])
    assert 0.0 <= share <= 1.0 and np.isfinite(bc) and bc >= 0.0
    assert (bc > 0) == (share > 0)  # a kept demo action differs from the actor's, which starts near 0
    # --demo-fraction reads the same flags: half of a minibatch drawn from the demo episodes
    _, tr = replay.sample(ts.replay, 64, tcfg.her, tcfg.replay_k, env.compute_reward, trainer.layout, 0.5)
    demo_rows = np.asarray(tr.demo)
    assert np.all(demo_rows[:32] == 1.0) and demo_rows[32:].mean() < 1.0  # the rest: learner's and demos
    np.testing.assert_array_equal(tr.w, 1.0)


def test_dagger_labels_the_measured_episodes_with_the_sweep(env, perception):
    """--dagger through the perception loop: each stored step of the learner's measured episode carries the
    sweep's action at that state (the sweep recomputed from the stored observation and step), and the demo
    episode's labels are the actions it took."""
    tcfg = dataclasses.replace(TCFG, bc_weight=1.0, dagger=True)
    ts = make_train(env, tcfg, demo_policy=rollout.sweep_policy(env)).init(jax.random.PRNGKey(0))
    loop = PerceptionLoop(env, tcfg, PerceptionConfig(render_height=H, render_width=W, demo_episodes=1),
                          perception=perception)
    ts, _ = loop(env, ts)
    learner, demo = _stored(ts, 0), _stored(ts, N)
    sweep = rollout.sweep_policy(env)
    for t in range(T):
        states = types.SimpleNamespace(info={"t": jnp.full(N, t)}, obs={"observation": jnp.asarray(learner.obs[:, t])})
        want = tcfg.max_u * np.asarray(sweep(states, jax.random.PRNGKey(0)))
        np.testing.assert_allclose(learner.info["label"][:, t], want, atol=1e-6)
    np.testing.assert_allclose(demo.info["label"], demo.u, atol=1e-6)
    assert not np.allclose(learner.info["label"], learner.u, atol=1e-2)


def test_a_program_of_two_runs_perceives_each_run_as_alone(env, trainer_state, perception):
    """runner._epoch_end over a 2-run state (train --seeds 2) runs the loop on each run's own state: each run's
    stored episodes and metrics equal the loop's on that run alone."""
    from mjx_declutter import runner
    trainer, ts = trainer_state
    other = trainer.init(jax.random.PRNGKey(1))
    loop = PerceptionLoop(env, TCFG, PCFG, perception=perception)
    alone = [loop(env, jax.tree.map(jnp.copy, s)) for s in (ts, other)]
    both, extras = runner._epoch_end(loop, env, ddpg_her.stack_runs([ts, other]), 1.0, runs=2)
    for i, (ts_i, m_i) in enumerate(alone):
        got = ddpg_her.run_state(both, i)
        np.testing.assert_array_equal(got.replay.valid, ts_i.replay.valid)
        np.testing.assert_allclose(got.replay.episodes.obs, ts_i.replay.episodes.obs, atol=1e-6)
        assert int(got.env_steps) == int(ts_i.env_steps) > 0
        for k, v in m_i.items():
            if not k.endswith("_s"):  # timings
                np.testing.assert_allclose(extras[i][k], v, rtol=1e-5, atol=1e-5, err_msg=k)
        assert 0 < extras[i]["epoch_end_share"] < 1
    assert not np.allclose(extras[0]["perception/return"], extras[1]["perception/return"]) or \
        not np.array_equal(np.asarray(ddpg_her.run_state(both, 0).replay.episodes.obs),
                           np.asarray(ddpg_her.run_state(both, 1).replay.episodes.obs))


# ------------------------------------------------------------------ perception inside the compiled epoch
@pytest.fixture(scope="module")
def device_measure(env, perception):
    from mjx_declutter.perception import make_device_measure
    return make_device_measure(env, PCFG, perception=perception)


def test_device_measure_equals_the_host_pipeline(device_measure, perception, states):
    """The in-program measurement (EGL through one callback, HED in the program, OpenCV through one callback)
    gives the host pipeline's counts and visible objects on the same states, also for two runs at once."""
    ref = perception.measure(states)
    count, stats = jax.jit(device_measure.measure)(states)
    np.testing.assert_array_equal(stats["contours"], ref.counts)
    np.testing.assert_array_equal(stats["visible"], ref.visible)
    np.testing.assert_array_equal(count, ref.counts)  # count_source contours
    two = jax.tree.map(lambda a: jnp.stack([a, a]), states)
    _, both = jax.jit(jax.vmap(device_measure.measure))(two)
    np.testing.assert_array_equal(np.asarray(both["contours"]), np.stack([ref.counts, ref.counts]))


def test_device_measure_counts_depth(env, perception, states):
    """--count-source depth_regions in the program: the depth rendered through the same callback, counted on the
    host, equals the host pipeline's depth count, and it is the written count."""
    from mjx_declutter.perception import make_device_measure
    cfg = dataclasses.replace(PCFG, count_source="depth_regions", count_every="episode")
    ref = perception.measure(states, count_source="depth_regions")
    measure = make_device_measure(env, cfg, perception=perception).measure
    count, stats = jax.jit(measure)(states)
    assert ref.depth_count.min() > 0  # the scenes show objects, and the depth count sees them
    np.testing.assert_array_equal(stats["depth_regions"], ref.depth_count)
    np.testing.assert_array_equal(count, ref.depth_count)
    np.testing.assert_array_equal(stats["contours"], ref.counts)
    # Under a program's run vmap a leaf that every run shares (the time) comes to the callback unbatched
    # (session 28's crash of `--count-every episode --seeds 5`): each run still counts its own scenes.
    other = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(6), N))
    ref_other = perception.measure(other, count_source="depth_regions")
    two = jax.tree.map(lambda a, b: jnp.stack([a, b]), states, other)
    shared_time = lambda s: s.replace(data=s.data.replace(time=states.data.time))
    counts, _ = jax.jit(jax.vmap(lambda s: measure(shared_time(s))))(two)
    np.testing.assert_array_equal(np.asarray(counts), np.stack([ref.depth_count, ref_other.depth_count]))
    assert not np.array_equal(ref.depth_count, ref_other.depth_count)


def test_every_stored_episode_carries_its_measured_counts(env, device_measure, perception):
    """make_train(measure=...): each episode is measured after its reset and after its last step, inside the
    compiled epoch. The stored counts are those of the host pipeline on the same reset states, the steps in
    between carry the starting count, and the epoch reports revealed objects and the contour gain."""
    trainer = make_train(env, TCFG, measure=device_measure.measure)
    ts0 = trainer.init(jax.random.PRNGKey(3))
    # the first cycle's reset states, as its rollout draws them (ddpg_her._make_cycles, _make_rollout)
    k_roll = jax.random.split(ts0.key, 3)[1]
    resets = jax.vmap(env.reset)(jax.random.split(jax.random.split(k_roll)[0], N))
    start = perception.measure(resets).counts
    ts, metrics = trainer.epoch(ts0)
    info = jax.tree.map(np.asarray, _stored(ts, 0).info)
    np.testing.assert_array_equal(info["contours_start"], np.repeat(start[:, None], T, 1).astype(np.float32))
    np.testing.assert_array_equal(info["contours"][:, :-1], info["contours_start"][:, :-1])  # not measured
    assert (info["contours"][:, -1] >= 0).all()
    m = jax.device_get(metrics)
    for k in ("train/revealed", "train/contour_gain", "train/measured_return", "revealed", "visible_start"):
        assert np.isfinite(m[k]), k
    np.testing.assert_allclose(m["train/contours_start"], start.mean(), rtol=1e-6)
    np.testing.assert_allclose(m["train/revealed"], m["train/visible_end"] - m["train/visible_start"], atol=1e-6)
    assert 1 <= m["visible_start"] <= 3


def test_the_fine_depth_count_reads_its_config_on_both_paths(env, perception, states):
    """--count-source depth_regions_fine: the host pipeline's count is depth_count's with FINE on the same depth
    render, and the program's callback gives the same count."""
    from mjx_declutter import depth_count
    from mjx_declutter.perception import make_device_measure
    ref = perception.measure(states, count_source="depth_regions_fine")
    _, _, depth = perception.renderer.render_rgbd(states)
    np.testing.assert_array_equal(ref.depth_count, depth_count.count("regions", depth, perception.plane,
                                                                     perception.roi, depth_count.FINE))
    cfg = dataclasses.replace(PCFG, count_source="depth_regions_fine", count_every="episode")
    count, stats = jax.jit(make_device_measure(env, cfg, perception=perception).measure)(states)
    np.testing.assert_array_equal(count, ref.depth_count)
    np.testing.assert_array_equal(stats["depth_regions_fine"], ref.depth_count)
