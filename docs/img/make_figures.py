"""The scene figures and occlusion figures of docs/design.md ("Placement and occlusion").

  python docs/img/make_figures.py camera                 # camera_before_after.png: old vs new scene_cam
  python docs/img/make_figures.py layout layout_new.png  # one row: single, multi, dense (this checkout)
  python docs/img/make_figures.py occlusion --n 32       # the occlusion table: JSON line per preset

Run from the repository root (MUJOCO_GL=egl, JAX_PLATFORMS=cpu). With PYTHONPATH pointing at an older
checkout, `layout` and `occlusion` measure that checkout's placement (the figures' "before" rows came from
commit ee59bd8); both use the current camera below so the numbers compare.
"""
import argparse
import json
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from mjx_declutter import config  # noqa: E402
from mjx_declutter.env import DeclutterEnv  # noqa: E402
from mjx_declutter.render import BatchRenderer, RenderConfig  # noqa: E402

PRESETS = ("single", "multi", "dense")
S45 = np.cos(np.pi / 4)
OLD_CAM = (np.array([1.3 + S45 * 1.15, 0.75, 0.4 + S45 * 1.15]), 45.0)  # before commit 05bf160
NEW_CAM = (np.array([1.3 + S45 * 1.04, 0.75, 0.4 + S45 * 1.04]), 35.0)
HERE = os.path.dirname(os.path.abspath(__file__))


def _states(env, n, seed=0):
    return jax.device_get(jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), n)))


def _render(env, states, cam, hw=(240, 320)):
    with BatchRenderer(env, RenderConfig(*hw)) as r:
        r.model.cam_pos[r.camera], r.model.cam_fovy[r.camera] = cam
        rgb, seg = r.render(states)
        return rgb, seg, r


def _label(img, text):
    img = img.copy()
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 2, cv2.LINE_AA)
    cv2.putText(img, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def _save(path, rgb):
    cv2.imwrite(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    print("wrote", path)


def camera_panel(path):
    rows = []
    for name in PRESETS:
        env = DeclutterEnv(config.preset(name))
        s = _states(env, 1)
        old = _render(env, s, OLD_CAM)[0][0]
        new = _render(env, s, NEW_CAM)[0][0]
        rows.append(np.concatenate([_label(old, f"{name}: 1.15 m, fovy 45"),
                                    _label(new, f"{name}: 1.04 m, fovy 35")], 1))
    _save(path, np.concatenate(rows, 0))


def layout_row(path, tag):
    imgs = []
    for name in PRESETS:
        env = DeclutterEnv(config.preset(name))
        rgb, seg, r = _render(env, _states(env, 1), NEW_CAM)
        shown = r.visible_pixels(seg)[0]
        imgs.append(_label(rgb[0], f"{tag} {name}: {int((shown == 0).sum())}/{env.n_objects} hidden"))
    _save(path, np.concatenate(imgs, 1))


def alone_pixels(r, env, states):
    """Pixels each object shows with every other object parked under the floor: (N, n_objects)."""
    n, k = env.n_objects, states.done.shape[0]
    adr = env.ids.obj_qpos
    out = np.zeros((k, n), np.int64)
    for b in range(k):
        one = jax.tree_util.tree_map(lambda x: np.repeat(np.asarray(x)[b:b + 1], n, 0), states)
        qpos = np.array(one.data.qpos)
        for i in range(n):
            for j in range(n):
                if j != i:
                    qpos[i, adr[j]:adr[j] + 3] = (3.0 + 0.2 * j, 0.0, -5.0)
        _, seg = r.render(one.replace(data=one.data.replace(qpos=qpos)))
        out[b] = r.visible_pixels(seg)[np.arange(n), np.arange(n)]
    return out


def occlusion(name, n, cam=NEW_CAM):
    env = DeclutterEnv(config.preset(name), num_envs=n)
    states = _states(env, n)
    with BatchRenderer(env, RenderConfig()) as r:
        r.model.cam_pos[r.camera], r.model.cam_fovy[r.camera] = cam
        shown = r.visible_pixels(r.render(states)[1])
        alone = alone_pixels(r, env, states)
    frac = shown / np.maximum(alone, 1)
    occ, reg = env.cfg.n_registered_occluded, env.n_registered
    roles = {s.role for s in env.slots}
    return {
        "preset": name, "scenes": n, "objects": env.n_objects,
        "hidden": round(float((shown == 0).sum(1).mean()), 2),  # 0 px
        "partly": round(float(((shown > 0) & (frac < 0.5)).sum(1).mean()), 2),  # < 50% of alone
        "scenes_with_hidden": round(float(((shown == 0).sum(1) > 0).mean()), 2),
        "registered_occluded_frac_max": round(float(frac[:, :occ].max()), 3),
        "registered_unoccluded_frac_min": round(float(frac[:, occ:reg].min()), 3),
        "frac_by_role": {k: round(float(frac[:, [i for i, s in enumerate(env.slots) if s.role == k]].mean()), 3)
                         for k in sorted(roles)},
        "alone_min_px": int(alone.min()),
    }


def main():
    p = argparse.ArgumentParser()
    p.add_argument("what", choices=("camera", "layout", "occlusion", "stack"))
    p.add_argument("paths", nargs="*")
    p.add_argument("--n", type=int, default=32)
    p.add_argument("--tag", default="after")
    p.add_argument("--old-camera", action="store_true")
    a = p.parse_args()
    if a.what == "camera":
        camera_panel(a.paths[0] if a.paths else os.path.join(HERE, "camera_before_after.png"))
    elif a.what == "layout":
        layout_row(a.paths[0], a.tag)
    elif a.what == "stack":  # stack rows: make_figures.py stack top.png bottom.png out.png
        _save(a.paths[-1], np.concatenate([cv2.imread(q)[..., ::-1] for q in a.paths[:-1]], 0))
    else:
        for name in PRESETS:
            print(json.dumps(occlusion(name, a.n, OLD_CAM if a.old_camera else NEW_CAM)), flush=True)


if __name__ == "__main__":
    main()
