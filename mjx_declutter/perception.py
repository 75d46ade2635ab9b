"""The perception loop of thesis §6.3 / Algorithm 3: render -> HED (device, one batch) -> OpenCV counts ->
``env.set_contours``, run on the host between compiled training epochs.

NOT a jittable module. The compiled epoch (ddpg_her.py) resets its envs at the start of every cycle and
returns no env state, so the loop measures scenes it rolls out itself: at each epoch end, every env slot
plays ``perceived_episodes`` episodes of the behaviour policy on fresh scenes. Each is rendered after its
reset (the starting count) and after its last step (or after every step, ``measure="step"``); the counts go
into the env state with ``env.set_contours``, and the measured episodes go into the HER buffer, where
``compute_reward`` sees the same quantities. docs/perception.md gives the episode semantics, what HER does
with the contour part of the goal, and the cost and reward density of each setting.

    loop = PerceptionLoop(env, train_cfg, PerceptionConfig())
    ts, metrics = loop(env, ts)          # the ``on_epoch_end`` hook of runner.run
"""
from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import functools
import os
import time
from typing import Callable, Literal, NamedTuple, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mjx_declutter import contours, ddpg_her, depth_count, hed_flax, replay, rollout, variants
from mjx_declutter.config import check_finite, option
from mjx_declutter.render import RENDERERS, RenderConfig, make_renderer

Measure = Literal["episode", "step"]
HedDtype = Literal["bfloat16", "float32"]
ContourMode = Literal["external", "list", "ccomp", "tree"]  # contours.MODES
Renderer = Literal["auto", "egl", "mjx"]  # render.RENDERERS
CountSource = Literal["contours", "visible", "depth_regions", "depth_edges", "depth_regions_fine"]
CountEvery = Literal["epoch", "episode"]
DEPTH_SOURCES = {  # count_source -> (depth_count source, its config)
    "depth_regions": ("regions", depth_count.DepthConfig()), "depth_edges": ("edges", depth_count.DepthConfig()),
    "depth_regions_fine": ("regions", depth_count.FINE)}
if any(c.colour is not None for _, c in DEPTH_SOURCES.values()):  # the program hands its callback depth alone
    raise AssertionError("a count source that reads colour needs the RGB images in make_device_measure's callback")
COUNT_SOURCES = ("contours", "visible", *DEPTH_SOURCES)


def count_depth(count_source: str, depth, plane, roi, rgb=None) -> np.ndarray:
    """The count of one of DEPTH_SOURCES for depth images (N, H, W): depth_count's count with that source's config."""
    kind, cfg = DEPTH_SOURCES[count_source]
    return depth_count.count(kind, depth, plane, roi, cfg, rgb)


