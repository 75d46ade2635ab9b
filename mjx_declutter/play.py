"""The ``play`` command: roll out a trained policy (or a baseline) and write what the scene camera sees.

    python -m mjx_declutter.play --checkpoint runs/declutter-seed0                 # -> .../play.mp4
    python -m mjx_declutter.play --checkpoint runs/declutter-seed0 --side-by-side --out play.gif
    python -m mjx_declutter.play --policy sweep --preset multi --out sweep.mp4       # a baseline, no checkpoint

``--side-by-side`` puts three panels in each frame: the camera view (arm shown), HED's edge map of the view
the perception loop sees (arm hidden), and that view with the counted contours drawn and the count, the
ground-truth visible objects and the step written on it. The file type follows ``--out``: ``.mp4`` (H.264
through imageio-ffmpeg) or ``.gif``.

Also the home of the episode runner and the baseline policies that experiments/objects_revealed.py compares:
``random``, ``noop`` and ``sweep`` (two lateral passes across the table at the height of the stack tops).
"""
from __future__ import annotations

import functools
import os
import sys
from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_declutter import cli, scene

PROG = "mjx_declutter.play"
POLICIES = ("trained", "random", "noop", "sweep")
Act = Callable[[object, jax.Array], jax.Array]  # act(states, key) -> (n, 4) actions in [-1, 1]


# ---------------------------------------------------------------------------------- policies
def random_policy(env) -> Act:
    return lambda states, key: jax.random.uniform(key, (states.obs["observation"].shape[0], env.action_size),
                                                  minval=-1.0, maxval=1.0)


def noop_policy(env) -> Act:
    return lambda states, key: jnp.zeros((states.obs["observation"].shape[0], env.action_size))


def sweep_height(cfg) -> float:
    """Grip-point height of the sweep: fingertips at the middle of the object on a stack's bottom box."""
    if hasattr(cfg, "base_half_height"):  # flat bottom boxes under a covering box (scene occlusion)
        middle = scene.TABLE_TOP + 2 * cfg.base_half_height[1] + cfg.free_size[0]
    else:  # equal stacked objects of half-size up to size_max
        middle = scene.TABLE_TOP + 3 * cfg.size_max
    return middle + scene.FINGER_HALF_LENGTH


def sweep_policy(env) -> Act:
    """A scripted sweep: two lateral passes across the spawn area (y, across the camera's view) at the height
    of the objects stacked on a bottom box, the first on the arm's side, the second nearer the camera. A
    P-controller follows waypoints on a schedule in fractions of the episode (sweep_height gives the pass height)."""
    cfg = env.cfg
    cx, cy = scene.TABLE_POS
    hx, hy = cfg.spawn_half_extent
    z_top = sweep_height(cfg)
    z_up = z_top + 0.12
    x1, x2, y0, y1 = cx - 0.5 * hx, cx + 0.5 * hx, cy - hy - 0.04, cy + hy + 0.04
    wp = np.array([[x1, y0, z_up], [x1, y0, z_top], [x1, y1, z_top], [x1, y1, z_up],
                   [x2, y1, z_up], [x2, y1, z_top], [x2, y0, z_top], [x2, y0, z_up]], np.float32)
    ends = np.array([0.14, 0.22, 0.50, 0.56, 0.64, 0.72, 0.98, 1.0]) * env.episode_length  # step of arrival

    def act(states, key):
        t = states.info["t"]
        target = jnp.asarray(wp)[jnp.minimum(jnp.searchsorted(jnp.asarray(ends), t, side="right"), len(wp) - 1)]
        grip = states.obs["observation"][:, :3]
        move = jnp.clip((target - grip) / cfg.action_scale, -1.0, 1.0)
        return jnp.concatenate([move, -jnp.ones_like(move[:, :1])], axis=1)  # fingers closed: a flat pusher

    return act


def demo_policy(env, train_cfg) -> Act | None:
    """What make_train's demonstrations play (--demo-envs, --dagger): the sweep, or None if the learner plays none."""
    return sweep_policy(env) if train_cfg.plays_demo else None


