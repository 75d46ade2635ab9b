"""Physics sanity on the `single` scene, and MJX against MuJoCo C.

Every test drives the same compiled function, a batch of B=2 envs stepped T=50 control steps (2 s) under
scripted or open-loop actions, so the suite compiles one MJX rollout, one reset and one vmapped step.
"""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_declutter import config, scene
from mjx_declutter.env import DeclutterEnv, make_env

B, T = 2, 50


@pytest.fixture(scope="module")
def sim():
    env = DeclutterEnv(config.preset("single"))

    def rollout(state, plan):
        """Scripted closed-loop control: action = clip(gain * (target - grip) / 0.05 + ff, -1, 1)."""
        def body(s, p):
            grip = s.data.xpos[env.ids.gripper]
            fb = p["gain"] * (p["target"] - grip) / env.cfg.action_scale
            a = jnp.clip(jnp.concatenate([fb, jnp.zeros(1)]) + p["ff"], -1.0, 1.0)
            s = env.step(s, a)
            out = {"qpos": s.data.qpos, "obj": s.data.xpos[env.ids.obj_body], "grip": s.data.xpos[env.ids.gripper],
                   "mocap": s.data.mocap_pos[0], "obs": s.obs["observation"], "reward": s.reward, "action": a}
            return s, out
        return jax.lax.scan(body, state, plan)

    # lax.map over the batch, written out here: it is the reference that test_vmap_matches_map holds the env's
    # own CPU batching rule (env._sequential_under_vmap, behind jax.vmap) to.
    reset = jax.jit(lambda keys: jax.lax.map(env.reset, keys))
    run = jax.jit(lambda states, plans: jax.lax.map(lambda sp: rollout(*sp), (states, plans)))
    state0 = reset(jax.random.split(jax.random.PRNGKey(0), B))
    return env, run, state0


