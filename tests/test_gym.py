"""The Gymnasium envs (gym.py) on `reach`, the smallest scene: gymnasium's own checker on the single env, the
vector env's spaces, step-for-step equality with the JAX env across a NEXT_STEP autoreset, compute_reward against
the step rewards, seeding, a blow-up, the camera image, bad input and the registered ids.

A vector env of B envs and a single env compile once each (gym.compiled shares them with every env of the same
config, including the ones gymnasium's checker makes); episodes are T steps, so autoresets come within the trace.
"""
import warnings

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode, VectorEnv

from mjx_declutter import config, gym, render
from mjx_declutter.env import make_env

B, T = 2, 4
STEPS = 2 * (T + 1) + 2  # two episodes, each with its reset step, then two steps into the third
ENDS = [T - 1, 2 * T]  # the trace's truncated steps; the step after each starts a fresh episode
REACH = "MjxDeclutter/Reach-v0"


def seek(obs) -> np.ndarray:
    """Toward the goal at full speed, fingers still: reach pays -1 on the way and 0 once there."""
    move = np.clip((obs["desired_goal"] - obs["achieved_goal"]) / 0.05, -1.0, 1.0)
    return np.concatenate([move, np.zeros(move.shape[:-1] + (1,))], -1)


@pytest.fixture(scope="module")
def venv():
    v = gymnasium.make_vec(REACH, num_envs=B, episode_length=T)
    yield v
    v.close()


@pytest.fixture(scope="module")
def trace(venv):
    """reset(seed=3), then STEPS steps of `seek`: obs after reset and each step, actions, rewards, flags, infos."""
    obs, info = venv.reset(seed=3)
    out = {"obs": [obs], "info": [info], "action": [], "reward": [], "terminated": [], "truncated": []}
    for _ in range(STEPS):
        out["action"].append(seek(obs))
        obs, reward, terminated, truncated, info = venv.step(out["action"][-1])
        for k, v in zip(("obs", "reward", "terminated", "truncated", "info"),
                        (obs, reward, terminated, truncated, info)):
            out[k].append(v)
    return out


@pytest.fixture(scope="module")
def single():
    env = gymnasium.make(REACH, episode_length=T)
    yield env
    env.close()


def test_gymnasium_checker_passes_the_single_env(single):
    """check_env resets, seeds, steps and (through the spec) renders an rgb_array env; any warning but the two
    about the unbounded observation boxes is a failure."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(single.unwrapped)
    others = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert others == []
    assert any("infinity" in str(w.message) for w in caught)  # the checker did look at the spaces


def test_single_env_types_and_autoreset(single):
    obs, info = single.reset(seed=1)
    assert single.observation_space.contains(obs) and info["t"] == 0
    flags = []
    for _ in range(T + 1):
        obs, reward, terminated, truncated, info = single.step(single.action_space.sample())
        assert type(reward) is float and type(terminated) is bool and type(truncated) is bool
        assert single.observation_space.contains(obs)
        flags.append((truncated, int(info["t"])))
    assert flags == [(False, 1), (False, 2), (False, 3), (True, 4), (False, 0)]  # then NEXT_STEP's reset


def test_vector_env_spaces_and_dtypes(venv, trace):
    assert isinstance(venv, VectorEnv) and type(venv) is gym.MjxDeclutterVectorEnv  # the vector entry point
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP and venv.num_envs == B
    single = venv.single_observation_space
    assert {k: (s.shape, s.dtype) for k, s in single.spaces.items()} == {
        "observation": ((10,), np.float32), "achieved_goal": ((3,), np.float32), "desired_goal": ((3,), np.float32)}
    assert venv.observation_space == gymnasium.vector.utils.batch_space(single, B)
    assert venv.action_space.shape == (B, 4) and venv.action_space.dtype == np.float32
    assert (venv.single_action_space.low == -1).all() and (venv.single_action_space.high == 1).all()
    for obs in trace["obs"]:
        assert venv.observation_space.contains(obs)
    for k in ("reward", "terminated", "truncated"):
        assert {(x.shape, x.dtype.kind) for x in trace[k]} == {((B,), "b" if k != "reward" else "f")}
    for info in trace["info"]:
        assert {k: v.shape for k, v in info.items()} == {"is_success": (B,), "blowup": (B,), "t": (B,)}


def test_gymnasium_episode_statistics_follow_the_autoreset_mode(venv, trace):
    """Gymnasium's vector RecordEpisodeStatistics reads metadata["autoreset_mode"]: under NEXT_STEP its episodes
    are T steps long and return the trace's sums, the reset steps left out."""
    stats = gymnasium.wrappers.vector.RecordEpisodeStatistics(venv)
    obs, _ = stats.reset(seed=3)
    episodes = []
    for _ in range(STEPS):
        obs, _, _, _, info = stats.step(seek(obs))
        if "episode" in info:
            episodes.append((info["episode"]["l"][info["_episode"]].tolist(), info["episode"]["r"]))
    rewards = np.array(trace["reward"])
    assert [length for length, _ in episodes] == [[T] * B, [T] * B]
    np.testing.assert_allclose(episodes[0][1], rewards[:T].sum(0))
    np.testing.assert_allclose(episodes[1][1], rewards[T + 1:2 * T + 1].sum(0))