def trained_policy(env, train_cfg, ts) -> Act:
    """The learner's mean policy (no exploration) from a training state."""
    from mjx_declutter.perception import make_policy
    policy = make_policy(env, train_cfg)

    def act(states, key):
        n = states.obs["observation"].shape[0]
        return policy.act(ts, states.obs, policy.new_noise(ts, key, n), key, False) / policy.max_u

    return act


class Checkpoint(NamedTuple):
    """What `load_checkpoint` read: the run's env and train config, its policy, and the epoch it is from."""
    env: Any
    train_cfg: Any
    policy: Any
    epoch: int


def load_checkpoint(logdir: str, epoch: int | None = None) -> Checkpoint:
    """The newest epoch of a train logdir, or ``epoch``, as a `Checkpoint`. NOT jittable (host).

    Reads logdir/policy (the actor and normalisers alone) where it holds that epoch, or where the logdir has no
    full checkpoints (a copy of logdir/policy from another machine); else restores the full checkpoint.
    ValueError, naming the epochs there are, if neither holds ``epoch``."""
    import orbax.checkpoint as ocp
    from mjx_declutter import train
    from mjx_declutter.ddpg_her import PolicyState
    from mjx_declutter.env import DeclutterEnv
    full, small = train.saved_epochs(logdir), train.saved_epochs(logdir, train.POLICY)
    if not full and not small:
        raise ValueError(f"no checkpoint in {logdir}/checkpoints or {logdir}/{train.POLICY} (pass the --logdir of "
                         "a train run)")
    if epoch is None:
        epoch = max(full + small)
    if epoch not in full + small:
        raise ValueError(f"{logdir} holds no epoch {epoch} (policies: epochs {_epochs(small)}; full checkpoints: "
                         f"epochs {_epochs(full)})")
    sub = train.POLICY if epoch in small else "checkpoints"
    env_cfg, train_cfg = train.saved_configs(logdir, sub=sub, epoch=epoch)
    env = DeclutterEnv(env_cfg)
    abstract = _train_state_shape(env, train_cfg)
    if sub == train.POLICY:
        abstract = PolicyState.of(abstract)
    with train._manager(logdir, 1, read_only=True, sub=sub) as mngr:
        ts = mngr.restore(epoch, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
    return Checkpoint(env, train_cfg, PolicyState.of(ts["state"]), epoch)


def _train_state_shape(env, train_cfg):
    """The run's TrainState as shapes alone (what orbax restores a full checkpoint onto)."""
    from mjx_declutter.ddpg_her import make_train
    return jax.eval_shape(make_train(env, train_cfg, demo_policy=demo_policy(env, train_cfg)).init,
                          jax.random.PRNGKey(0))


def _epochs(epochs: list[int]) -> str:
    """[1, 2, 3, 7] -> '1-3, 7'; [] -> 'none'."""
    runs = []
    for e in epochs:
        if runs and e == runs[-1][1] + 1:
            runs[-1][1] = e
        else:
            runs.append([e, e])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs) or "none"


# ---------------------------------------------------------------------------------- episodes
def run_episode(env, act: Act, key: jax.Array, n: int, on_step=None, steps: int | None = None):
    """n episodes from fresh scenes (keys from ``key``): returns (start states, end states).

    With ``on_step(t, states)``, NOT a pure jittable function: a host loop over the steps (a jitted vmapped
    step each), so that on_step can render; t = 0 is the reset state. Without it, one compiled program
    (``rollout``). The episode runs its full length even if an env blows up (``info['blowup']`` says so).
    """
    if on_step is None:
        return rollout(env, act, key, n, steps)[:2]
    k_reset, k_steps = jax.random.split(key)
    states = jax.jit(jax.vmap(env.reset))(jax.random.split(k_reset, n))
    step = jax.jit(lambda s, k: jax.vmap(env.step)(s, act(s, k)))
    start = states
    if on_step is not None:
        on_step(0, states)
    for t, k in enumerate(jax.random.split(k_steps, steps or env.episode_length), start=1):
        states = step(states, k)
        if on_step is not None:
            on_step(t, states)
    return start, states