@dataclasses.dataclass(frozen=True)
class PerceptionConfig:
    """The perception loop of the declutter task; train.py builds the CLI from these fields."""
    perceive: bool = option(True, "run the perception loop at every epoch end (declutter task); off: counts stay 0")
    render_height: int = option(240, "rows of the perception render (Table 7.3 sizes are HxW, e.g. 360x420)")
    render_width: int = option(320, "columns of the perception render")
    renderer: Renderer = option("auto", "auto: mjx when --impl resolves to warp on a GPU, else egl; egl: MuJoCo "
                                "OpenGL, env by env (the reference); mjx: Warp ray tracer, whole batch (--impl warp)")
    hed_dtype: HedDtype = option("bfloat16", "HED backbone precision (docs/hed.md: same counts as float32)")
    hed_batch: int = option(256, "images per HED call; larger batches are split (device memory)")
    contour_threshold: float = option(0.5, 'HED probability counted as edge (docs/hed.md, "Threshold")')
    contour_min_area: float = option(20.0, "smallest contour area counted, px^2 at 240x320 (scaled with the size)")
    contour_mode: ContourMode = option("external", "cv2 retrieval, counted inside the table-top ROI (render.table_roi)")
    measure: Measure = option("episode", "episode: render after reset and after the last step; step: after every step")
    perceived_episodes: int = option(1, "measured episodes per env slot per epoch, inserted into the HER buffer")
    perceive_explore: bool = option(True, "measured episodes use the training exploration (else the mean policy)")
    count_source: CountSource = option("contours", "count set_contours writes: HED contours; visible (the "
                                       "ground-truth oracle); depth_regions, depth_edges or "
                                       "depth_regions_fine (the depth render's counts, depth_count.py; fine: the "
                                       "thresholds chosen on training scenes)")
    demo_episodes: int = option(0, "measured episodes per env slot per epoch of "
                                "the scripted sweep, stored as demonstrations")
    count_every: CountEvery = option("epoch", "epoch: the thesis's loop measures perceived_episodes extra episodes "
                                     "on the host at each epoch end; episode: every episode the compiled epoch "
                                     "rolls out is measured after its reset and its last step, in the program "
                                     "(docs/perception.md, \"Cadence\")")

    def validate(self) -> "PerceptionConfig":
        check_finite(self)
        # RenderConfig's and ContourConfig's bounds, in the fields' own names (named_flags makes them flags)
        for name, ok, bound in (("render_height", self.render_height >= 8, ">= 8"),
                                ("render_width", self.render_width >= 8, ">= 8"),
                                ("contour_threshold", 0 < self.contour_threshold < 1, "in (0, 1)"),
                                ("contour_min_area", self.contour_min_area >= 0, ">= 0")):
            if not ok:
                raise ValueError(f"{name} must be {bound}, got {getattr(self, name)}")
        self.contour_config().validate()
        if self.hed_batch < 1 or self.perceived_episodes < 1:
            raise ValueError(f"hed_batch and perceived_episodes must be >= 1, got {self.hed_batch}, "
                             f"{self.perceived_episodes}")
        if self.demo_episodes < 0:
            raise ValueError(f"demo_episodes must be >= 0, got {self.demo_episodes}")
        if self.measure not in ("episode", "step"):
            raise ValueError(f"measure must be 'episode' or 'step', got {self.measure!r}")
        if self.renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {RENDERERS}, got {self.renderer!r}")
        if self.hed_dtype not in ("bfloat16", "float32"):
            raise ValueError(f"hed_dtype must be bfloat16 or float32, got {self.hed_dtype!r}")
        if self.count_source not in COUNT_SOURCES:
            raise ValueError(f"count_source must be one of {COUNT_SOURCES}, got {self.count_source!r}")
        if self.count_every not in ("epoch", "episode"):
            raise ValueError(f"count_every must be 'epoch' or 'episode', got {self.count_every!r}")
        if self.count_every == "episode" and (self.measure == "step" or self.demo_episodes):
            flag = "measure step" if self.measure == "step" else f"demo_episodes {self.demo_episodes}"
            raise ValueError(f"{flag} is the epoch-end loop's: it needs count_every epoch")
        return self

    def contour_config(self) -> contours.ContourConfig:
        return contours.ContourConfig(threshold=self.contour_threshold, min_area=self.contour_min_area,
                                      mode=self.contour_mode)


def check_count_source(env_cfg, cfg: PerceptionConfig) -> bool:
    """Whether the env writes its own count (EnvConfig.ray_count); ValueError if the loop would write one too."""
    env_counts = getattr(env_cfg, "ray_count", 0) > 0
    if env_counts and cfg.count_source != "contours":
        raise ValueError(f"count_source {cfg.count_source} and ray_count {env_cfg.ray_count} both set the "
                         "rewarded count; pick one")
    return env_counts


class Measurement(NamedTuple):
    counts: np.ndarray   # (N,) int32 HED contour counts
    visible: np.ndarray  # (N,) ground-truth visible objects (segmentation render)
    rgb: Optional[np.ndarray] = None   # (N, H, W, 3) uint8, when asked for
    prob: Optional[np.ndarray] = None  # (N, H, W) float32 HED maps, when asked for
    depth_count: Optional[np.ndarray] = None  # (N,) int32 count of a depth count_source, when it is one

    def source(self, count_source: CountSource) -> np.ndarray:
        """The count that PerceptionConfig.count_source writes into the env state."""
        if count_source in DEPTH_SOURCES:
            return self.depth_count
        return self.visible if count_source == "visible" else self.counts


