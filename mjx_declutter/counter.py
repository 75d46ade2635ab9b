"""A learned object counter: a small Flax CNN from the scene camera's RGB-D image to the number of visible objects.

Issue 32's third camera-only count source. It is trained on rendered training scenes with the segmentation's
visible objects as labels (bench/train_counter.py), then frozen: once in use it reads the images alone (RGB and
the depth render's rise above the empty table, depth_count.table_depth: the static camera's calibration), never
segmentation, ray casts or poses. Its training scenes come from keys apart from the held-out ones that
experiments/objects_revealed.py and bench/count_tracking.py play.

The frozen counter is one `.npz` (as the HED weights, hed_flax.py: one file, written atomically, NumPy only to
load): the parameters, flattened, and a JSON card of the input size and architecture.

    params, card = counter.load(path)
    count, _ = counter.make_count_fn(params, card)  # (rgb (N, H, W, 3) uint8, depth (N, H, W), plane, roi) -> (N,)
"""
from __future__ import annotations

import json
import os
import tempfile
import zipfile
from typing import Sequence

import cv2
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

RISE_SCALE = 0.2  # metres of rise above the table that fill the depth channel's [0, 1]
FORMAT = 1


class Counter(nn.Module):
    """Conv 3x3 stride-2 blocks (ReLU), global mean pool, a hidden layer, then a softplus count."""
    channels: Sequence[int] = (16, 32, 64, 64)
    hidden: int = 64

    @nn.compact
    def __call__(self, x):
        for c in self.channels:
            x = nn.relu(nn.Conv(c, (3, 3), strides=(2, 2))(x))
        x = nn.relu(nn.Dense(self.hidden)(x.mean((1, 2))))
        return nn.softplus(nn.Dense(1)(x))[..., 0]


def inputs(rgb, depth, plane, roi, size: tuple[int, int]) -> np.ndarray:
    """float32 (N, h, w, 4) network inputs at ``size``: RGB in [-0.5, 0.5] and the rise above the table top
    (plane - depth, inside the table-top ROI, 0 elsewhere) over RISE_SCALE, area-resampled."""
    rgb, depth = np.asarray(rgb), np.asarray(depth, np.float32)
    finite = np.where(np.isfinite(plane), plane, 0.0)
    rise = np.clip(np.where(roi, finite - depth, 0.0), 0.0, RISE_SCALE) / RISE_SCALE
    h, w = size
    out = np.empty((len(rgb), h, w, 4), np.float32)
    for i in range(len(rgb)):
        out[i, ..., :3] = cv2.resize(rgb[i], (w, h), interpolation=cv2.INTER_AREA) / 255.0 - 0.5
        out[i, ..., 3] = cv2.resize(rise[i].astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    return out


def fit(x: np.ndarray, y: np.ndarray, card: dict, steps: int, batch: int = 64, lr: float = 1e-3, seed: int = 0,
        log=None):
    """Params of a Counter(card) fitted to inputs ``x`` (N, h, w, 4) and counts ``y`` (N,) by Adam on the mean
    squared error, minibatches drawn with replacement; ``log(step, loss)`` every 100 steps."""
    model = Counter(tuple(card["channels"]), card["hidden"])
    key = jax.random.PRNGKey(seed)
    params = model.init(key, jnp.zeros((1, *x.shape[1:])))
    opt = optax.adam(optax.cosine_decay_schedule(lr, steps))
    state = opt.init(params)
    xs, ys = jnp.asarray(x), jnp.asarray(y, jnp.float32)

    @jax.jit
    def step(params, state, key):
        idx = jax.random.randint(key, (batch,), 0, len(xs))
        loss, grads = jax.value_and_grad(lambda p: jnp.mean((model.apply(p, xs[idx]) - ys[idx]) ** 2))(params)
        updates, state = opt.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss

    for i in range(steps):
        params, state, loss = step(params, state, jax.random.fold_in(key, i + 1))
        if log and (i + 1) % 100 == 0:
            log(i + 1, float(loss))
    return jax.device_get(params)


def make_count_fn(params, card: dict, batch: int = 256):
    """(rgb, depth, plane, roi) -> int32 (N,) counts, and the same of ready ``inputs`` (the second function): the
    counter's output rounded, in batches of ``batch``."""
    apply = jax.jit(Counter(tuple(card["channels"]), card["hidden"]).apply)

    def of_inputs(x):
        out = [np.asarray(apply(params, x[i:i + batch])) for i in range(0, len(x), batch)]
        return np.rint(np.concatenate(out)).astype(np.int32)

    return lambda rgb, depth, plane, roi: of_inputs(inputs(rgb, depth, plane, roi, tuple(card["size"]))), of_inputs


def save(path: str, params, card: dict) -> None:
    """One .npz of the flattened params and the card, replaced atomically."""
    flat = {"/".join(k): np.asarray(v) for k, v in traverse_util.flatten_dict(params).items()}
    meta = json.dumps({**card, "format": FORMAT})
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".npz")
    with os.fdopen(fd, "wb") as f:
        np.savez(f, **flat, **{"meta/card": np.asarray(meta)})
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # as open() would make it (mkstemp's file is private)
    os.replace(tmp, path)


def load(path: str):
    """(params, card) of a counter written by ``save``; a one-line ValueError for a missing or damaged file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            card = json.loads(str(z["meta/card"]))
            flat = {tuple(k.split("/")): z[k] for k in z.files if not k.startswith("meta/")}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"counter {path} could not be read ({type(e).__name__}: {e})") from None
    if card.get("format") != FORMAT:
        raise ValueError(f"counter {path} has format {card.get('format')}, this version reads {FORMAT}")
    return traverse_util.unflatten_dict(flat), card