def rollout(env, act: Act, key: jax.Array, n: int, steps: int | None = None, record=None):
    """run_episode's episodes (the same keys, so the same scenes) as one jitted scan over the steps: returns
    (start states, end states, trace), the trace being ``record(states)`` after every step stacked time-major
    (None without ``record``). One compile per (env, act, steps, record) and batch size."""
    return _compiled_rollout(env, act, steps or env.episode_length, record)(key, n)


@functools.lru_cache(maxsize=8)
def _compiled_rollout(env, act: Act, steps: int, record):
    def run(key, n):
        k_reset, k_steps = jax.random.split(key)
        start = jax.vmap(env.reset)(jax.random.split(k_reset, n))

        def body(states, k):
            states = jax.vmap(env.step)(states, act(states, k))
            return states, None if record is None else record(states)
        end, trace = jax.lax.scan(body, start, jax.random.split(k_steps, steps))
        return start, end, trace
    return jax.jit(run, static_argnums=1)


# ---------------------------------------------------------------------------------- video
def _label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2
    img = img.copy()
    scale = max(img.shape[0] / 480, 0.35)
    cv2.putText(img, text, (4, int(18 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 2,
                cv2.LINE_AA)
    cv2.putText(img, text, (4, int(18 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def frames(env, act: Act, key, height: int, width: int, side_by_side: bool, perception_cfg=None,
           params=None) -> list[np.ndarray]:
    """The frames of one episode: camera view (arm shown), plus HED map and contour overlay if side_by_side."""
    from mjx_declutter import contours
    from mjx_declutter.render import BatchRenderer, RenderConfig
    out = []
    camera = BatchRenderer(env, RenderConfig(height, width, hide_robot=False))
    perception = None
    if side_by_side:
        from mjx_declutter.perception import Perception, PerceptionConfig
        pcfg = perception_cfg or PerceptionConfig(render_height=height, render_width=width)
        perception = Perception(env, pcfg, params)

    def on_step(t, states):
        rgb, _ = camera.render(states, segmentation=False)
        panels = [_label(rgb[0], f"t={t}")]
        if perception is not None:
            m = perception.measure(states, keep_images=True)
            found = contours.find_contours(m.prob[0], perception.contour_cfg, perception.roi)
            grey = np.repeat((np.clip(m.prob[0], 0, 1) * 255).astype(np.uint8)[..., None], 3, -1)
            overlay = contours.draw_overlay(m.rgb[0], found, color=(255, 0, 0), thickness=2)
            panels += [_label(grey, "HED"),
                       _label(overlay, f"contours {int(m.counts[0])}  visible {int(m.visible[0])}")]
        out.append(np.concatenate(panels, axis=1))

    try:
        run_episode(env, act, key, 1, on_step)
    finally:
        camera.close()
        if perception is not None:
            perception.close()
    return out


def write_video(path: str, images: Sequence[np.ndarray], fps: float) -> None:
    """MP4 (H.264) or GIF, by the file suffix."""
    import imageio.v2 as imageio
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if path.lower().endswith(".gif"):
        imageio.mimsave(path, list(images), duration=1.0 / fps, loop=0)
    else:
        with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1, quality=7) as w:
            for img in images:
                w.append_data(img)


# ---------------------------------------------------------------------------------- command
def parser() -> cli.ArgumentParser:
    p = cli.ArgumentParser(prog=PROG, description=(__doc__ or "").split("\n\n")[0])
    p.add_argument("--checkpoint", metavar="DIR", help="logdir of a train run (policy 'trained', the default)")
    p.add_argument("--epoch", type=int, default=None, help="the checkpoint's epoch (default: the newest)")
    p.add_argument("--export-policy", metavar="OUT", default=None,
                   help="write the checkpoint's policy of --epoch to OUT/policy (play.load_checkpoint reads it "
                        "alone) and render nothing")
    p.add_argument("--policy", choices=POLICIES, default=None,
                   help="trained (needs --checkpoint), or a baseline: random, noop, sweep")
    p.add_argument("--preset", default="single", help="EnvConfig preset for a baseline without --checkpoint")
    p.add_argument("--out", default=None, help="output .mp4 or .gif (default: DIR/play.mp4, or play-POLICY.mp4)")
    p.add_argument("--side-by-side", action="store_true", help="camera view | HED map | contour overlay")
    p.add_argument("--height", type=int, default=240, help="frame rows per panel")
    p.add_argument("--width", type=int, default=320, help="frame columns per panel")
    p.add_argument("--seed", type=int, default=12345, help="scene seed of the rollout")
    p.add_argument("--fps", type=float, default=None, help="frames per second (default: real time, 1/control_dt)")
    return p


def command(argv: Sequence[str] | None = None) -> str:
    """Parse, roll out, write; returns the output path. User errors exit with status 2, one line."""
    p = parser()
    a = p.parse_args(argv)
    policy = a.policy or ("trained" if a.checkpoint else None)
    try:
        if policy is None:
            raise ValueError("pass --checkpoint DIR, or --policy random|noop|sweep")
        if a.export_policy and policy != "trained":
            raise ValueError("--export-policy needs --checkpoint DIR (a trained policy)")
        if a.height < 8 or a.width < 8:
            raise ValueError(f"--height and --width must be at least 8, got {a.height}x{a.width}")
        out = a.out or (os.path.join(a.checkpoint, "play.mp4") if a.checkpoint else f"play-{policy}.mp4")
        if not out.lower().endswith((".mp4", ".gif")):
            raise ValueError(f"--out must end in .mp4 or .gif, got {out!r}")
        if policy == "trained":
            if not a.checkpoint:
                raise ValueError("--policy trained needs --checkpoint DIR")
            if not os.path.isdir(a.checkpoint):
                raise ValueError(f"--checkpoint {a.checkpoint}: no such directory")
            env, train_cfg, ts, epoch = load_checkpoint(a.checkpoint, a.epoch)
            if a.export_policy:
                return export(a.checkpoint, epoch, env, train_cfg, a.export_policy)
            act = trained_policy(env, train_cfg, ts)
        else:
            from mjx_declutter import config
            from mjx_declutter.env import DeclutterEnv
            env = DeclutterEnv(config.preset(a.preset))
            act = {"random": random_policy, "noop": noop_policy, "sweep": sweep_policy}[policy](env)
    except ValueError as e:
        cli.fail(p.prog, e)
    from mjx_declutter import hed_flax
    try:
        images = frames(env, act, jax.random.PRNGKey(a.seed), a.height, a.width, a.side_by_side)
    except hed_flax.WeightsError as e:
        cli.fail(p.prog, e)
    write_video(out, images, a.fps or 1.0 / env.cfg.control_dt)
    print(f"{PROG}: wrote {len(images)} frames to {out}", file=sys.stderr)
    return out


def export(logdir: str, epoch: int, env, train_cfg, out: str) -> str:
    """play --export-policy: the epoch's policy as OUT/policy/<epoch>, copied from its policy step where the run
    kept one, else taken out of its full checkpoint."""
    import shutil
    from mjx_declutter import train
    if epoch in train.saved_epochs(logdir, train.POLICY):
        dest = os.path.join(out, train.POLICY, str(epoch))
        if os.path.exists(dest):
            raise ValueError(f"{dest} already exists; choose another folder")
        shutil.copytree(os.path.join(logdir, train.POLICY, str(epoch)), dest)
    else:
        dest = train.export_policy(logdir, epoch, _train_state_shape(env, train_cfg), out)
    print(f"{PROG}: wrote epoch {epoch}'s policy to {dest}", file=sys.stderr)
    return dest


def main(argv: Sequence[str] | None = None) -> None:
    command(argv)


if __name__ == "__main__":
    main()
