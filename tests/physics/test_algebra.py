"""The hot path's entry-wise algebra: stages are the identity, the 3x3 solve is exact; the vectorized
elementary functions are within 2.5 ulp of numpy's float64 ones, with the analytic derivatives, and are used on
the CPU backend only (XLA's built-ins elsewhere, or everywhere with JAXBIPED_ELEMENTARY=xla)."""
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxbiped.errors import UsageError
from jaxbiped.physics import algebra as alg
from jaxbiped.physics import elementary as el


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


def test_factor3_solves_like_solve3_bit_for_bit():
    """A factor (algebra.factor3, staged or not, as the controller stages it) used for several right-hand sides
    gives exactly what solving each alone gives, and numpy's solution to round-off; a batch of matrices
    (vectors as entries) too."""
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3, 5)) + 3.0 * np.eye(3)[:, :, None]
    rows = [[jnp.asarray(A[i, j]) for j in range(3)] for i in range(3)]
    for staged in (False, True):
        f = jax.jit(lambda r: tuple(alg.stage(tuple(alg.factor3(r))) if staged else alg.factor3(r)))(rows)
        f = alg.Factor3(*f)
        for _ in range(3):
            b = [jnp.asarray(x) for x in rng.normal(size=(3, 5))]
            x_f, x_a = alg.solve3(f, b), alg.solve3(rows, b)
            for u, v in zip(x_f, x_a):
                np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
            ref = np.stack([np.linalg.solve(A[:, :, k], np.asarray(b)[:, k]) for k in range(5)], axis=1)
            np.testing.assert_allclose(np.stack([np.asarray(u) for u in x_f]), ref, rtol=1e-10, atol=1e-12)


def test_gram_outer_and_sym_add_match_numpy():
    rng = np.random.default_rng(3)
    J = rng.normal(size=(2, 6))
    w = np.array([0, 0, 1, 1, 1, 0])
    m, inertia = 0.7, 0.02
    rows = [list(map(jnp.asarray, r)) for r in J]
    G = alg.gram(alg.scaled(m, rows), rows, alg.outer(list(w), list(w), inertia))  # m J^T J + I w w^T
    np.testing.assert_allclose(np.array([[float(x) for x in r] for r in G]), m * J.T @ J + inertia * np.outer(w, w),
                               rtol=1e-12)
    M = alg.sym_add([[1.0] * 6 for _ in range(6)], G)
    np.testing.assert_allclose(np.array([[float(x) for x in r] for r in M]), 1.0 + m * J.T @ J + inertia * np.outer(w, w),
                               rtol=1e-12)
    np.testing.assert_allclose([float(x) for x in alg.matvec_t(rows, [jnp.asarray(2.0), jnp.asarray(-1.0)])],
                               J.T @ [2.0, -1.0], rtol=1e-12)
    assert alg.outer([0, 1], [1, 1], inertia)[0][0] == 0.0  # structural zeros stay Python numbers (no flop)


def test_stage_groups_evenly_stacks_a_repeated_leaf_once_and_where_keeps_shared_constants():
    """9 leaves of one shape stage as 5 + 4 (no lone leaf); a leaf the tree holds twice comes back as one
    value in both places; alg.where keeps a Python number both branches share and selects everything else."""
    x = [jnp.full(3, i, jnp.float32) for i in range(9)]
    jaxpr = jax.make_jaxpr(lambda v: alg.stage(v))(x)
    sizes = sorted(e.outvars[0].aval.shape[0] for e in jaxpr.eqns if e.primitive.name == "optimization_barrier")
    assert sizes == [4, 5]
    sym = jax.jit(lambda a, b: alg.stage([[a, b], [b, a * 2.0]]))(jnp.ones(2), jnp.arange(2.0))
    np.testing.assert_array_equal(sym[0][1], [0.0, 1.0])
    np.testing.assert_array_equal(sym[1][0], sym[0][1])
    np.testing.assert_array_equal(sym[1][1], [2.0, 2.0])
    n_stacked = [e.outvars[0].aval.shape[0] for e in jax.make_jaxpr(
        lambda a, b: alg.stage([[a, b], [b, a * 2.0]]))(jnp.ones(2), jnp.arange(2.0)).eqns
        if e.primitive.name == "optimization_barrier"]
    assert n_stacked == [3]  # a, b, 2a: b once
    c = jnp.array([True, False])
    assert alg.where(c, 1.0, 1.0) == 1.0 and isinstance(alg.where(c, 0.0, 0.0), float)
    np.testing.assert_array_equal(alg.where(c, [2.0, 1.0], [3.0, 1.0])[0], [2.0, 3.0])


def _ulps(got, ref, dtype):
    """|got - ref| in units of the dtype's spacing at |ref| (ref: float64)."""
    got, ref = np.asarray(got, np.float64), np.asarray(ref, np.float64)
    return np.abs(got - ref) / np.spacing(np.abs(ref).astype(dtype)).astype(np.float64)


