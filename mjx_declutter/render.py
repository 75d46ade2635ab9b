"""Host-side rendering of batched env states with MuJoCo's own renderer.

This is NOT a jittable module: it runs between compiled epochs (thesis §6.3, "we only collect this information
once every epoch"). One call copies the whole batch of MJX states to the host once, then for each env writes
its state into an `MjData` (`DeclutterEnv.write_mujoco`), runs `mj_forward` and renders from the scene camera
with the robot's geom group hidden. Hiding the arm stands for the thesis's "the arm moves away after each
rollout to obtain a view of the table" (§5.1) without moving it.

Ground-truth visibility comes from the segmentation render: the number of pixels each object shows. An object
is *visible* when it shows at least `min_pixels` pixels. The default, 10 pixels at 240×320, is about a quarter
of the unoccluded image of the smallest object the presets place; it is scaled with the image area so that a
larger render does not change which objects count as visible.

`MjxBatchRenderer` offers the same interface on MJX's Warp ray tracer: the whole batch in one call on the
device, for the Warp backend (`--renderer mjx`, docs/perception.md "GPU batch renderer"). EGL stays the reference.
"""
from __future__ import annotations

import concurrent.futures
import copy
import dataclasses
import functools
from typing import NamedTuple

import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_declutter import config, scene
from mjx_declutter.camera import CAMERA, MIN_PIXELS, REF_AREA, ROBOT_GROUP, fixed_on_world, pinhole



@dataclasses.dataclass(frozen=True)
class RenderConfig:
    height: int = 240  # image rows
    width: int = 320  # image columns
    camera: str = CAMERA  # the static camera opposite the arm, pitched 45°
    hide_robot: bool = True  # hide geom group ROBOT_GROUP (the arm "moves away" for the view)
    min_pixels: float = MIN_PIXELS  # pixels an object must show at 240x320 to count as visible (scaled by area)
    roi_margin: float = 6.0  # pixels at 240 rows (scaled) the table-top region of interest stays inside its edge

    def validate(self):
        if self.height < 8 or self.width < 8:
            raise ValueError(f"render size must be at least 8x8, got {self.height}x{self.width}")


def batch_size(states) -> int:
    """Envs in a batch of states; 0 for one unbatched state."""
    return int(np.shape(states.done)[0]) if np.ndim(states.done) else 0


