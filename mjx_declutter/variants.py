"""Runs of one program that differ only in values: a reward function, a HER strategy, a noise scale.

A K-run program (ddpg_her.make_train's ``runs``) maps one run's functions over a leading run axis, named
``RUN_AXIS``. Where its runs' configs differ in a field of ``FIELDS`` (none of which changes a shape), the traced
code reads that field with ``per_run``: a Python value where every run shares it (the one-run program compiles as
before), else that run's entry of a K-long table, picked with ``lax.axis_index(RUN_AXIS)``. So run i of the
program computes what a one-run program of its own config computes, and K variants × S seeds compile once.

    python -m mjx_declutter.train --vary her=future,episode,random,final --seeds 5   # 20 runs, one program

A field that changes a shape (the noise kind, the observation structure, a render size) cannot vary inside a
program: those variants run one program after another (`check` says which field).
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp

RUN_AXIS = "run"
# The fields a program's runs may differ in (TrainConfig's, then EnvConfig's): each is read through per_run.
TRAIN_FIELDS = ("her", "replay_k", "noise_eps", "random_eps", "action_l2")
ENV_FIELDS = ("reward", "off_table_penalty")
FIELDS = TRAIN_FIELDS + ENV_FIELDS
TYPES = {"her": str, "replay_k": int, "noise_eps": float, "random_eps": float, "action_l2": float, "reward": str,
         "off_table_penalty": float}
SEEDED = ("seed",)  # the runs of a program differ in it by design: each run's key is its own (init_keys)


def run_vmap(fn: Callable, in_axes: Any = 0) -> Callable:
    """``fn`` over the leading run axis of a many-run program: the vmap under which ``per_run`` reads."""
    return jax.vmap(fn, in_axes=in_axes, axis_name=RUN_AXIS)


def per_run(cfgs: Sequence, get: Callable, encode: Optional[Callable] = None):
    """``get(cfg)`` of the run being traced, for the configs ``cfgs`` of a program's runs (one each, or one
    shared by all): a Python value when every run's is the same, else the traced entry of the run (only inside
    ``run_vmap``), ``encode``d first when the values are not numbers (a strategy's index)."""
    values = [get(c) for c in cfgs]
    if all(v == values[0] for v in values[1:]):
        return values[0]
    if encode is not None:
        values = [encode(v) for v in values]
    return jnp.asarray(values)[jax.lax.axis_index(RUN_AXIS)]


def check(cfgs: Sequence) -> None:
    """ValueError with one line unless the configs (of one class) differ only in FIELDS, and the off-table
    penalty is on in all or in none (off, its term is not stored: the replay buffer's shape)."""
    first = cfgs[0]
    for f in dataclasses.fields(first):
        values = [getattr(c, f.name) for c in cfgs]
        if f.name not in FIELDS + SEEDED and any(v != values[0] for v in values):
            raise ValueError(f"{f.name} changes the program's shapes: runs that differ in it cannot share one "
                             f"program (only {', '.join(FIELDS)} can); run them one after another")
    if hasattr(first, "off_table_penalty") and len({c.off_table_penalty > 0 for c in cfgs}) > 1:
        raise ValueError("off_table_penalty 0 and > 0 store different transitions: runs that differ so cannot "
                         "share one program")


def parse(spec: str, choices: dict) -> tuple[str, tuple]:
    """``FIELD=V1,V2,...`` -> (field, values), each of the field's type (TYPES) and, where ``choices`` names the
    field, one of its choices; ValueError with one line for another field, fewer than two values or a repeated
    one."""
    field, sep, rest = spec.partition("=")
    field = field.strip().lstrip("-").replace("-", "_")
    quoted = lambda names: ", ".join(f"'{n}'" for n in names)  # field names as written here, not as flags
    if not sep or field not in FIELDS:
        raise ValueError(f"vary must be FIELD=V1,V2,... with FIELD one of {quoted(FIELDS)}, got {spec!r}")
    raw = [v.strip() for v in rest.split(",") if v.strip()]
    try:
        values = tuple(TYPES[field](v) for v in raw)
    except ValueError:
        raise ValueError(f"vary {spec!r}: the values must be {TYPES[field].__name__}s") from None
    if len(values) < 2 or len(set(values)) < len(values):
        raise ValueError(f"vary {spec!r}: needs two or more different values")
    wrong = [v for v in values if field in choices and v not in choices[field]]
    if wrong:
        raise ValueError(f"vary {spec!r}: {wrong[0]!r} is not one of {quoted(choices[field])}")
    return field, values


def label(value) -> str:
    """A variant's name, and its runs' folder under the program's logdir: the value as written (0.2, not 0.20)."""
    return f"{value:g}" if isinstance(value, float) else str(value)
