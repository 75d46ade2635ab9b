"""NoisyNet layers against the formulas of Fortunato et al. (2017) §3.1."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_declutter import noisy
from mjx_declutter.noisy import NoisyDense

P, Q = 400, 300


def _layer(kind):
    layer = NoisyDense(Q, kind=kind)
    variables = layer.init(jax.random.PRNGKey(0), jnp.zeros((P,)))
    return layer, variables["params"], variables["noise"]


def _effective(layer, params, eps):
    """(W, b) the layer actually applies, read back through its forward pass."""
    apply = lambda x: layer.apply({"params": params, "noise": eps}, x)
    b = apply(jnp.zeros((P,)))
    return apply(jnp.eye(P)) - b, b


@pytest.mark.parametrize("kind,bound,sigma", [
    ("independent", (3.0 / P) ** 0.5, 0.017),
    ("factorised", P ** -0.5, 0.5 / P ** 0.5),
])
def test_init_statistics(kind, bound, sigma):
    _, params, eps = _layer(kind)
    mu = np.asarray(params["mu_w"])
    assert mu.shape == (P, Q) and params["mu_b"].shape == (Q,)
    assert mu.min() >= -bound and mu.max() <= bound
    assert mu.max() > 0.99 * bound and mu.min() < -0.99 * bound
    np.testing.assert_allclose(mu.var(), bound ** 2 / 3, rtol=0.02)   # variance of U[−b, b]
    assert abs(mu.mean()) < 0.01 * bound
    np.testing.assert_allclose(params["sigma_w"], sigma, rtol=1e-6)
    np.testing.assert_allclose(params["sigma_b"], sigma, rtol=1e-6)
    assert all(float(jnp.abs(e).max()) == 0.0 for e in jax.tree.leaves(eps))  # init ε = 0: mean network


def test_zero_noise_is_the_mean_network():
    layer, params, eps = _layer("independent")
    params = {**params, "sigma_w": params["sigma_w"] + 1.0}  # σ must not matter when ε = 0
    x = jax.random.normal(jax.random.PRNGKey(1), (P,))
    np.testing.assert_allclose(layer.apply({"params": params, "noise": noisy.zeros(eps)}, x),
                               x @ params["mu_w"] + params["mu_b"], rtol=1e-5, atol=1e-5)


def test_independent_weight_samples_match_formula():
    layer, params, eps0 = _layer("independent")
    params = {**params, "sigma_w": jnp.full((P, Q), 0.3), "sigma_b": jnp.full((Q,), 0.3)}
    eps = noisy.resample(eps0, jax.random.PRNGKey(2), "independent")
    assert set(eps) == {"eps_w", "eps_b"} and eps["eps_w"].shape == (P, Q)
    w, b = _effective(layer, params, eps)
    z_w = np.asarray((w - params["mu_w"]) / 0.3)   # should be i.i.d. N(0, 1)
    np.testing.assert_allclose(z_w, eps["eps_w"], atol=1e-3)
    assert abs(z_w.mean()) < 0.01 and abs(z_w.std() - 1.0) < 0.01
    z_b = np.asarray((b - params["mu_b"]) / 0.3)
    assert abs(z_b.mean()) < 0.2 and abs(z_b.std() - 1.0) < 0.15
    # independent entries: neighbouring weights uncorrelated
    assert abs(np.corrcoef(z_w[:, :-1].ravel(), z_w[:, 1:].ravel())[0, 1]) < 0.02


def test_factorised_noise_is_outer_product():
    layer, params, eps0 = _layer("factorised")
    assert set(eps0) == {"eps_in", "eps_out"}
    assert eps0["eps_in"].shape == (P,) and eps0["eps_out"].shape == (Q,)
    eps = noisy.resample(eps0, jax.random.PRNGKey(3), "factorised")
    w, b = _effective(layer, params, eps)
    eps_w = (w - params["mu_w"]) / params["sigma_w"]
    eps_b = (b - params["mu_b"]) / params["sigma_b"]
    np.testing.assert_allclose(eps_w, np.outer(eps["eps_in"], eps["eps_out"]), atol=2e-3)
    np.testing.assert_allclose(eps_b, eps["eps_out"], atol=2e-3)
    assert np.linalg.matrix_rank(np.asarray(eps_w), tol=1e-2) == 1
    # stored vectors are f(z) = sgn(z)√|z| of standard normals: sgn(e)·e² is N(0, 1), E f(z)² = √(2/π)
    for e in (np.asarray(eps["eps_in"]), np.asarray(eps["eps_out"])):
        z = np.sign(e) * e ** 2
        assert abs(z.mean()) < 0.2 and abs(z.std() - 1.0) < 0.15
        assert abs((e ** 2).mean() - (2 / np.pi) ** 0.5) < 0.1


def test_scale_noise():
    x = jnp.array([-4.0, -0.25, 0.0, 0.25, 9.0])
    np.testing.assert_allclose(noisy.scale_noise(x), [-2.0, -0.5, 0.0, 0.5, 3.0])


def test_resample_is_a_function_of_the_key():
    _, _, eps0 = _layer("independent")
    a = noisy.resample(eps0, jax.random.PRNGKey(4), "independent")
    b = noisy.resample(eps0, jax.random.PRNGKey(4), "independent")
    c = noisy.resample(eps0, jax.random.PRNGKey(5), "independent")
    np.testing.assert_array_equal(a["eps_w"], b["eps_w"])
    assert not np.allclose(a["eps_w"], c["eps_w"])
    assert not np.allclose(a["eps_w"][:Q], a["eps_b"])  # separate keys per leaf


def test_gradient_reaches_sigma():
    layer, params, eps0 = _layer("independent")
    eps = noisy.resample(eps0, jax.random.PRNGKey(6), "independent")
    x = jnp.ones((P,))
    grads = jax.grad(lambda p: layer.apply({"params": p, "noise": eps}, x).sum())(params)
    np.testing.assert_allclose(grads["sigma_w"], np.outer(np.ones(P), np.ones(Q)) * eps["eps_w"], atol=1e-5)
    np.testing.assert_allclose(grads["sigma_b"], eps["eps_b"], atol=1e-6)


def test_unknown_kind_raises():
    with pytest.raises(ValueError, match="unknown noise kind"):
        NoisyDense(3, kind="bogus").init(jax.random.PRNGKey(0), jnp.zeros((2,)))