def test_steps_equal_the_jax_env_across_an_autoreset(trace):
    """A separate JAX env of the same config, the README's jit(vmap(reset/step)): every step equals the gym's,
    and the step after a truncation equals the fresh episode env.AutoReset starts."""
    env = make_env(config.preset("reach", episode_length=T), num_envs=B)
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    fresh = lambda k: jax.vmap(lambda kk: jax.random.split(kk))(k)  # AutoReset's (key, sub) per env
    close = lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    s = reset(jax.random.split(jax.random.PRNGKey(3), B))
    jax.tree.map(close, trace["obs"][0], jax.device_get(s.obs))
    truncated = np.array(trace["truncated"])
    assert [i for i in range(STEPS) if truncated[i].any()] == ENDS and truncated[ENDS].all()
    for i, action in enumerate(trace["action"]):
        if i - 1 in ENDS:
            keys = fresh(s.info["rng"])
            s = reset(keys[:, 1])
            s = s.replace(info={**s.info, "rng": keys[:, 0]})
            np.testing.assert_array_equal(trace["reward"][i], 0.0)
        else:
            s = step(s, jnp.asarray(action))
            close(trace["reward"][i], s.reward)
        jax.tree.map(close, trace["obs"][i + 1], jax.device_get(s.obs))
        np.testing.assert_array_equal(trace["truncated"][i], np.asarray(s.done) > 0)
        np.testing.assert_array_equal(trace["info"][i + 1]["t"], s.info["t"])
        assert not trace["terminated"][i].any()


def test_compute_reward_equals_the_step_rewards(venv, single, trace):
    stepped = [i for i in range(STEPS) if i - 1 not in ENDS]  # a reset step pays 0 whatever its goals
    ag = np.stack([trace["obs"][i + 1]["achieved_goal"] for i in stepped])
    dg = np.stack([trace["obs"][i + 1]["desired_goal"] for i in stepped])
    rewards = np.stack([trace["reward"][i] for i in stepped])
    assert set(np.unique(rewards)) == {-1.0, 0.0}  # both rewards occur, so neither constant passes
    np.testing.assert_array_equal(venv.compute_reward(ag, dg, None), rewards)
    success = np.stack([trace["info"][i + 1]["is_success"] for i in stepped])
    np.testing.assert_array_equal(success, rewards == 0)
    # SB3's HER: one env's compute_reward over a flat batch of goals, infos as an array of dicts.
    infos = np.array([{"t": 1}] * ag[:, 0].size, dtype=object)
    flat = single.unwrapped.compute_reward(ag.reshape(-1, 3), dg.reshape(-1, 3), infos)
    np.testing.assert_array_equal(flat, rewards.ravel())
    assert single.unwrapped.compute_reward(ag[0, 0], ag[0, 0], {}) == 0.0


def test_declutter_compute_reward_reads_the_info():
    """Declutter's reward reads contour counts from info: a dict of arrays and SB3's sequence of dicts give the
    env's own reward, and the counts change it. Nothing is stepped (no declutter compile)."""
    venv = gym.MjxDeclutterVectorEnv(num_envs=1, preset="single")
    env = venv.env
    assert env.cfg.ray_count == gym.DECLUTTER_RAY_COUNT
    rng = np.random.default_rng(0)
    n = 6
    ag = rng.uniform(0.4, 1.0, (n, env.goal_size)).astype(np.float32)
    dg = ag + rng.uniform(-0.15, 0.15, ag.shape).astype(np.float32)
    ag[:, -1], dg[:, -1] = rng.integers(0, 4, n), rng.integers(0, 4, n)
    info = {k: rng.integers(0, 4, n).astype(np.float32) for k in env.reward_info_keys}
    expected = np.asarray(env.compute_reward(jnp.asarray(ag), jnp.asarray(dg), info))
    np.testing.assert_allclose(venv.compute_reward(ag, dg, info), expected, rtol=1e-6)
    rows = [{k: v[i] for k, v in info.items()} for i in range(n)]
    np.testing.assert_allclose(venv.compute_reward(ag, dg, rows), expected, rtol=1e-6)
    more = {**info, "contours_start": info["contours_start"] + 1}
    assert (venv.compute_reward(ag, dg, more) < expected).all()  # exp6 pays contours - start
    with pytest.raises(ValueError, match="needs info with keys"):
        venv.compute_reward(ag, dg, None)
    assert gym.MjxDeclutterVectorEnv(preset="single", ray_count=0).env.cfg.ray_count == 0


