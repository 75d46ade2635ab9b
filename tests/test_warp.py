"""MJX's Warp backend beside its JAX backend (docs/design.md, "Warp backend").

Backend choice runs everywhere. The rest needs warp-lang (`pip install -e '.[warp]'`) and is skipped without
it: both backends agree on `single` from the same reset state, and an undersized contact or constraint budget
is flagged, ends the episode and is reset, rather than stepping on with dropped contacts. On a CPU, MuJoCo
Warp compiles its kernels for minutes the first time (cached in ~/.cache/warp afterwards).
"""
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_declutter import config
from mjx_declutter import env as env_lib
from mjx_declutter.env import AutoReset, DeclutterEnv, make_env

needs_warp = pytest.mark.skipif(not config.warp_installed(),
                                reason="warp-lang not installed (pip install -e '.[warp]')")

# Control steps of the agreement run: the gripper moves down and sideways while the stack and the free object
# settle on the table (contacts from the first physics step).
ACTIONS = np.array([[0.6, -0.4, -1.0, 0.5]] * 3 + [[-0.5, 0.6, -0.8, -0.5]] * 3, np.float32)
# Measured on `single` over these 6 control steps (14 cm of gripper travel, stack and free object at rest;
# docs/design.md "Warp backend"): Warp follows MuJoCo C (float64) within 0.06 mm (gripper) and 0.12 mm
# (objects, the first step's settling, the same in both backends); the JAX backend's weld rows drift from C by
# ~0.37 mm per full-speed step (2.2 mm here; tests/test_physics.py allows it 5 mm over 30 steps). So Warp is held
# to C tightly (2.5x the measured gap) and to the JAX backend within JAX's own drift (1.6x the measured gap).
C_TOL = 3e-4  # m, Warp vs MuJoCo C
AGREE_TOL = 3.5e-3  # m, Warp vs JAX


def test_auto_picks_by_device():
    env = make_env(config.preset("reach", impl="auto"))
    if jax.devices()[0].platform == "cpu":  # the suite's default (conftest): jax even when warp-lang is installed
        assert env.impl == "jax" and env_lib.resolve_impl("auto") == "jax"
    else:  # JAX_PLATFORMS=cuda on a GPU machine
        assert env.impl == ("warp" if config.warp_installed() else "jax")
    assert env_lib.resolve_impl("jax") == "jax" and env_lib.resolve_impl("warp") == "warp"


def test_warp_missing_is_one_clear_error(monkeypatch):
    monkeypatch.setattr(config, "warp_installed", lambda: False)
    with pytest.raises(ValueError, match=r"impl 'warp' needs warp-lang: pip install 'mjx-declutter\[warp\]'"):
        config.preset("single", impl="warp")
    assert env_lib.resolve_impl("auto") == "jax"


def test_budget_fields():
    cfg = config.preset("multi")
    assert config.budget(cfg) == config.budget(config.preset("multi", nconmax=None, njmax=None))
    assert config.budget(config.preset("multi", nconmax=7, njmax=9)) == (7, 9)
    # sized from the scene: more objects, larger budgets
    sizes = [config.budget(config.preset(p)) for p in ("reach", "single", "multi", "dense")]
    assert all(a[0] < b[0] and a[1] < b[1] for a, b in zip(sizes, sizes[1:]))
    with pytest.raises(ValueError, match="njmax must be >= 1"):
        config.preset("single", njmax=0)


def test_jax_backend_never_overflows():
    env = make_env(config.preset("reach"))
    s = jax.eval_shape(env.reset, jax.random.PRNGKey(0))  # the same pytree under both backends
    assert "overflow" in s.metrics and "overflow" in s.info
    assert not any(bool(v) for v in env.warp_flags(None).values())  # JAX contacts are fixed-shape: nothing to overflow


def _rollout(env, key):
    """Reset with `key`, then ACTIONS: per control step the gripper and object positions."""
    def step(s, a):
        s = env.step(s, a)
        return s, (s.data.xpos[env.ids.gripper], s.data.xpos[env.ids.obj_body], s.metrics["overflow"], s.done)
    return jax.jit(lambda k: jax.lax.scan(step, env.reset(k), jnp.asarray(ACTIONS))[1])(key)