class BatchRenderer:
    """Renders RGB and per-object segmentation for a batch of env states.

    NOT a jittable class: it owns an OpenGL context and a private copy of the env's MjModel.
    """

    def __init__(self, env, cfg: RenderConfig = RenderConfig()):
        self._setup(env, cfg)
        self._renderer = mujoco.Renderer(self.model, cfg.height, cfg.width)
        self._worker = None  # render_traced's thread and its own GL context, model and data (made on first use)

    def _setup(self, env, cfg: RenderConfig):
        """Everything but the renderer itself: private model, camera, hidden groups, object lookup."""
        cfg.validate()
        self.env, self.cfg = env, cfg
        # A private model: write_mujoco may set per-env sizes and colours, which must not leak into env.mj_model.
        self.model = copy.copy(env.mj_model)
        glob = self.model.vis.global_
        glob.offwidth, glob.offheight = max(glob.offwidth, cfg.width), max(glob.offheight, cfg.height)
        self.data = mujoco.MjData(self.model)
        cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, cfg.camera)
        if cam < 0:
            raise ValueError(f"scene has no camera named {cfg.camera!r}")
        self.camera = cam
        self.option = mujoco.MjvOption()
        if cfg.hide_robot:
            self.option.geomgroup[ROBOT_GROUP] = 0
        self.n_objects = int(env.n_objects)
        self.geom_to_object = self._geom_to_object()
        self.min_pixels = cfg.min_pixels * cfg.height * cfg.width / REF_AREA

    def _geom_to_object(self) -> np.ndarray:
        """Lookup from geom id to object index (obj{i} bodies), -1 for everything else."""
        lut = np.full(self.model.ngeom + 1, -1, np.int32)  # last slot: background (-1 ids)
        for i in range(self.n_objects):
            body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"obj{i}")
            if body < 0:
                raise ValueError(f"scene has no body obj{i}")
            lut[:-1][self.model.geom_bodyid == body] = i
        return lut

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if getattr(self, "_worker", None) is not None:
            pool, (renderer, _, _) = self._worker
            pool.submit(renderer.close).result()  # a GL context is closed on the thread it is current on
            pool.shutdown()
            self._worker = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def render(self, states, segmentation: bool = True):
        """Renders a batch of env states.

        Returns (rgb, seg): rgb is uint8 (N, H, W, 3); seg is int32 (N, H, W) holding the object index shown at
        each pixel, or -1 for table, floor and background (None when segmentation=False). An unbatched state
        renders as a batch of one.
        """
        return self._render_host(self._host(states), segmentation)[:2]

    def render_rgbd(self, states):
        """(rgb, seg, depth) of a batch of env states: ``render``'s two and the depth image, float32 (N, H, W), in
        metres along the camera's optical axis (MuJoCo's depth render, linearised), from the same pose."""
        return self._render_host(self._host(states), True, depth=True)

    @staticmethod
    def _host(states):
        host = jax.device_get(written(states))  # only what write_mujoco reads comes to the host
        if np.ndim(host.data.time) == 0:
            host = jax.tree.map(lambda x: np.asarray(x)[None], host)
        return host

    def render_traced(self, states, depth: bool = False):
        """``render`` inside a compiled program: (rgb, seg) as arrays, and the depth with ``depth``, the batch
        (leading axes) rendered on the host by one callback. Under a further vmap (make_train's runs) the callback
        gets every run's envs."""
        h, w = self.cfg.height, self.cfg.width
        lead = jnp.shape(states.data.time)
        shapes = (jax.ShapeDtypeStruct((*lead, h, w, 3), jnp.uint8), jax.ShapeDtypeStruct((*lead, h, w), jnp.int32))
        shapes += (jax.ShapeDtypeStruct((*lead, h, w), jnp.float32),) if depth else ()

        def host(part):
            # A vmap adds a leading axis to every leaf, of size 1 where that leaf is the same for every member (the
            # time of a program's runs, say): broadcast the leaves to the batch that the batched ones span.
            k = np.ndim(part.data.time)
            shape = np.broadcast_shapes(*(np.shape(x)[:k] for x in jax.tree.leaves(part)))
            n = int(np.prod(shape))  # not -1: a leaf may be empty (act, for no actuators with state)
            flat = jax.tree.map(lambda x: np.reshape(np.broadcast_to(x, (*shape, *np.shape(x)[k:])),
                                                     (n, *np.shape(x)[k:])), part)
            pool, own = self._render_worker()
            out = pool.submit(self._render_host, flat, True, *own, depth=depth).result()
            return tuple(x.reshape(*shape, *x.shape[1:]) for x in out[:len(shapes)])

        return jax.pure_callback(host, shapes, written(states), vmap_method="expand_dims")

    def _render_worker(self):
        """The thread that renders for render_traced: XLA runs callbacks on threads of its own, and a GL context
        is current on one thread only. It keeps its own context, model and data."""
        if self._worker is None:
            pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="render")
            model = copy.copy(self.model)
            make = lambda: mujoco.Renderer(model, self.cfg.height, self.cfg.width)
            self._worker = pool, (pool.submit(make).result(), model, mujoco.MjData(model))
        return self._worker

    def _render_host(self, host, segmentation: bool, r=None, model=None, data=None, depth: bool = False):
        """(rgb, seg, depth) of a batch of ``Written`` states (NumPy, leading axis N), rendered env by env with
        renderer ``r`` on ``model`` and ``data`` (default: this one's own, on the thread that made it); seg and
        depth are None unless asked for."""
        r, model, data = (self._renderer, self.model, self.data) if r is None else (r, model, data)
        n = int(np.shape(host.data.time)[0])
        h, w = self.cfg.height, self.cfg.width
        rgb = np.empty((n, h, w, 3), np.uint8)
        seg = np.empty((n, h, w), np.int32) if segmentation else None
        dep = np.empty((n, h, w), np.float32) if depth else None
        for i in range(n):
            state_i = jax.tree.map(lambda x: x[i], host)
            self.env.write_mujoco(state_i, model, data)
            mujoco.mj_forward(model, data)
            r.update_scene(data, camera=self.camera, scene_option=self.option)
            rgb[i] = r.render()
            if segmentation:
                r.enable_segmentation_rendering()
                r.update_scene(data, camera=self.camera, scene_option=self.option)
                ids = r.render()
                r.disable_segmentation_rendering()
                geom = np.where(ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids[..., 0], -1)
                seg[i] = self.geom_to_object[geom]
            if depth:
                r.enable_depth_rendering()
                r.update_scene(data, camera=self.camera, scene_option=self.option)
                dep[i] = r.render()
                r.disable_depth_rendering()
        return rgb, seg, dep

    def table_roi(self) -> np.ndarray:
        """bool (H, W): the table top's image, shrunk by `roi_margin`, where contours are counted.

        Without it the table's own outline encloses every object, so an external-contour count sees one
        table and the floor tiles whatever the clutter (docs/perception.md). The camera is static, so the
        region is the projection of the four table-top corners through the pinhole of `camera`.
        """
        h, w = self.cfg.height, self.cfg.width
        pos, rot, f = pinhole(self.model, self.camera, h)
        corners = []
        for sx, sy in ((-1, -1), (-1, 1), (1, 1), (1, -1)):
            world = np.array([scene.TABLE_POS[0] + sx * scene.TABLE_HALF[0],
                              scene.TABLE_POS[1] + sy * scene.TABLE_HALF[1], scene.TABLE_TOP])
            x, y, z = rot.T @ (world - pos)  # camera frame: x right, y up, looking along -z
            corners.append((w / 2 + f * x / -z, h / 2 - f * y / -z))
        mask = np.zeros((h, w), np.uint8)
        cv2.fillConvexPoly(mask, np.round(np.array(corners) * 16).astype(np.int32), 1, cv2.LINE_8, 4)
        margin = int(round(self.cfg.roi_margin * h / 240))
        if margin > 0:
            mask = cv2.erode(mask, np.ones((2 * margin + 1, 2 * margin + 1), np.uint8), borderValue=0)
        return mask.astype(bool)

    def visible_pixels(self, seg) -> np.ndarray:
        """Pixels each object shows: int (N, n_objects)."""
        return np.asarray(visible_pixels(jnp.asarray(seg), self.n_objects))

    def visible_objects(self, seg) -> np.ndarray:
        """Number of objects showing at least `min_pixels` pixels: int (N,)."""
        return np.asarray(self.visible_traced(jnp.asarray(seg)))

    def visible_traced(self, seg: jax.Array) -> jax.Array:
        """``visible_objects`` of traced segmentations (…, H, W), inside a compiled program."""
        return (visible_pixels(seg, self.n_objects) >= self.min_pixels).sum(-1).astype(jnp.int32)


