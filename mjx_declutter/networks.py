"""Actor and critic MLPs for DDPG (thesis §6.2.1, Algorithm 1) and the running observation normaliser.

Defaults follow the reference DDPG+HER (Andrychowicz et al. 2017): 3×256 ReLU hidden layers, the actor
ends in tanh × max_u, the critic sees the action divided by max_u. With ``noise`` set, every layer is a
NoisyNet layer (noisy.py) whose ε lives in the flax collection ``noise``; apply such a network with
``{"params": p, "noise": eps}`` (``init`` returns ε = 0, the mean network).
"""
from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp

from mjx_declutter.noisy import NoiseKind, NoisyDense


class MLP(nn.Module):
    """ReLU MLP; plain Dense layers, or NoisyDense ones when ``noise`` names a kind."""
    hidden: Sequence[int]
    out: int
    noise: NoiseKind | None = None

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        sizes = [*self.hidden, self.out]
        for i, size in enumerate(sizes):
            if self.noise is None:
                x = nn.Dense(size)(x)
            else:
                x = NoisyDense(size, kind=self.noise)(x)
            if i < len(sizes) - 1:
                x = nn.relu(x)
        return x


class Actor(nn.Module):
    """π(o ‖ g) = max_u · tanh(MLP(o ‖ g)); inputs are already normalised."""
    action_size: int
    hidden: Sequence[int] = (256, 256, 256)
    max_u: float = 1.0
    noise: NoiseKind | None = None

    @nn.compact
    def __call__(self, og: jax.Array) -> jax.Array:
        return self.max_u * jnp.tanh(MLP(self.hidden, self.action_size, self.noise)(og))


class Critic(nn.Module):
    """Q(o ‖ g, u / max_u) -> scalar; inputs are already normalised."""
    hidden: Sequence[int] = (256, 256, 256)
    max_u: float = 1.0
    noise: NoiseKind | None = None

    @nn.compact
    def __call__(self, og: jax.Array, u: jax.Array) -> jax.Array:
        x = jnp.concatenate([og, u / self.max_u], axis=-1)
        return MLP(self.hidden, 1, self.noise)(x)[..., 0]


@flax.struct.dataclass
class Normaliser:
    """Running mean/std of one input (obs or goal), merged batch by batch (Chan et al. 1979)."""
    mean: jax.Array
    m2: jax.Array     # sum of squared deviations from the mean
    count: jax.Array  # float scalar, number of samples seen

    @classmethod
    def create(cls, size: int) -> "Normaliser":
        z = jnp.zeros((size,), jnp.float32)
        return cls(mean=z, m2=z, count=jnp.zeros((), jnp.float32))

    def update(self, x: jax.Array, mask: jax.Array) -> "Normaliser":
        """Merge the rows of x (…, size) where mask (…) is true; masked or non-finite rows are ignored."""
        x = x.reshape(-1, x.shape[-1])
        w = (mask.reshape(-1) & jnp.all(jnp.isfinite(x), axis=-1)).astype(jnp.float32)
        x = jnp.where(w[:, None] > 0, x, 0.0)
        n_b = w.sum()
        mean_b = (w[:, None] * x).sum(0) / jnp.maximum(n_b, 1.0)
        m2_b = (w[:, None] * (x - mean_b) ** 2).sum(0)
        n = self.count + n_b
        delta = mean_b - self.mean
        frac = n_b / jnp.maximum(n, 1.0)
        return Normaliser(mean=self.mean + delta * frac,
                          m2=self.m2 + m2_b + delta ** 2 * self.count * frac,
                          count=n)

    def std(self, eps: float) -> jax.Array:
        return jnp.sqrt(jnp.maximum(eps ** 2, self.m2 / jnp.maximum(self.count, 1.0)))

    def normalise(self, x: jax.Array, eps: float = 0.01, clip: float = 5.0) -> jax.Array:
        return jnp.clip((x - self.mean) / self.std(eps), -clip, clip)