@needs_warp
def test_warp_agrees_with_jax_and_mujoco_c():
    cfg = config.preset("single")
    key = jax.random.PRNGKey(3)
    env = DeclutterEnv(cfg)
    grip_j, obj_j, _, _ = jax.device_get(_rollout(env, key))
    grip_w, obj_w, overflow, done = jax.device_get(_rollout(DeclutterEnv(dataclasses.replace(cfg, impl="warp")), key))
    assert not overflow.any() and not done.any(), "the sized budget must hold on single"
    # MuJoCo C from the same reset state: the reference both backends answer to
    m = mujoco.MjModel.from_xml_string(env.mjcf)
    d = mujoco.MjData(m)
    env.write_mujoco(jax.jit(env.reset)(key), m, d)
    grip_c, obj_c = [], []
    for a in ACTIONS:
        env.step_mujoco(m, d, a)
        grip_c.append(d.xpos[env.ids.gripper].copy())
        obj_c.append(d.xpos[env.ids.obj_body].copy())
    assert np.abs(grip_c[-1] - grip_c[0]).max() > 0.1, "the gripper must really move"
    gap = lambda x, y: float(np.abs(np.asarray(x) - np.asarray(y)).max())
    vs_c = gap(grip_w, grip_c), gap(obj_w, obj_c)
    vs_jax = gap(grip_w, grip_j), gap(obj_w, obj_j)
    print(f"over {len(ACTIONS)} control steps, gripper / objects: warp vs C {vs_c[0] * 1e3:.3f} / "
          f"{vs_c[1] * 1e3:.3f} mm, warp vs jax {vs_jax[0] * 1e3:.3f} / {vs_jax[1] * 1e3:.3f} mm")
    assert max(vs_c) < C_TOL, vs_c
    assert max(vs_jax) < AGREE_TOL, vs_jax


@needs_warp
def test_undersized_budget_is_detected_and_reset():
    base = config.preset("single", impl="warp")
    rows = AutoReset(DeclutterEnv(dataclasses.replace(base, njmax=4)))  # the mocap weld alone needs 6 rows
    contacts = AutoReset(DeclutterEnv(dataclasses.replace(base, nconmax=1)))  # a stack on the table needs 8+

    @jax.jit
    def one_step(key):
        out = []
        for env in (rows, contacts):
            s = env.reset(key)
            # the env's own step, to read Warp's bits before AutoReset replaces the data
            raw = env.env.step(s, jnp.zeros(4))
            nxt = env.step(s, jnp.zeros(4))
            out.append((raw.data._impl.overflow, nxt.metrics, nxt.done, raw.info["blowup"], nxt.info["t"],
                        jnp.isfinite(nxt.obs["observation"]).all()))
        return out

    (bits_r, m_r, done_r, blow_r, t_r, fin_r), (bits_c, m_c, done_c, blow_c, t_c, fin_c) = jax.device_get(
        one_step(jax.random.PRNGKey(0)))
    assert bits_r & 1, f"NEFC bit expected, got overflow bits {bits_r:#x}"
    assert bits_c & (4 | 8), f"BROADPHASE or NARROWPHASE bit expected, got {bits_c:#x}"
    for m, done, blow, t, fin in ((m_r, done_r, blow_r, t_r, fin_r), (m_c, done_c, blow_c, t_c, fin_c)):
        assert m["overflow"] == 1.0 and done == 1.0, "counted, and the episode ends"
        assert blow, "info['blowup'] set: the learner keeps the episode out of the replay buffer"
        assert t == 0, "AutoReset started a fresh episode"
        assert fin


@needs_warp
def test_iteration_limits_are_counted_not_printed(capfd):
    """One solver iteration and one line-search step cannot converge a stack on the table: MuJoCo Warp sets its
    ITERATIONS / LS_ITERATIONS bits, which the env reports as step metrics, while its kernels print nothing
    (docs/design.md, "Iteration limits"). The bits count one step each: a converging step after them reads 0."""
    cfg = config.preset("single", impl="warp", solver_iterations=1, ls_iterations=1)
    env = DeclutterEnv(cfg, num_envs=2)
    converging = DeclutterEnv(dataclasses.replace(cfg, solver_iterations=100, ls_iterations=50), num_envs=2)
    warn = env.mx.opt._impl.warn_overflow  # pylint: disable=protected-access
    assert warn & env_lib.WARP_LIMIT_BITS == 0 and warn & env_lib.WARP_BUDGET_BITS == env_lib.WARP_BUDGET_BITS

    @jax.jit
    def run(keys):
        s = jax.vmap(env.reset)(keys)
        s, states = jax.lax.scan(lambda s, a: (jax.vmap(env.step)(s, a),) * 2, s, jnp.asarray(ACTIONS[:3, None]
                                                                                            .repeat(2, 1)))
        return states, jax.vmap(converging.step)(s, jnp.zeros((2, 4)))

    states, after = run(jax.random.split(jax.random.PRNGKey(0), 2))
    m = jax.device_get(states.metrics)
    assert m["solver_limit"].min() == 1.0 and m["overflow"].max() == 0.0 and m["blowup"].max() == 0.0
    bits = np.asarray(jax.device_get(states.data._impl.overflow))  # pylint: disable=protected-access
    np.testing.assert_array_equal(m["solver_limit"], (bits & env_lib.WARP_SOLVER_LIMIT) != 0)
    np.testing.assert_array_equal(m["ls_limit"], (bits & env_lib.WARP_LS_LIMIT) != 0)
    assert float(after.metrics["solver_limit"].max()) == 0.0 and float(after.metrics["ls_limit"].max()) == 0.0
    out = capfd.readouterr()
    assert "iterations limit reached" not in out.out + out.err