class Kinematics(NamedTuple):
    """What `write_mujoco` reads of an env's MJX data."""
    qpos: jax.Array
    qvel: jax.Array
    act: jax.Array
    ctrl: jax.Array
    mocap_pos: jax.Array
    mocap_quat: jax.Array
    qacc_warmstart: jax.Array
    time: jax.Array


class Written(NamedTuple):
    """The part of env states that `write_mujoco` reads (data, the episode's scene and look): what a host render needs,
    a small share of the whole state (contacts, constraint rows and the Warp buffers stay on the device)."""
    data: Kinematics
    info: dict


def written(states) -> Written:
    d = states.data
    info = {k: states.info[k] for k in ("scene", "look") if k in states.info}
    return Written(Kinematics(*(getattr(d, f) for f in Kinematics._fields)), info)


@functools.partial(jax.jit, static_argnums=1)
def visible_pixels(seg: jax.Array, n_objects: int) -> jax.Array:
    """Pixels each object shows in segmentations (…, H, W) of object indices (−1: none): int32 (…, n_objects)."""
    flat = seg.reshape(-1, seg.shape[-2] * seg.shape[-1])
    counts = jax.vmap(lambda s: jnp.bincount(s + 1, length=n_objects + 1))(flat)[:, 1:]
    return counts.reshape(*seg.shape[:-2], n_objects).astype(jnp.int32)