class Perception:
    """render (robot hidden) -> HED on the device -> contour counts, for a batch of env states.

    NOT a jittable class: it owns an OpenGL (or Warp) render context. ``seconds`` accumulates render/hed/count time.
    """

    def __init__(self, env, cfg: PerceptionConfig = PerceptionConfig(), params=None, hide_robot: bool = True):
        self.cfg = cfg.validate()
        self.renderer = make_renderer(env, RenderConfig(cfg.render_height, cfg.render_width, hide_robot=hide_robot),
                                      cfg.renderer)
        params = hed_flax.load_params() if params is None else params
        self.hed = hed_flax.make_hed_fn(params, jnp.dtype(cfg.hed_dtype))
        self.contour_cfg = cfg.contour_config()
        # Counted inside the table top only: the table's outline would otherwise enclose every object.
        self.roi = self.renderer.table_roi()
        self.seconds = collections.Counter()

    @functools.cached_property
    def plane(self) -> np.ndarray:
        """The empty table top's depth at each pixel (depth_count.table_depth: the static camera's calibration),
        made when a depth count is first asked for."""
        return depth_count.table_depth(self.renderer.model, self.renderer.camera, self.cfg.render_height,
                                       self.cfg.render_width)

    def close(self):
        self.renderer.close()

    def edges(self, rgb: np.ndarray) -> np.ndarray:
        """HED maps (N, H, W) for uint8 RGB (N, H, W, 3), in chunks of hed_batch (the last one padded, so
        one batch shape compiles)."""
        n = rgb.shape[0]
        chunk = min(self.cfg.hed_batch, n)
        out = []
        for i in range(0, n, chunk):
            part = rgb[i:i + chunk]
            pad = chunk - part.shape[0]
            if pad:
                part = np.concatenate([part, np.repeat(part[-1:], pad, 0)])
            out.append(np.asarray(self.hed(part))[:chunk - pad])
        return np.concatenate(out)

    def measure(self, states, keep_images: bool = False, count_source: CountSource = "contours") -> Measurement:
        """Counts and ground-truth visibility for a batch of env states (leading axis N); a depth ``count_source``
        also renders depth and counts it (Measurement.depth_count)."""
        depth_source = count_source in DEPTH_SOURCES
        t0 = time.perf_counter()
        rgb, seg, depth = (self.renderer.render_rgbd(states) if depth_source else
                           (*self.renderer.render(states), None))
        t1 = time.perf_counter()
        prob = self.edges(rgb)
        t2 = time.perf_counter()
        counts = contours.count_contours(prob, self.contour_cfg, self.roi)
        camera = count_depth(count_source, depth, self.plane, self.roi, rgb) if depth_source else None
        t3 = time.perf_counter()
        self.seconds.update(render=t1 - t0, hed=t2 - t1, count=t3 - t2)
        visible = self.renderer.visible_objects(seg)
        return Measurement(counts, visible, rgb if keep_images else None, prob if keep_images else None, camera)


# ------------------------------------------------------------------------- inside the compiled epoch
class DeviceMeasure(NamedTuple):
    """``measure(states) -> (count, stats)`` inside a compiled program (make_train's ``measure``): the render (the
    Warp ray tracer on the device, or EGL through one host callback), HED on the device in chunks of hed_batch,
    and the OpenCV count through one host callback over all cores. ``count`` is what count_source writes with
    set_contours; ``stats`` holds the HED ``contours`` and the ground-truth ``visible`` objects, each (…, N)."""
    measure: Callable
    perception: "Perception"

    def close(self):
        self.perception.close()


def make_device_measure(env, cfg: PerceptionConfig = PerceptionConfig(), params=None,
                        perception: "Perception | None" = None) -> DeviceMeasure:
    """The device-side twin of ``Perception.measure`` (the reference, tests/test_perception.py checks they agree)."""
    p = perception or Perception(env, cfg, params)
    workers = concurrent.futures.ThreadPoolExecutor(os.cpu_count() or 1)  # OpenCV releases the GIL
    depth_source = cfg.count_source in DEPTH_SOURCES

    def on_host(count):  # count(images) -> (n,) over the images' leading axes, spread over the host's cores
        def run(images):
            flat = images.reshape(-1, *images.shape[-2:])
            parts = np.array_split(np.arange(len(flat)), min(len(flat), os.cpu_count() or 1))
            counts = workers.map(lambda idx: count(flat[idx]), parts)
            return np.concatenate(list(counts)).reshape(images.shape[:-2]).astype(np.int32)
        return lambda images: jax.pure_callback(run, jax.ShapeDtypeStruct(images.shape[:-2], jnp.int32), images,
                                                vmap_method="expand_dims")

    count_contours = on_host(lambda prob: contours.count_contours(prob, p.contour_cfg, p.roi))
    count_source_depth = on_host(lambda depth: count_depth(cfg.count_source, depth, p.plane, p.roi)) \
        if depth_source else None  # depth alone: no DEPTH_SOURCES config reads colour (checked where they are listed)

    def measure(states):
        rgb, seg, *depth = p.renderer.render_traced(states, depth=depth_source)
        prob = _chunked(p.hed, rgb, cfg.hed_batch)
        stats = {"contours": count_contours(prob), "visible": p.renderer.visible_traced(seg)}
        if depth_source:
            stats[cfg.count_source] = count_source_depth(depth[0])
        return stats.get(cfg.count_source, stats["contours"]), stats

    return DeviceMeasure(measure, p)


