"""The play command: a trained checkpoint rolled out to GIF/MP4 (real renderer, real HED), and its user errors."""
import imageio.v2 as imageio
import imageio_ffmpeg
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import json

from mjx_declutter import checkpoint as ckpt
from mjx_declutter import config, play, pretrained, rollout, scene, train
from mjx_declutter.env import DeclutterEnv, make_env

H, W, T, N = 60, 80, 4, 2
# The same flags as test_perception's end-to-end run, so that the compiled epoch comes from JAX's disk cache.
TRAIN = (f"--episode-length {T} --num-envs {N} --n-cycles 1 --n-batches 1 --layers 1 --hidden 16 --batch-size 8 "
         f"--buffer-size 64 --epochs 1 --render-height {H} --render-width {W} --no-progress --no-perceive").split()


def _exit_2(capsys, argv):
    with pytest.raises(SystemExit) as e:
        play.main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and err.startswith("mjx_declutter.play: error: "), err
    return err


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    logdir = str(tmp_path_factory.mktemp("run"))
    train.command([*TRAIN, "--logdir", logdir])
    return logdir


@pytest.mark.slow
def test_side_by_side_gif_and_mp4(checkpoint, tmp_path):
    gif = play.command(["--checkpoint", checkpoint, "--side-by-side", "--height", str(H), "--width", str(W),
                        "--out", str(tmp_path / "play.gif")])
    frames = np.stack(imageio.mimread(gif))[..., :3]
    assert frames.shape == (T + 1, H, 3 * W, 3)  # reset frame + one per step; three panels
    camera, hed, overlay = frames[..., :W, :], frames[..., W:2 * W, :], frames[..., 2 * W:, :]
    assert camera.std() > 5 and hed.std() > 5
    # the HED panel is a grey map; the overlay draws the contours in red
    assert np.abs(hed[..., 0].astype(int) - hed[..., 1]).max() <= 8
    red = (overlay[..., 0] > 180) & (overlay[..., 1] < 90) & (overlay[..., 2] < 90)
    assert red.sum() > 20
    mp4 = play.command(["--checkpoint", checkpoint, "--height", str(H), "--width", str(W)])
    assert mp4.endswith("play.mp4")
    reader = imageio_ffmpeg.read_frames(mp4)
    meta = next(reader)
    video = [np.frombuffer(f, np.uint8).reshape(H, W, 3) for f in reader]
    assert meta["codec"] == "h264" and meta["size"] == (W, H) and len(video) == T + 1
    assert np.std(video[0]) > 5


def test_sweep_targets_cross_the_table():
    """The scripted sweep heads for its waypoints: first to the arm's side, down, then across in +y."""
    env = DeclutterEnv(config.preset("single"))
    act = rollout.sweep_policy(env)

    class S:  # the fields the policy reads, at a gripper position and step
        def __init__(self, grip, t):
            self.obs = {"observation": jnp.concatenate([jnp.asarray(grip, jnp.float32), jnp.zeros(26)])[None]}
            self.info = {"t": jnp.asarray(t)}

    u0 = np.asarray(act(S(scene.GRIPPER_INIT["declutter"], 0), None))[0]
    assert u0[0] < 0 and u0[1] < 0 and u0[2] < 0 and u0[3] == -1  # towards (x1, y0, z_up), fingers closed
    cx, cy = scene.TABLE_POS
    z_top = rollout.sweep_height(env.cfg)
    assert scene.TABLE_TOP + scene.FINGER_HALF_LENGTH + 0.01 < z_top < scene.TABLE_TOP + 0.15
    mid = np.asarray(act(S((cx - 0.1, cy - 0.3, z_top - 0.02), int(0.3 * env.episode_length)), None))[0]
    assert mid[1] == 1.0 and abs(mid[0]) < 1 and 0 < mid[2] < 1  # sweeping across at full speed, at z_top


@pytest.fixture(scope="module")
def swept():
    """A `single` env and its sweep, made once: the rollouts of the tests below share one compiled program."""
    env = DeclutterEnv(config.preset("single", episode_length=T), num_envs=N)
    return env, rollout.sweep_policy(env)