# ------------------------------------------------------------------------------- GPU batch renderer (Warp)
RENDERERS = ("auto", "egl", "mjx")


def resolve_renderer(renderer: str, impl: str) -> str:
    """"egl" or "mjx" for a renderer name and the env's resolved impl: "auto" is mjx when the Warp backend steps
    the envs on a GPU (the fast path: the batch renders where it lives), egl otherwise (the reference)."""
    if renderer not in RENDERERS:
        raise ValueError(f"renderer must be one of {RENDERERS}, got {renderer!r}")
    if renderer != "auto":
        return renderer
    return "mjx" if impl == "warp" and config.warp_installed() and jax.default_backend() == "gpu" else "egl"


def check_mjx_renderer(impl: str) -> None:
    """Raises a one-line ValueError unless the 'mjx' renderer can run: env impl 'warp' and warp-lang."""
    if impl != "warp":
        raise ValueError(f"renderer 'mjx' needs the Warp backend (--impl warp), got impl {impl!r}; "
                         "or use --renderer egl")
    if not config.warp_installed():
        raise ValueError("renderer 'mjx' needs warp-lang: pip install 'mjx-declutter[warp]' (or use --renderer egl)")


def make_renderer(env, cfg: RenderConfig = RenderConfig(), renderer: str = "egl"):
    """BatchRenderer ('egl', MuJoCo's OpenGL, the reference) or MjxBatchRenderer ('mjx', Warp, all envs at once);
    'auto' picks by the env's backend (resolve_renderer)."""
    renderer = resolve_renderer(renderer, getattr(env, "impl", "jax"))
    return MjxBatchRenderer(env, cfg) if renderer == "mjx" else BatchRenderer(env, cfg)


