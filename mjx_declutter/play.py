"""The ``play`` command: roll out a trained policy (or a baseline) and write what the scene camera sees.

    python -m mjx_declutter.play --checkpoint runs/declutter-seed0                 # -> .../play.mp4
    python -m mjx_declutter.play --checkpoint runs/declutter-seed0 --side-by-side --out play.gif
    python -m mjx_declutter.play --policy sweep --preset multi --out sweep.mp4       # a baseline, no checkpoint
    python -m mjx_declutter.play --pretrained declutter-camera --side-by-side        # a shipped policy (pretrained.py)
    python -m mjx_declutter.play --pretrained push --success 512                     # and its success on 512 scenes

``--side-by-side`` puts three panels in each frame: the camera view (arm shown), HED's edge map of the view
the perception loop sees (arm hidden), and that view with the counted contours drawn and the count, the
ground-truth visible objects and the step written on it. The file type follows ``--out``: ``.mp4`` (H.264
through imageio-ffmpeg) or ``.gif``.

``--success N`` (reach and push) also plays N fresh episodes at once, seeded from ``--seed`` + 1, and prints the
share that end in success (the train command's success_rate: the goal reached at the last step) with its 95% Wilson
interval. A declutter policy's measure is experiments/objects_revealed.py.

The policies and the episode runner are rollout.py's; the checkpoint loading is checkpoint.py's.
"""
from __future__ import annotations

from mjx_declutter import cli

PROG = "mjx_declutter.play"
if __name__ == "__main__":  # a signal while the modules below load (seconds) or during the rollout: one line
    cli.exit_on_signals(PROG, "stopped; nothing was written")  # the video is written at the end

import os
import sys
from typing import Sequence

import cv2
import imageio.v2 as imageio
import jax
import numpy as np

from mjx_declutter import checkpoint, contours, hed_flax, job, pretrained, rollout
from mjx_declutter.ddpg_her import make_policy
from mjx_declutter.env import make_env
from mjx_declutter.perception import Perception, PerceptionConfig
from mjx_declutter.render import BatchRenderer, RenderConfig

POLICIES = ("trained",) + rollout.SCRIPTED