def _qpos(states):
    return states.data.qpos


def test_compiled_rollout_plays_the_host_loops_episodes(swept):
    """rollout (one jitted scan, what objects_revealed plays) and run_episode's host loop with on_step play the
    same scenes and steps: equal starts, the same end states, and the trace is on_step's view after each step."""
    env, act = swept
    key = jax.random.PRNGKey(4)
    seen = []
    start, end = rollout.run_episode(env, act, key, N, lambda t, s: seen.append(np.asarray(s.data.qpos)))
    start2, end2, trace = rollout.rollout(env, act, key, N, record=_qpos)
    np.testing.assert_array_equal(np.asarray(start2.data.qpos), seen[0])
    assert np.asarray(trace).shape == (T, N, env.mj_model.nq)
    np.testing.assert_allclose(np.asarray(trace), np.stack(seen[1:]), atol=1e-5)
    np.testing.assert_allclose(np.asarray(end2.data.qpos), np.asarray(end.data.qpos), atol=1e-5)
    assert np.abs(seen[-1] - seen[0]).max() > 1e-3, "the sweep must move the arm"
    assert rollout.run_episode(env, act, key, N)[1].data.qpos.shape == end.data.qpos.shape  # no on_step: rollout


def test_a_seeded_start_plays_the_same_scenes_with_the_count_in_view(swept):
    """rollout's start_count (what objects_revealed gives a policy trained on measured counts): the same scenes
    and step keys as without it, the count written into the start's info and observation, and a policy that
    reads no count (the sweep) ends where it ends unseeded."""
    env, act = swept
    key = jax.random.PRNGKey(4)
    start, end, trace = rollout.rollout(env, act, key, N, record=_qpos)
    given = []
    seeded, end2, trace2 = rollout.rollout(env, act, key, N, record=_qpos,
                                           start_count=lambda s: given.append(s) or np.arange(N) + 7)
    np.testing.assert_array_equal(np.asarray(given[0].data.qpos), np.asarray(start.data.qpos))
    np.testing.assert_array_equal(np.asarray(seeded.data.qpos), np.asarray(start.data.qpos))
    for k in ("contours", "contours_start", "contours_max"):
        np.testing.assert_array_equal(np.asarray(seeded.info[k]), np.arange(N) + 7)
    assert np.asarray(start.info["contours"]).max() == 0  # unseeded: no count until one is measured
    c = env.n_registered * 6 + 10  # structure 3 (the default): the count follows the arm and registered parts
    np.testing.assert_array_equal(np.asarray(seeded.obs["observation"])[:, c], np.arange(N) + 7)
    np.testing.assert_allclose(np.asarray(end2.data.qpos), np.asarray(end.data.qpos), atol=1e-6)
    np.testing.assert_allclose(np.asarray(trace2), np.asarray(trace), atol=1e-6)


@pytest.mark.parametrize("argv,message", [
    ([], "--checkpoint"),
    (["--pretrained", "no-such-policy"], "no such policy; shipped:"),
    (["--pretrained", "x", "--checkpoint", "runs/x"], "not both"),
    (["--checkpoint", "/nonexistent/run"], "no such directory"),
    (["--policy", "sweep", "--out", "x.avi"], ".mp4 or .gif"),
    (["--policy", "trained"], "needs --checkpoint"),
    (["--policy", "sweep", "--preset", "huge"], "preset must be one of"),
    (["--policy", "dance"], "invalid choice"),
])
def test_user_errors(capsys, argv, message):
    assert message in _exit_2(capsys, argv)


def test_empty_logdir_is_a_user_error(capsys, tmp_path):
    assert "no checkpoint" in _exit_2(capsys, ["--checkpoint", str(tmp_path)])