def _index(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _slot(env, role):
    return [i for i, s in enumerate(env.slots) if s.role == role][0]


def _open_loop(ff):
    """A plan of raw actions ff (B, T, 4)."""
    ff = jnp.asarray(ff, jnp.float32)
    return {"target": jnp.zeros(ff.shape[:-1] + (3,)), "gain": jnp.zeros(ff.shape[:-1] + (3,)), "ff": ff}


def _waypoints(segments):
    """A plan for one env from (target xyz, steps, gain xyz, ff xyzg) segments, padded with zeros to T."""
    target, gain, ff = [], [], []
    for tgt, steps, g, f in segments:
        target += [tgt] * steps
        gain += [g] * steps
        ff += [f] * steps
    pad = T - len(target)
    target += [np.zeros(3)] * pad
    gain += [np.zeros(3)] * pad
    ff += [np.zeros(4)] * pad
    return {k: np.asarray(v[:T], np.float32) for k, v in (("target", target), ("gain", gain), ("ff", ff))}


def _stack_plans(plans):
    return {k: jnp.asarray(np.stack([p[k] for p in plans])) for k in plans[0]}


def _push_plan(env, state_i, obj, away_from, speed=0.3):
    """Above a pre-push point behind `obj`, down to the lowest gripper height, then straight through."""
    p = np.asarray(state_i.data.xpos[env.ids.obj_body[obj]])
    u = p[:2] - np.asarray(away_from)[:2]
    u /= np.linalg.norm(u)
    pre = p[:2] - u * 0.08
    low = float(env.grip_lo[2])
    one, hold_z = np.ones(3), np.array([0.0, 0.0, 1.0])
    return _waypoints([(np.r_[pre, 0.62], 14, one, np.zeros(4)), (np.r_[pre, low], 10, one, np.zeros(4)),
                       (np.r_[pre, low], T - 24, hold_z, np.r_[u * speed, 0.0, 0.0])])


@pytest.fixture(scope="module")
def push_run(sim):
    """Both envs push the free object of `single` away from the stack; shared by two tests."""
    env, run, state0 = sim
    free, base = _slot(env, "free"), _slot(env, "lower")
    plans = [_push_plan(env, _index(state0, i), free, state0.data.xpos[i, env.ids.obj_body[base]])
             for i in range(B)]
    final, traj = run(state0, _stack_plans(plans))
    return final, jax.tree_util.tree_map(np.asarray, traj)


def test_stacks_rest(sim):
    env, run, state0 = sim
    final, traj = run(state0, _open_loop(np.zeros((B, T, 4))))
    obj0 = np.asarray(state0.data.xpos[:, env.ids.obj_body])
    moved = np.abs(traj["obj"] - obj0[:, None]).max()
    assert moved < 1e-3, f"objects moved {moved * 1e3:.3f} mm over 2 s of zero action"
    assert np.isfinite(traj["qpos"]).all()


def test_no_nan_over_200_random_steps(sim):
    env, run, state = sim
    key = jax.random.PRNGKey(1)
    for _ in range(200 // T):
        key, sub = jax.random.split(key)
        state, traj = run(state, _open_loop(jax.random.uniform(sub, (B, T, 4), minval=-1, maxval=1)))
        assert np.isfinite(np.asarray(traj["qpos"])).all()
        assert np.isfinite(np.asarray(traj["obs"])).all()
    assert state.obs["observation"].shape == (B, env.obs_size)
    assert state.obs["achieved_goal"].shape == (B, env.goal_size)
    assert state.obs["desired_goal"].shape == (B, env.goal_size)


def test_gripper_tracks_mocap(sim):
    env, run, state0 = sim
    acts = np.zeros((T, 4), np.float32)
    acts[:8, 0], acts[8:16, 1], acts[16:24, 2] = 0.6, -0.6, -0.3  # 3, 3, 1.5 cm per step: x, -y, -z
    final, traj = run(state0, _open_loop(np.stack([acts] * B)))
    grip0 = np.asarray(state0.data.xpos[:, env.ids.gripper])
    travelled = (traj["grip"][:, 23] - grip0) / np.array([0.24, -0.24, -0.12])
    # Fetch's weld (solref 0.02) re-anchored on the gripper each step covers ~64% of each command in 40 ms.
    assert ((travelled > 0.55) & (travelled < 1.0)).all(), travelled
    # After 26 steps at rest the gripper sits on its (last) mocap target.
    err = np.linalg.norm(traj["grip"][:, -1] - traj["mocap"][:, -1], axis=-1)
    assert (err < 2e-3).all(), err


def test_scripted_push_moves_object(sim, push_run):
    env = sim[0]
    final, traj = push_run
    free = _slot(env, "free")
    obj0 = np.asarray(sim[2].data.xpos[:, env.ids.obj_body[free]])
    moved = np.linalg.norm(traj["obj"][:, -1, free, :2] - obj0[:, :2], axis=-1)
    assert (moved > 0.05).all(), moved
    assert np.isfinite(traj["qpos"]).all()


def test_scripted_sweep_topples_stack(sim):
    env, run, state0 = sim
    top, free = _slot(env, "top"), _slot(env, "free")
    plans = []
    for i in range(B):
        s = _index(state0, i)
        p_top = np.asarray(s.data.xpos[env.ids.obj_body[top]])
        p_free = np.asarray(s.data.xpos[env.ids.obj_body[free]])
        # Sweep perpendicular to the line to the free object, just above the top object's centre.
        d = p_top[:2] - p_free[:2]
        u = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        pre, z = p_top[:2] - u * 0.1, p_top[2] + 0.01
        one, hold_z = np.ones(3), np.array([0.0, 0.0, 1.0])
        plans.append(_waypoints([(np.r_[pre, 0.66], 14, one, np.zeros(4)), (np.r_[pre, z], 10, one, np.zeros(4)),
                                 (np.r_[pre, z], 16, hold_z, np.r_[u * 0.4, 0.0, 0.0])]))
    final, traj = run(state0, _stack_plans(plans))
    z0 = np.asarray(state0.data.xpos[:, env.ids.obj_body[top], 2])
    z1 = traj["obj"][:, -1, top, 2]
    assert (z1 < z0 - 0.02).all(), f"top object heights {z0} -> {z1}"


# MJX 3.17 (float32, own convex colliders) against MuJoCo C 4.0.1 (float64). The two differ in the
# weld rows themselves: with no contact at all, a 1 cm mocap offset gives 1.6 mm of qpos difference
# after 5 substeps, with or without jax_enable_x64. So the gripper drifts ~0.07 mm per moving control step
# (measured: <= 3.3 mm after 30 steps) and the pushed object inherits that offset at contact, plus
# contact-point differences (measured: <= 5.4 mm after 6 push steps, ~3 cm of object motion). The
# tolerances leave ~1.5-2x margin over those measurements; see docs/design.md, "MJX against MuJoCo C".
GRIP_TOL = 5e-3  # m
OBJ_TOL = 1e-2  # m
C_STEPS = 30  # control steps compared: approach (14), descent (10), then 6 steps (~3 cm) of pushing


def test_mjx_matches_mujoco_c(sim, push_run):
    env = sim[0]
    _, traj = push_run
    state0 = sim[2]
    worst_obj, worst_grip = 0.0, 0.0
    for i in range(B):
        m = mujoco.MjModel.from_xml_string(env.mjcf)
        d = mujoco.MjData(m)
        env.write_mujoco(_index(state0, i), m, d)
        for t in range(C_STEPS):
            env.step_mujoco(m, d, traj["action"][i, t])
            worst_obj = max(worst_obj, np.abs(d.xpos[env.ids.obj_body] - traj["obj"][i, t]).max())
            worst_grip = max(worst_grip, np.abs(d.xpos[env.ids.gripper] - traj["grip"][i, t]).max())
    moved = np.abs(traj["obj"][:, C_STEPS - 1] - traj["obj"][:, 0]).max()
    assert moved > 0.02, "the compared window must include a real push"
    assert worst_grip < GRIP_TOL, f"gripper MJX vs C {worst_grip * 1e3:.2f} mm"
    assert worst_obj < OBJ_TOL, f"objects MJX vs C {worst_obj * 1e3:.2f} mm"


def test_camera_sees_table_top(sim):
    """Every table-top corner projects inside a 4:3 image of scene_cam, which sits opposite the arm."""
    env = sim[0]
    m = env.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam = m.camera("scene_cam").id
    pos, rot = d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3)
    assert pos[0] > scene.TABLE_POS[0] + scene.TABLE_HALF[0] > scene.BASE_POS[0]
    pitch = np.degrees(np.arcsin(rot[2, 2]))  # the camera looks along -z of its frame
    assert abs(pitch - 45) < 1e-3
    tan_v = np.tan(np.radians(m.cam_fovy[cam]) / 2)
    for sx in (-1, 1):
        for sy in (-1, 1):
            corner = np.array([scene.TABLE_POS[0] + sx * scene.TABLE_HALF[0],
                               scene.TABLE_POS[1] + sy * scene.TABLE_HALF[1], scene.TABLE_TOP])
            x, y, z = rot.T @ (corner - pos)
            assert z < 0
            assert abs(y / -z) < tan_v and abs(x / -z) < tan_v * 4 / 3, corner


def test_vmap_matches_map(sim):
    """jit(vmap(step)), the batching the learner uses, equals the lax.map batching of these tests."""
    env, _, state0 = sim
    actions = jax.random.uniform(jax.random.PRNGKey(3), (B, 4), minval=-1, maxval=1)
    by_vmap = jax.jit(jax.vmap(env.step))(state0, actions)
    by_map = jax.jit(lambda s, a: jax.lax.map(lambda sa: env.step(*sa), (s, a)))(state0, actions)
    # float32 with a different reduction order: near-zero entries of large-magnitude leaves (qacc, constraint
    # forces ~60) differ by ~1e-4, so the absolute tolerance scales with each leaf's magnitude.
    for x, y in zip(jax.tree_util.tree_leaves(by_vmap), jax.tree_util.tree_leaves(by_map)):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5 * max(1.0, np.abs(y).max(initial=0.0)))


def test_push_scene_is_pushable_like_fetchpush():
    """bench/scripted_push.py's closed-loop pusher, in MuJoCo C from 32 env resets. FetchPush-v4 gives 1.00 success and
    0.04 of pushes tilting the box past 30°; this scene gave 1.00 and 0.09. The scene before commit 71d1cb4 (stiff
    contacts, FetchReach's start height) gave 0.91 and 0.56 here: the box tumbled, and push did not learn."""
    from conftest import load_bench
    ok, err, tilt = load_bench("scripted_push").run(make_env(config.preset("push"), num_envs=32), 32)
    assert ok.mean() >= 0.95, (ok.mean(), err)
    assert (tilt > 30).mean() <= 0.25, tilt
