"""The hot path's entry-wise algebra: stages are the identity, the 3x3 solve is exact."""
import jax
import jax.numpy as jnp
import numpy as np

from jaxbiped.physics import algebra as alg


def test_stage_is_identity_keeps_structure_dtype_and_python_numbers():
    x = jnp.arange(3.0, dtype=jnp.float32)
    tree = {"a": [x[0], x[1], 0.0, 1.0], "b": (x, jnp.array(True)), "w": jnp.where(True, 2.0, 3.0)}
    out = alg.stage(tree)
    assert out["a"][2] == 0.0 and isinstance(out["a"][2], float) and isinstance(out["a"][3], float)
    np.testing.assert_array_equal(out["b"][0], x)
    assert out["b"][0].dtype == jnp.float32 and bool(out["b"][1])
    assert jax.typeof(out["w"]).weak_type  # weakly typed leaves pass through (no float64 under x64)
    # differentiable and vmappable: d/dx sum(stage(x)^2) = 2x
    g = jax.grad(lambda v: jnp.sum(jnp.stack(alg.stage([v[0] ** 2, v[1] ** 2]))))(jnp.array([1.0, 3.0]))
    np.testing.assert_allclose(g, [2.0, 6.0])
    np.testing.assert_allclose(jax.vmap(lambda v: alg.stage([v * 2.0])[0])(jnp.arange(4.0)), [0, 2, 4, 6])


def test_solve3_matches_numpy():
    rng = np.random.default_rng(0)
    A, b = rng.normal(size=(3, 3)) + 3 * np.eye(3), rng.normal(size=3)
    np.testing.assert_allclose(jnp.stack(alg.solve3(jnp.asarray(A), jnp.asarray(b))), np.linalg.solve(A, b),
                               rtol=1e-12)