class MjxBatchRenderer(BatchRenderer):
    """BatchRenderer's interface on MJX's Warp ray tracer (`mjx.render_with_segmentation`): the whole batch
    in one jitted call on the JAX device, no per-env host copy.

    Needs the env's Warp backend (impl='warp') and warp-lang. NOT a jittable class: Warp fixes the world
    count of a render context, so it keeps one context and one compiled render per batch size. The robot is
    hidden by leaving its geom group out of the ray tracer's BVH; kinematics is recomputed from qpos (a
    stepped state holds the pre-integration poses); the camera and light are static, so their poses are
    MuJoCo C's. `options` go to `mjx.create_render_context` (e.g. samples_per_pixel; docs/perception.md).
    """

    def __init__(self, env, cfg: RenderConfig = RenderConfig(), **options):
        check_mjx_renderer(getattr(env, "impl", "jax"))
        self._setup(env, cfg)
        self._renderer = None
        m = self.model
        if not fixed_on_world(m, self.camera, lights=True):
            raise ValueError("renderer 'mjx' needs a fixed camera and lights on the world body")
        d = mujoco.MjData(m)
        mujoco.mj_forward(m, d)
        self._static = (d.cam_xpos.copy(), d.cam_xmat.reshape(-1, 3, 3).copy(), d.light_xpos.copy(),
                        d.light_xdir.copy())
        self._groups = [g for g in range(mujoco.mjNGROUP) if self.option.geomgroup[g]]
        # OpenGL's shadows are hard: a shadowed point gets none of the light (the closest match, perception.md).
        self.options = {"use_shadows": True, "shadow_light_fraction": 0.0, **options}
        self._compiled = {}  # (batch size (0: unbatched), depth) -> (render context, jitted render)

    def close(self):
        self._compiled.clear()

    def _render_fn(self, n: int, depth: bool = False):
        """The jitted render of n states (0: one unbatched state): (rgb, seg), and the depth with ``depth``."""
        if (n, depth) in self._compiled:
            return self._compiled[n, depth][1]
        from mujoco import mjx  # here: imported first outside env.py, MJX prints "Failed to import warp"
        cfg, env = self.cfg, self.env
        rc = mjx.create_render_context(self.model, nworld=max(n, 1), cam_res=(cfg.width, cfg.height),
                                       render_rgb=True, render_depth=depth, render_seg=True,
                                       enabled_geom_groups=self._groups, cam_active=[cfg.camera],
                                       **self.options)
        ctx = rc.pytree()
        cam_xpos, cam_xmat, light_xpos, light_xdir = self._static
        lut = jnp.asarray(self.geom_to_object)
        npix, ngeom = cfg.height * cfg.width, self.model.ngeom

        look = getattr(env, "look", None)

        def one(state):
            m = env.episode_model(state.info["scene"])  # per-env sizes, colours
            if look is not None:
                m = look.mjx_model(m, state.info["look"])  # per-env lights and materials
            d = mjx.kinematics(m, state.data)
            f = d.cam_xpos.dtype
            poses = tuple(jnp.asarray(x, f) for x in (cam_xpos, cam_xmat, light_xpos, light_xdir))
            if look is not None:  # what mj_forward gives MuJoCo C from the look's model
                poses = look.mjx_camera_light(state.info["look"], *poses)
            d = d.replace(cam_xpos=poses[0], cam_xmat=poses[1])
            d = d.tree_replace({"_impl.light_xpos": poses[2], "_impl.light_xdir": poses[3]})
            d = mjx.refit_bvh(m, d, ctx)
            rgb, dist, seg, _ = mjx.render_with_segmentation(m, d, ctx)
            packed = rgb[..., :npix]  # one active camera: its pixels start at 0; uint32 0x00RRGGBB
            rgb = jnp.stack([(packed >> s) & 0xFF for s in (16, 8, 0)], -1).astype(jnp.uint8)
            ids, kind = seg[..., :npix, 0], seg[..., :npix, 1]
            geom = jnp.where((kind == int(mujoco.mjtObj.mjOBJ_GEOM)) & (ids >= 0), ids, ngeom)
            lead = packed.shape[:-1]  # () under vmap; (1,) for one unbatched state (the FFI's world axis)
            out = (rgb.reshape(lead + (cfg.height, cfg.width, 3)), lut[geom].reshape(lead + (cfg.height, cfg.width)))
            if depth:
                out += (dist[..., :npix].reshape(lead + (cfg.height, cfg.width)),)
            return out

        # n == 0: one unbatched state; Warp's FFI adds the world axis itself (its shared buffers have none).
        fn = jax.jit(jax.vmap(one) if n else one)
        self._compiled[n, depth] = (rc, fn)
        return fn

    def render_rgbd(self, states):
        """As BatchRenderer.render_rgbd, from states on the device."""
        rgb, seg, depth = jax.device_get(self._render_fn(batch_size(states), depth=True)(states))
        return np.asarray(rgb), np.asarray(seg, np.int32), np.asarray(depth, np.float32)

    def render(self, states, segmentation: bool = True):
        """As BatchRenderer.render, from states on the device (env impl 'warp')."""
        rgb, seg = jax.device_get(self._render_fn(batch_size(states))(states))
        return np.asarray(rgb), (np.asarray(seg, np.int32) if segmentation else None)

    def render_traced(self, states, depth: bool = False):
        """As BatchRenderer.render_traced, on the device: the ray tracer is part of the compiled program."""
        return self._render_fn(batch_size(states), depth)(states)