def test_ctrl_c_is_one_line_and_writes_nothing(tmp_path):
    """A SIGINT to `python -m mjx_declutter.play` (here while it loads) ends it in one line, status 130, with no
    traceback and no partial video."""
    import signal
    import subprocess
    import sys
    import time
    out = tmp_path / "x.mp4"
    proc = subprocess.Popen([sys.executable, "-m", "mjx_declutter.play", "--policy", "sweep", "--height", "60",
                             "--width", "80", "--out", str(out)], stderr=subprocess.PIPE, text=True)

    def caught():  # play's handlers are in: it catches SIGTERM (installed beside SIGINT's), as Python alone does not
        with open(f"/proc/{proc.pid}/status") as f:
            mask = int(next(line for line in f if line.startswith("SigCgt:")).split()[1], 16)
        return mask >> (signal.SIGTERM - 1) & 1

    deadline = time.monotonic() + 60
    while not caught() and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130 and err.strip().splitlines() == ["mjx_declutter.play: SIGINT: stopped; nothing "
                                                                   "was written"], err
    assert not out.exists()


@pytest.fixture()
def shelf(checkpoint, tmp_path, monkeypatch):
    """A shelf of shipped policies holding one, `tiny`: the module's trained run exported as pretrained.py lays it
    out, with its card; pretrained.ROOT points at the shelf."""
    root = tmp_path / "policies"
    ckpt.export(checkpoint, 1, str(root / "tiny"))
    card = dict(summary="a 1-epoch test run", epoch=1, task="declutter", trained_on="this CPU",
                recipe=["python -m mjx_declutter.train ..."], figures={"revealed": 0.0}, results="tests/test_play.py")
    (root / "tiny" / "card.json").write_text(json.dumps(card))
    monkeypatch.setattr(pretrained, "ROOT", root)
    return root


@pytest.mark.slow
def test_a_shipped_policy_plays_as_its_run_does(shelf, checkpoint, tmp_path, monkeypatch):
    """--pretrained NAME plays the shelf's copy at its card's epoch: the same frames as --checkpoint of the run it
    came from, written to the working directory (never into the package's folder)."""
    monkeypatch.chdir(tmp_path)
    assert pretrained.names() == ["tiny"] and pretrained.get("tiny").card.epoch == 1
    size = ["--height", str(H), "--width", str(W)]
    out = play.command(["--pretrained", "tiny", *size, "--out", "shipped.gif"])
    ref = play.command(["--checkpoint", checkpoint, *size, "--out", str(tmp_path / "run.gif")])
    np.testing.assert_array_equal(np.stack(imageio.mimread(out)), np.stack(imageio.mimread(ref)))
    assert play.command(["--pretrained", "tiny", *size]) == "play-tiny.mp4" and (tmp_path / "play-tiny.mp4").is_file()
    assert not list(shelf.rglob("*.mp4"))


def test_a_broken_card_is_named(shelf, capsys):
    """A card that lacks a field, or names an epoch its folder does not hold, is refused with the file named."""
    card = shelf / "tiny" / "card.json"
    raw = json.loads(card.read_text())
    card.write_text(json.dumps({k: v for k, v in raw.items() if k != "figures"}))
    with pytest.raises(ValueError, match="tiny.*card.json is not a valid card.*figures"):
        pretrained.get("tiny")
    card.write_text(json.dumps({**raw, "epoch": 7}))
    assert "names epoch 7" in _exit_2(capsys, ["--pretrained", "tiny"])
    assert "--epoch is for --checkpoint" in _exit_2(capsys, ["--pretrained", "tiny", "--epoch", "1"])


SHIPPED = ("declutter-camera", "push")  # the policies the README and docs/usage.md name


