"""NoisyNet linear layers (Fortunato et al. 2017, "Noisy Networks for Exploration"), thesis §6.2.3.

A noisy layer computes y = (μ^w + σ^w ⊙ ε^w) x + μ^b + σ^b ⊙ ε^b, where μ and σ are learned (collection
``params``) and ε is zero-mean noise held in the flax collection ``noise``. Keeping ε as explicit state
is what lets the learner follow §6.2.3: it draws a new ε after every optimisation step (``resample``)
and acts with that ε unchanged in between. ε = 0 (the value ``init`` gives) is the mean network, used
for deterministic evaluation.

Two noise kinds (Fortunato et al. §3.1):
- ``independent``: one N(0, 1) entry per weight and per bias; μ ~ U[−√(3/p), √(3/p)], σ = 0.017.
- ``factorised``: p input and q output entries, ε^w = f(ε_in) f(ε_out)ᵀ, ε^b = f(ε_out), with
  f(x) = sgn(x)√|x|; μ ~ U[−1/√p, 1/√p], σ = σ₀/√p with σ₀ = 0.5. Only the two vectors are stored.
"""
from __future__ import annotations

from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

NoiseKind = Literal["independent", "factorised"]
NOISE_KINDS = ("independent", "factorised")


def scale_noise(x: jax.Array) -> jax.Array:
    """f(x) = sgn(x)·√|x| of factorised NoisyNet (Fortunato et al. eq. 11)."""
    return jnp.sign(x) * jnp.sqrt(jnp.abs(x))


def mu_bound(in_features: int, kind: NoiseKind) -> float:
    """Half-width of the uniform μ initialisation."""
    if kind not in NOISE_KINDS:
        raise ValueError(f"unknown noise kind {kind!r}; expected one of {NOISE_KINDS}")
    return (3.0 / in_features) ** 0.5 if kind == "independent" else in_features ** -0.5


def sigma_init(in_features: int, kind: NoiseKind, sigma0: float | None = None) -> float:
    """Initial σ: 0.017 (independent) or σ₀/√p with σ₀ = 0.5 (factorised)."""
    if kind == "independent":
        return 0.017 if sigma0 is None else sigma0
    return (0.5 if sigma0 is None else sigma0) / in_features ** 0.5


def _uniform(bound: float):
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)
    return init


class NoisyDense(nn.Module):
    """Dense layer with learned parametric noise on weights and bias; ε lives in collection ``noise``."""
    features: int
    kind: NoiseKind = "independent"
    sigma0: float | None = None  # None: the paper's defaults (0.017 independent, 0.5 factorised)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        p, q = x.shape[-1], self.features
        bound, s0 = mu_bound(p, self.kind), sigma_init(p, self.kind, self.sigma0)
        mu_w = self.param("mu_w", _uniform(bound), (p, q))
        mu_b = self.param("mu_b", _uniform(bound), (q,))
        sigma_w = self.param("sigma_w", nn.initializers.constant(s0), (p, q))
        sigma_b = self.param("sigma_b", nn.initializers.constant(s0), (q,))
        eps_w, eps_b = self.noise(p, q)
        return x @ (mu_w + sigma_w * eps_w) + mu_b + sigma_b * eps_b

    def noise(self, p: int, q: int) -> tuple[jax.Array, jax.Array]:
        """The layer's (ε^w, ε^b); zeros until ``resample`` fills the collection."""
        if self.kind == "independent":
            eps_w = self.variable("noise", "eps_w", jnp.zeros, (p, q)).value
            return eps_w, self.variable("noise", "eps_b", jnp.zeros, (q,)).value
        eps_in = self.variable("noise", "eps_in", jnp.zeros, (p,)).value    # already f(·)-scaled
        eps_out = self.variable("noise", "eps_out", jnp.zeros, (q,)).value  # already f(·)-scaled
        return jnp.outer(eps_in, eps_out), eps_out


def resample(noise: Any, key: jax.Array, kind: NoiseKind) -> Any:
    """A fresh draw of every ε in a ``noise`` collection: N(0, 1) entries, or f(N(0, 1)) if factorised."""
    leaves, treedef = jax.tree.flatten(noise)
    keys = jax.random.split(key, max(len(leaves), 1))
    draws = [jax.random.normal(k, x.shape, x.dtype) for k, x in zip(keys, leaves)]
    if kind == "factorised":
        draws = [scale_noise(d) for d in draws]
    return jax.tree.unflatten(treedef, draws)


def zeros(noise: Any) -> Any:
    """ε = 0 everywhere (the mean network), shaped like ``noise`` (arrays or ShapeDtypeStructs)."""
    return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), noise)