def test_seeding(venv):
    a, _ = venv.reset(seed=11)
    b, _ = venv.reset(seed=11)
    c, _ = venv.reset(seed=12)
    jax.tree.map(np.testing.assert_array_equal, a, b)
    assert not np.allclose(a["desired_goal"], c["desired_goal"])
    assert not np.allclose(a["desired_goal"][0], a["desired_goal"][1])  # each env its own key
    venv.reset(seed=11)
    d, _ = venv.reset()  # an unseeded reset draws from the seeded generator
    venv.reset(seed=11)
    e, _ = venv.reset()
    jax.tree.map(np.testing.assert_array_equal, d, e)
    assert not np.allclose(d["desired_goal"], a["desired_goal"])


def test_a_blowup_truncates_and_the_next_step_resets(venv):
    venv.reset(seed=5)
    venv.step(np.zeros((B, 4)))
    s = venv.state
    venv.state = s.replace(data=s.data.replace(qvel=s.data.qvel.at[0].set(jnp.nan)))
    obs, reward, terminated, truncated, info = venv.step(np.full((B, 4), 0.5))
    assert info["blowup"].tolist() == [True, False] and truncated.tolist() == [True, False]
    assert reward[0] == 0.0 and not terminated.any()
    assert all(np.isfinite(v).all() for v in obs.values())  # the env's nan_to_num
    obs, reward, terminated, truncated, info = venv.step(np.full((B, 4), 0.5))
    assert info["t"].tolist() == [0, 3] and not info["blowup"].any() and reward[0] == 0.0


def test_rgb_array_is_the_scene_camera():
    venv = gym.MjxDeclutterVectorEnv(num_envs=B, preset="reach", episode_length=T, render_mode="rgb_array",
                                     width=64, height=48)
    try:
        venv.reset(seed=0)
        venv.step(np.array([[1.0, 1.0, 0.0, 0.0], [-1.0, -1.0, 0.0, 0.0]]))
        frames = venv.render()
        assert len(frames) == B and {(f.shape, f.dtype) for f in frames} == {((48, 64, 3), np.dtype(np.uint8))}
        assert frames[0].std() > 5 and not np.array_equal(frames[0], frames[1])  # the arm moved apart
    finally:
        venv.close()


def test_no_egl_is_one_clear_line(monkeypatch):
    class NoEGL:
        def __init__(self, *args, **kwargs):
            raise RuntimeError("eglInitialize failed\n  (no display)")

    monkeypatch.setattr(render, "BatchRenderer", NoEGL)
    with pytest.raises(gymnasium.error.DependencyNotInstalled) as e:
        gym.MjxDeclutterEnv(preset="reach", episode_length=T, render_mode="rgb_array")
    message = str(e.value)
    assert "\n" not in message and "EGL" in message and "eglInitialize failed (no display)" in message


def test_bad_input_is_a_clear_value_error(venv, single):
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 4\), got \(4,\)"):
        venv.step(np.zeros(4))
    with pytest.raises(ValueError, match=r"actions must have shape \(4,\), got \(1, 4\)"):
        single.unwrapped.step(np.zeros((1, 4)))
    with pytest.raises(ValueError, match="actions must be finite"):
        venv.step(np.full((B, 4), np.nan))
    for seed in (-1, 2**32, 1.5):
        with pytest.raises(ValueError, match=r"seed must be an int in \[0, 2\*\*32\)"):
            venv.reset(seed=seed)
    with pytest.raises(ValueError, match="reset takes no options"):
        venv.reset(options={"reset_mask": np.ones(B, bool)})
    with pytest.raises(ValueError, match=r"goals must end in the goal size \(3,\)"):
        venv.compute_reward(np.zeros((B, 4)), np.zeros((B, 4)), None)
    with pytest.raises(ValueError, match="render_mode must be None or 'rgb_array'"):
        gym.MjxDeclutterEnv(preset="reach", render_mode="human")
    with pytest.raises(ValueError, match="name the same field"):
        gym.env_config("reach", max_episode_steps=5, episode_length=6)
    with pytest.raises(ValueError, match="unknown EnvConfig field"):
        gym.MjxDeclutterEnv(preset="reach", episode_lenght=5)


def test_every_task_and_preset_is_registered():
    ids = {f"{gym.NAMESPACE}/{name}" for name in gym.IDS}
    assert ids == {"MjxDeclutter/Reach-v0", "MjxDeclutter/Push-v0", "MjxDeclutter/Declutter-v0",
                   "MjxDeclutter/Declutter-Single-v0", "MjxDeclutter/Declutter-Multi-v0",
                   "MjxDeclutter/Declutter-Dense-v0"}
    assert set(gym.IDS.values()) == set(config.PRESETS)
    for name in ids:
        spec = gymnasium.spec(name)
        assert spec.entry_point == "mjx_declutter.gym:MjxDeclutterEnv"
        assert spec.vector_entry_point == "mjx_declutter.gym:MjxDeclutterVectorEnv"
        cfg = gym.env_config(**spec.kwargs)
        assert cfg.preset == gym.IDS[name.split("/")[1]] and cfg.ray_count == (60 if cfg.task == "declutter" else 0)
    assert gym.env_config("reach", max_episode_steps=7).episode_length == 7