def test_the_named_policies_ship():
    assert set(SHIPPED) <= set(pretrained.names())


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_policy_loads_as_its_card_says(name):
    """Each shipped policy: its card's epoch loads alone (no full checkpoint ships), in the card's task; the count
    it saw in training is what its card's figures were measured with; its mean action on fresh scenes is finite
    and inside the action box; and the write-up its card names is in the repository."""
    import os
    shipped = pretrained.get(name)
    env, train_cfg, ps, epoch = ckpt.load_checkpoint(shipped.logdir, shipped.card.epoch)
    assert epoch == shipped.card.epoch and env.cfg.task == shipped.card.task
    assert ckpt.saved_epochs(shipped.logdir) == []  # the policy alone, 0.6 MB
    assert ckpt.measured_count(shipped.logdir, epoch) == shipped.card.figures.get("trained_start_count")
    small = make_env(env.cfg, num_envs=2)
    states = jax.vmap(small.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    from mjx_declutter.ddpg_her import make_policy
    act = make_policy(small, train_cfg).mean(ps)
    u = np.asarray(act(states, jax.random.PRNGKey(1)))
    assert u.shape == (2, small.action_size) and np.isfinite(u).all() and np.abs(u).max() <= 1 + 1e-6
    assert os.path.isfile(os.path.join(os.path.dirname(__file__), "..", shipped.card.results))


def test_policies_of_one_architecture_share_one_compiled_rollout():
    """Policy.mean hands the rollout its parameters as arguments: a second checkpoint of the same architecture
    (here the shipped policy with its actor's weights halved) plays through the first one's compiled program,
    acts differently, and plays as the same policy written as a plain function (compiled on its own)."""
    shipped = pretrained.get(SHIPPED[0])
    env0, train_cfg, ps, _ = ckpt.load_checkpoint(shipped.logdir, shipped.card.epoch)
    env = DeclutterEnv(env0.cfg, num_envs=2)
    from mjx_declutter.ddpg_her import make_policy
    policy = make_policy(env, train_cfg)
    halved = ps.replace(actor_params=jax.tree.map(lambda w: w / 2, ps.actor_params))
    key, steps = jax.random.PRNGKey(8), 3
    runs = [rollout.rollout(env, policy.mean(p), key, 2, steps, record=_qpos) for p in (ps, halved)]
    assert rollout._compiled_rollout(env, steps, _qpos)._cache_size() == 1
    assert not np.allclose(np.asarray(runs[0][2]), np.asarray(runs[1][2]), atol=1e-4)
    plain = rollout.rollout(env, lambda s, k: policy._mean(halved, s, k), key, 2, steps, record=_qpos)
    assert rollout._compiled_rollout(env, steps, _qpos)._cache_size() == 2
    np.testing.assert_allclose(np.asarray(plain[2]), np.asarray(runs[1][2]), atol=1e-5)


def test_a_push_policy_reports_the_success_of_fresh_episodes(capsys, tmp_path):
    """play --success N: the shipped push policy's printed success rate is the share of N episodes of the same
    keys whose box ends within distance_threshold of the goal; the interval is Wilson's (8 of 10: [0.490, 0.943]).
    (Through the same compiled rollout: contacts amplify the host loop's last-bit differences over 50 steps.)"""
    n, seed = 6, 3
    play.command(["--pretrained", "push", "--success", str(n), "--seed", str(seed), "--height", "16", "--width",
                  "16", "--out", str(tmp_path / "push.gif")])
    line = capsys.readouterr().err.strip().splitlines()[-1]
    shipped = pretrained.get("push")
    env0, train_cfg, ps, _ = ckpt.load_checkpoint(shipped.logdir, shipped.card.epoch)
    env = make_env(env0.cfg, n)
    from mjx_declutter.ddpg_her import make_policy
    _, end, _ = rollout.rollout(env, make_policy(env, train_cfg).mean(ps), jax.random.PRNGKey(seed + 1), n)
    gap = np.linalg.norm(np.asarray(end.obs["achieved_goal"]) - np.asarray(end.obs["desired_goal"]), axis=-1)
    k = int((gap < env.cfg.distance_threshold).sum())
    assert line.startswith(f"{play.PROG}: success {k / n:.3f} [") and line.endswith(f"over {n} episodes"), line
    assert k > 0  # the shipped policy pushes
    np.testing.assert_allclose(play.wilson(8, 10), (0.4902, 0.9433), atol=1e-4)
    assert "--success is for reach and push" in _exit_2(capsys, ["--pretrained", "declutter-camera", "--success",
                                                                 "4"])