# ---------------------------------------------------------------------------------- video
def _label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy()
    scale = max(img.shape[0] / 480, 0.35)
    cv2.putText(img, text, (4, int(18 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 2,
                cv2.LINE_AA)
    cv2.putText(img, text, (4, int(18 * scale) + 4), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def frames(env, act: rollout.Act, key, height: int, width: int, side_by_side: bool, perception_cfg=None,
           params=None, start_count: str | None = None) -> list[np.ndarray]:
    """The frames of one episode: camera view (arm shown), plus HED map and contour overlay if side_by_side.
    ``start_count`` (checkpoint.measured_count) starts the episode with that count in the policy's view."""
    out = []
    camera = BatchRenderer(env, RenderConfig(height, width, hide_robot=False))
    perception = None
    if side_by_side or start_count:
        pcfg = perception_cfg or PerceptionConfig(render_height=height, render_width=width)
        perception = Perception(env, pcfg, params)
    seed = start_count and (lambda s: perception.measure(s, count_source=start_count).source(start_count))

    def on_step(t, states):
        rgb, _ = camera.render(states, segmentation=False)
        panels = [_label(rgb[0], f"t={t}")]
        if side_by_side:
            m = perception.measure(states, keep_images=True)
            found = contours.find_contours(m.prob[0], perception.contour_cfg, perception.roi)
            grey = np.repeat((np.clip(m.prob[0], 0, 1) * 255).astype(np.uint8)[..., None], 3, -1)
            overlay = contours.draw_overlay(m.rgb[0], found, color=(255, 0, 0), thickness=2)
            panels += [_label(grey, "HED"),
                       _label(overlay, f"contours {int(m.counts[0])}  visible {int(m.visible[0])}")]
        out.append(np.concatenate(panels, axis=1))

    try:
        rollout.run_episode(env, act, key, 1, on_step, start_count=seed)
    finally:
        camera.close()
        if perception is not None:
            perception.close()
    return out


def write_video(path: str, images: Sequence[np.ndarray], fps: float) -> None:
    """MP4 (H.264) or GIF, by the file suffix."""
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
    pretrained.add_flag(p)
    p.add_argument("--export-policy", metavar="OUT", default=None,
                   help="write the checkpoint's policy of --epoch to OUT/policy (checkpoint.load_checkpoint reads it "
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
    p.add_argument("--success", type=cli.at_least(1), default=None, metavar="N",
                   help="reach and push: also play N fresh episodes at once and print their success rate")
    return p


def success(env, act: rollout.Act, key, n: int) -> tuple[float, float, float]:
    """The share of n fresh episodes that end with the goal reached, and its 95% Wilson interval."""
    _, end, _ = rollout.rollout(env, act, key, n)
    k = int(np.asarray(env.is_success(end.obs["achieved_goal"], end.obs["desired_goal"])).sum())
    return (k / n, *wilson(k, n))


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95% Wilson score interval of k successes in n trials."""
    mid, half = (k + z * z / 2) / (n + z * z), z * np.sqrt(k * (n - k) / n + z * z / 4) / (n + z * z)
    return float(mid - half), float(mid + half)


def command(argv: Sequence[str] | None = None) -> str:
    """Parse, roll out, write; returns the output path. User errors exit with status 2, one line."""
    p = parser()
    a = p.parse_args(argv)
    try:
        shipped = pretrained.checkpoint_of(a)
        policy = a.policy or ("trained" if a.checkpoint else None)
        if policy is None:
            raise ValueError("pass --checkpoint DIR or --pretrained NAME, or --policy random|noop|sweep")
        if a.export_policy and policy != "trained":
            raise ValueError("--export-policy needs --checkpoint DIR (a trained policy)")
        for flag, value in (("--height", a.height), ("--width", a.width)):
            if value < 8:
                raise ValueError(f"{flag} must be at least 8, got {value}")
        if a.fps is not None and not 0 < a.fps < float("inf"):  # NaN fails too
            raise ValueError(f"--fps must be > 0 and finite, got {a.fps:g}")
        # a shipped policy's folder is the package's: its video goes to the working directory
        out = a.out or (f"play-{shipped.name}.mp4" if shipped else os.path.join(a.checkpoint, "play.mp4")
                        if a.checkpoint else f"play-{policy}.mp4")
        if not out.lower().endswith((".mp4", ".gif")):
            raise ValueError(f"--out must end in .mp4 or .gif, got {out!r}")
        if policy == "trained":
            if not a.checkpoint:
                raise ValueError("--policy trained needs --checkpoint DIR")
            if not os.path.isdir(a.checkpoint):
                raise ValueError(f"--checkpoint {a.checkpoint}: no such directory")
            env, train_cfg, ps, epoch = checkpoint.load_checkpoint(a.checkpoint, a.epoch)
            if a.export_policy:
                dest = checkpoint.export(a.checkpoint, epoch, a.export_policy)
                print(f"{PROG}: wrote epoch {epoch}'s policy to {dest}", file=sys.stderr)
                return dest
            act = make_policy(env, train_cfg).mean(ps)
            seen = checkpoint.measured_count(a.checkpoint, epoch)
        else:
            env = make_env(job.configs({"preset": a.preset}).env)  # the train command's checks and messages
            act = rollout.scripted_policy(policy, env)
            seen = None
        if a.success and env.cfg.task == "declutter":
            raise ValueError("--success is for reach and push; a declutter policy's measure is "
                             "experiments/objects_revealed.py")
    except checkpoint.DamagedCheckpoint as e:
        cli.fail(p.prog, f"{e}: pass --epoch {e.intact}" if e.intact is not None else e)
    except ValueError as e:
        cli.fail(p.prog, e)
    try:
        images = frames(env, act, jax.random.PRNGKey(a.seed), a.height, a.width, a.side_by_side, start_count=seen)
    except hed_flax.WeightsError as e:
        cli.fail(p.prog, e)
    write_video(out, images, a.fps or 1.0 / env.cfg.control_dt)
    print(f"{PROG}: wrote {len(images)} frames to {out}", file=sys.stderr)
    if a.success:
        rate, lo, hi = success(make_env(env.cfg, a.success), act, jax.random.PRNGKey(a.seed + 1), a.success)
        print(f"{PROG}: success {rate:.3f} [{lo:.3f}, {hi:.3f}] over {a.success} episodes", file=sys.stderr)
    return out


def main(argv: Sequence[str] | None = None) -> None:
    cli.compile_cache()
    command(argv)


if __name__ == "__main__":
    main()
    cli.ignore_signals_at_exit()