def _chunked(fn, x, chunk: int):
    """fn over the leading axis of x in chunks of ``chunk`` (the last padded), one compiled chunk in a loop."""
    n = x.shape[0]
    chunk = min(chunk, n)
    pad = -n % chunk
    xs = jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]) if pad else x
    out = jax.lax.map(fn, xs.reshape(-1, chunk, *x.shape[1:]))
    return out.reshape(-1, *out.shape[2:])[:n]


# ---------------------------------------------------------------------------------- the loop
class PerceptionLoop:
    """The ``on_epoch_end(env, ts) -> (ts, metrics)`` hook of runner.run for the declutter task.

    NOT a pure jittable class: the host loop over the T steps of a measured episode, with a render -> HED ->
    count at the measurement points, then one jitted insert of the measured episodes into the HER buffer.
    Pass ``layout=trainer.layout`` when make_train was given a mesh other than its default (every device).

    ``runs`` K > 1 makes it the hook of a K-run program (make_train's ``runs``): it takes the program's state and
    plays every run's measured episodes at once, each jitted piece vmapped over the run axis and each measurement
    one render/HED/count batch of K x N images, and returns a list of K metrics dicts. Run i's episodes, buffer and
    metrics are those of the one-run loop on run i's state (tests/test_multi_run.py). ``run_cfgs``: the runs'
    TrainConfigs where they differ in values (make_train's; variants.py).
    """

    def __init__(self, env, train_cfg, cfg: PerceptionConfig = PerceptionConfig(), params=None,
                 perception: Perception | None = None, layout: replay.Layout | None = None, runs: int = 1,
                 run_cfgs: Sequence = ()):
        self.env, self.train_cfg, self.cfg, self.runs = env, train_cfg, cfg.validate(), runs
        # EnvConfig.ray_count: the env counts at reset and every step itself, and the loop only observes.
        self.env_counts = check_count_source(env.cfg, cfg)
        self.perception = perception or Perception(env, cfg, params)
        ddpg_her.check_env(env, train_cfg, rollout.demo_policy(env, train_cfg))
        self.policy = ddpg_her.make_policy(env, train_cfg, cfgs=run_cfgs)
        tc, policy = train_cfg, self.policy
        n, horizon = env.num_envs, env.episode_length
        self.n, self.horizon = n, horizon
        # measure="episode": the steps before the last one measure nothing, so they run as one compiled scan
        # (one dispatch instead of T-1; on a GPU shared by several runs, the dispatches dominated the hook)
        self.scanned = horizon - 1 if self.cfg.measure == "episode" else 0
        sweep = rollout.sweep_policy(env)
        # The trainer's replay layout (Trainer.layout); make_train's default mesh spans every device.
        layout = replay.Layout(jax.device_count(), n) if layout is None else layout

        def play(demo):  # (ts, states, noise, key, explore) -> (next states, action, with --dagger the sweep's)
            def step(ts, states, noise, key, explore):
                u = policy.act(ts, states.obs, noise, key, explore)
                label = sweep(states, key) * policy.max_u if tc.dagger else None
                return jax.vmap(env.step)(states, u / policy.max_u), u, label

            def demo_step(ts, states, noise, key, explore):  # the scripted sweep, its actions in the learner's units
                a = sweep(states, key)
                return jax.vmap(env.step)(states, a), a * policy.max_u, a * policy.max_u
            return demo_step if demo else step

        def begin(key):  # the episode's scenes and keys
            k_reset, k_noise, k_steps, k_her = jax.random.split(key, 4)
            return jax.vmap(env.reset)(jax.random.split(k_reset, n)), policy.new_noise(k_noise, n), k_steps, k_her

        def scan_steps(ts, states, noise, k_steps, explore, demo):  # steps with no measurement in between
            def body(states, k):
                states, u, label = play(demo)(ts, states, noise, k, explore)
                return states, (states.obs, u, self._info(states, demo, label))
            return jax.lax.scan(body, states, jax.random.split(k_steps, horizon)[:self.scanned])

        def step_at(ts, states, noise, k_steps, t, explore, demo):  # step t, whose end is measured
            return play(demo)(ts, states, noise, jax.random.split(k_steps, horizon)[t], explore)

        def assemble(first, parts):  # the start's obs and time-major (obs, u, info) parts -> episodes, blowups, stats
            cat = lambda *x: jnp.moveaxis(jnp.concatenate(x), 0, 1)  # (T, N, ...) -> (N, T, ...)
            o = jax.tree.map(cat, jax.tree.map(lambda x: x[None], first), *(p[0] for p in parts))
            us, info = jax.tree.map(cat, *(p[1:] for p in parts))
            episodes = replay.Episodes(obs=o["observation"], ag=o["achieved_goal"], g=o["desired_goal"][:, :-1],
                                       u=us, info={k: v for k, v in info.items() if k != "blowup"})
            return episodes, info["blowup"], self._episode_stats(episodes, info["blowup"])

        def store(ts, episodes, blowup, key):
            ts = ddpg_her.store_episodes(ts, episodes, blowup, key, tc, layout, run_cfgs)
            return ts.replace(env_steps=ts.env_steps + n * horizon)

        # each piece takes one run's values; in a K-run program it is vmapped over their leading run axis
        lift = (lambda f, axes: f) if runs == 1 else variants.run_vmap
        self._begin = jax.jit(lift(begin, 0))
        self._fold = jax.jit(lift(jax.random.fold_in, (0, None)))
        part = lambda states, u, label, demo: jax.tree.map(lambda x: x[None],
                                                           (states.obs, u, self._info(states, demo, label)))
        with_demo = lambda f, axes: jax.jit(  # demo (the last argument) picks the program: bound before the vmap
            lambda *a: lift(functools.partial(f, demo=a[-1]), axes)(*a[:-1]), static_argnums=len(axes))
        self._scan = with_demo(scan_steps, (0, 0, 0, 0, None))
        self._step_at = with_demo(step_at, (0, 0, 0, 0, None, None))
        self._part = with_demo(part, (0, 0, 0))
        self._set = jax.jit(lift(jax.vmap(env.set_contours), (0, 0)))
        self._assemble = jax.jit(lift(assemble, (0, 0)))
        self._store = jax.jit(lift(store, (0, 0, 0, 0)), donate_argnums=0)
        self._flat = jax.jit(lambda s: jax.tree.map(lambda x: x.reshape((runs * n,) + x.shape[2:]), s))  # 0-size too

    def close(self):
        self.perception.close()

    def __call__(self, env, ts):
        """(ts, metrics): a dict of the run's perception/* metrics, or with ``runs`` K a list of K."""
        t0 = time.perf_counter()
        self.perception.seconds.clear()
        learner, demos = [], []
        for k in range(self.cfg.perceived_episodes):  # ts.key advances every epoch, not with the episodes stored
            ts, s = self._episode(ts, self._fold(ts.key, 0x9E5CE + k))
            learner.append(s)
        for k in range(self.cfg.demo_episodes):  # logged apart: the perception/* stats stay the learner's
            ts, s = self._episode(ts, self._fold(ts.key, 0xDE70 + k), demo=True)
            demos.append(s)
        sec, total = self.perception.seconds, time.perf_counter() - t0
        outs = []
        for i in range(self.runs):
            run = [s[i] for s in learner]
            out = {f"perception/{k}": float(np.mean([s[k] for s in run])) for k in run[0] if k != "contours_max"}
            out["perception/contours_max"] = float(max(s["contours_max"] for s in run))
            demo = [s[i] for s in demos]
            for k in ("return", "revealed", "contour_gain", "blowup_rate") if demo else ():
                out[f"perception/demo/{k}"] = float(np.mean([s[k] for s in demo]))
            out.update({f"perception/{k}_s": float(sec[k]) for k in ("render", "hed", "count")})
            out["perception/total_s"] = total
            outs.append(out)
        return ts, outs[0] if self.runs == 1 else outs

    def episode(self, ts, key, explore: bool | None = None, demo: bool = False):
        """One measured episode in every env slot (of every run: ``key`` then holds a key per run), of the
        behaviour policy or (``demo``) of the scripted sweep; returns (ts with the episodes stored, stats), the
        stats a list of one dict per run for ``runs`` K > 1."""
        ts, stats = self._episode(ts, key, explore, demo)
        return ts, stats[0] if self.runs == 1 else stats

    def _episode(self, ts, key, explore: bool | None = None, demo: bool = False):
        """``episode``, its stats a list of one dict per run whatever the number of runs."""
        explore = jnp.asarray(self.cfg.perceive_explore if explore is None else explore)
        states, noise, k_steps, k_her = self._begin(key)
        start = self._measure(states)
        states = self._written(states, start)
        first, parts, end = states.obs, [], start
        if self.scanned:
            states, part = self._scan(ts, states, noise, k_steps, explore, demo)
            parts.append(part)
        for t in range(self.scanned, self.horizon):
            states, u, label = self._step_at(ts, states, noise, k_steps, t, explore, demo)
            end = self._measure(states)
            states = self._written(states, end)
            parts.append(self._part(states, u, label, demo))
        episodes, blowup, stats = self._assemble(first, parts)
        stats = jax.device_get(stats)
        shardings = jax.tree.map(lambda x: x.sharding, ts)
        ts = jax.device_put(self._store(ts, episodes, blowup, k_her), shardings)  # as the compiled epoch expects
        blowup = np.asarray(blowup)
        if self.runs == 1:
            return ts, [self._host_stats(stats, start, end, blowup)]
        run = lambda m, i: m._replace(**{f: v[i] for f, v in m._asdict().items() if v is not None})
        return ts, [self._host_stats({k: v[i] for k, v in stats.items()}, run(start, i), run(end, i), blowup[i])
                    for i in range(self.runs)]

    def _measure(self, states) -> Measurement:
        """perception.measure of every env (of every run, as one batch), its counts shaped as the envs are."""
        m = self.perception.measure(states if self.runs == 1 else self._flat(states),
                                    count_source=self.cfg.count_source)
        if self.runs == 1:
            return m
        return m._replace(**{f: np.reshape(v, (self.runs, self.n)) for f, v in m._asdict().items()
                             if v is not None and f in ("counts", "visible", "depth_count")})

    def _written(self, states, m: Measurement):
        """The states with the measured count written in (set_contours), unless the env counts for itself."""
        return states if self.env_counts else self._set(states, jnp.asarray(m.source(self.cfg.count_source)))

    def _host_stats(self, stats: dict, start: Measurement, end: Measurement, blowup: np.ndarray) -> dict:
        """One run's episode stats: the device's, and the counts of its scenes that did not blow up."""
        ok = ~blowup.any(1)  # a blown-up scene's render says nothing about decluttering
        ok = ok if ok.any() else np.ones_like(ok)
        mean = lambda x: float(np.mean(x[ok]))
        stats.update(contours_start=mean(start.counts), contours=mean(end.counts),
                     contours_max=float(end.counts[ok].max()), contour_gain=mean(end.counts - start.counts),
                     visible_start=mean(start.visible), visible_end=mean(end.visible),
                     revealed=mean(end.visible - start.visible))
        src = self.cfg.count_source
        if src in DEPTH_SOURCES:  # the rewarded count, beside the HED and ground-truth ones
            stats.update({f"{src}_start": mean(start.depth_count), f"{src}_end": mean(end.depth_count),
                          f"{src}_gain": mean(end.depth_count - start.depth_count)})
        return stats

    def _info(self, states, demo, label):
        """What a measured transition stores of its info (ddpg_her.stored_info), and its blowup flag."""
        blowup = states.info.get("blowup", jnp.zeros(self.n, bool))
        return {**ddpg_her.stored_info(self.env, self.train_cfg, states.info, demo, label), "blowup": blowup}

    def _episode_stats(self, episodes, blowup):
        """Return, success and reward terms of the measured episodes, as the learner's reward sees them
        (compute_reward(ag_{t+1}, g_t, info_t), before HER relabelling)."""
        env = self.env
        valid = replay.episode_valid(episodes, blowup).astype(jnp.float32)
        w = jnp.maximum(valid.sum(), 1.0)
        ag2 = episodes.ag[:, 1:]
        r = env.compute_reward(ag2, episodes.g, episodes.info)
        out = {"return": (r.sum(1) * valid).sum() / w, "blowup_rate": 1.0 - valid.mean(),
               "success_rate": (env.is_success(episodes.ag[:, -1], episodes.g[:, -1]) * valid).sum() / w}
        if hasattr(env, "compute_terms") and env.cfg.task == "declutter":
            for name, v in env.compute_terms(ag2, episodes.g, episodes.info).items():
                out[f"reward/{name}"] = (v.mean(1) * valid).sum() / w
        return out