def test_elementary_functions_within_a_few_ulp_of_numpy_in_either_dtype():
    rng = np.random.default_rng(3)
    for dtype, bound, e_max in ((np.float32, 2.5, 88.0), (np.float64, 2.0, 709.0)):  # e^-e_max: normal
        x = np.concatenate([rng.uniform(-10.0, 10.0, 40000), rng.uniform(-1e3, 1e3, 20000),
                            rng.uniform(-1e-3, 1e-3, 2000), [0.0, np.pi / 4, np.pi / 2, np.pi, 2 * np.pi]]).astype(dtype)
        s, c = jax.jit(el.sin_cos)(x)
        assert s.dtype == dtype and c.dtype == dtype  # no promotion to float64 (x64 is enabled here)
        assert _ulps(s, np.sin(x.astype(np.float64)), dtype).max() <= bound
        assert _ulps(c, np.cos(x.astype(np.float64)), dtype).max() <= bound
        xe = np.concatenate([rng.uniform(-0.99 * e_max, e_max, 40000), rng.uniform(-1.0, 1.0, 20000), [0.0, 1.0]]).astype(dtype)
        ex = jax.jit(el.exponential)(xe)
        assert ex.dtype == dtype and _ulps(ex, np.exp(xe.astype(np.float64)), dtype).max() <= bound
        xl = np.concatenate([np.exp(rng.uniform(-0.99 * e_max, 0.99 * e_max, 40000)), rng.uniform(0.5, 2.0, 20000),
                             [1.0, 2.0, np.sqrt(2.0)]]).astype(dtype)
        lg = jax.jit(el.logarithm)(xl)
        assert lg.dtype == dtype and _ulps(lg, np.log(xl.astype(np.float64)), dtype).max() <= bound
        xr = np.concatenate([np.exp(rng.uniform(-30.0, 30.0, 40000)), rng.uniform(0.5, 2.0, 20000)]).astype(dtype)
        rs = jax.jit(el.inv_sqrt)(xr)
        assert rs.dtype == dtype and _ulps(rs, 1.0 / np.sqrt(xr.astype(np.float64)), dtype).max() <= bound
        np.testing.assert_array_equal(el.logarithm(np.array([0.0, np.inf, -1.0, np.nan], dtype)),
                                      [-np.inf, np.inf, np.nan, np.nan])
        np.testing.assert_array_equal(el.exponential(np.array([np.inf, -np.inf, np.nan, 1e4, -1e4], dtype)),
                                      [np.inf, 0.0, np.nan, np.inf, 0.0])
        for v in el.sin_cos(np.array([np.nan, np.inf, -np.inf], dtype)):
            assert np.isnan(np.asarray(v)).all()


def test_elementary_functions_derivatives_are_the_analytic_ones_and_they_vmap():
    x = jnp.linspace(-4.0, 4.0, 9)
    (s, c), (ds, dc) = jax.jvp(el.sin_cos, (x,), (jnp.ones_like(x),))
    np.testing.assert_allclose(ds, np.cos(x), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(dc, -np.sin(x), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(jax.vmap(jax.grad(lambda v: el.exponential(v) + el.logarithm(v * v + 1.0)))(x),
                               np.exp(x) + 2 * x / (x * x + 1), rtol=1e-14)
    g = jax.grad(lambda v: el.sin_cos(v)[0] * el.sin_cos(v)[1])(0.3)  # d(sin cos)/dx = cos 2x
    np.testing.assert_allclose(g, np.cos(0.6), rtol=1e-14)


_ELEMENTARY = [(el.sin_cos, el._sin_cos_vector, lambda x: (jnp.sin(x), jnp.cos(x))),
               (el.exponential, el._exponential_vector, jnp.exp), (el.logarithm, el._logarithm_vector, jnp.log),
               (el.inv_sqrt, el._inv_sqrt_vector, jax.lax.rsqrt)]


def _same(a, b):
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


def test_elementary_functions_are_vectorized_on_the_cpu_only(monkeypatch):
    """On the CPU backend the functions are the vectorized arithmetic, bit for bit; a program lowered for a GPU
    gets XLA's built-ins (its StableHLO has the built-in op, the CPU's does not); with the switch off (``MODE``
    "xla") the built-ins run on the CPU too, bit for bit."""
    x = jnp.linspace(0.5, 4.0, 7)
    ops = {el.sin_cos: "stablehlo.sine", el.exponential: "stablehlo.exponential", el.logarithm: "stablehlo.log",
           el.inv_sqrt: "stablehlo.rsqrt"}
    assert el.MODE == "vector"
    for public, vector, builtin in _ELEMENTARY:
        _same(jax.jit(public)(x), jax.jit(vector)(x))
        text = {p: jax.export.export(jax.jit(public), platforms=[p])(x).mlir_module() for p in ("cpu", "cuda")}
        assert ops[public] in text["cuda"] and ops[public] not in text["cpu"], public
    monkeypatch.setattr(el, "MODE", "xla")  # (fresh functions: JAX reuses a function's earlier traces)
    for public, _, builtin in _ELEMENTARY:
        _same(jax.jit(lambda v: public(v))(x), jax.jit(builtin)(x))
        assert "cond" not in str(jax.make_jaxpr(lambda v: public(v))(x))


def test_elementary_switch_is_read_from_the_environment():
    assert el.read_mode({}) == el.read_mode({"JAXBIPED_ELEMENTARY": ""}) == "vector"
    assert el.read_mode({"JAXBIPED_ELEMENTARY": " XLA "}) == "xla"
    with pytest.raises(UsageError, match="JAXBIPED_ELEMENTARY"):
        el.read_mode({"JAXBIPED_ELEMENTARY": "fast"})


@pytest.mark.slow
def test_elementary_switch_off_in_a_fresh_process_uses_xlas_functions():
    """JAXBIPED_ELEMENTARY=xla (read when the module is imported): ``exponential`` is XLA's ``exp``, bit for bit."""
    code = ("import jax, jax.numpy as jnp, numpy as np; from jaxbiped.physics import elementary as el; "
            "x = jnp.linspace(-3.0, 3.0, 101); assert el.MODE == 'xla'; "
            "assert np.array_equal(jax.jit(el.exponential)(x), jax.jit(jnp.exp)(x)); print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, JAXBIPED_ELEMENTARY="xla"))
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
