"""Entry-by-entry ("structure of arrays") arithmetic for the hot step.

Why: the step is ``vmap``-ed over thousands of environments. Written with small per-environment arrays
((2, 3, 3) blocks, (2, n, 2, 6) Jacobians, einsums), every fused kernel loops over (batch, 2, 3, 3) with minor
axes 3 long, reductions over them and index-dependent stacks, which XLA's CPU backend does not vectorize well.
Written on scalars, every operation under ``vmap`` acts on a (batch,) vector. Vectors and matrices are then
Python lists of scalars; structural zeros and ones are Python numbers, which ``mul``/``add`` skip (no flop
spent on them, no zero arrays materialized).

``stage`` marks where intermediates are materialized: XLA's CPU fusion duplicates cheap producers into every
kernel that consumes them (an ``optimization_barrier`` stops that), and without it each of the 9 accelerations
recomputed the whole mass matrix (measured: forward dynamics 6.3k -> 3.9k HLO flops per env-step, 1.3x faster).

The step's transcendentals (sines, cosines, exponentials, logarithms, reciprocal square roots) are in
``jaxbiped.physics.elementary``.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


# Leaves per stacked group in ``stage``: XLA fuses the producers of a stack of a few leaves into the stack's
# kernel (each computed once); past ~10 operands it computes them in separate kernels, one per leaf, and
# the step ran as ~730 small kernels. Measured at batch 4096 float32 (env-steps/s of the full step):
# 1 leaf 0.14M (the barrier is dropped), 2: 0.74M, 4: 1.07M, 6: 1.08M, 8: 1.13M, 12: 0.94M, all: 0.90M.
STAGE_GROUP = 8


def stage(tree):
    """Materialize the arrays of ``tree`` (a pytree; Python numbers, the structural zeros and ones, pass
    through) here, computing each once: they are stacked into one array per shape and dtype behind an
    ``optimization_barrier``, which XLA does not fuse across, and read back as slices. (A barrier on the
    separate leaves is not enough: XLA's CPU pipeline drops it and fuses through.) Groups hold at most
    ``STAGE_GROUP`` leaves, in near-equal sizes (9 leaves are 5 + 4, not 8 + 1), and a value the tree holds
    twice (a symmetric matrix's mirrored entries) is stacked once. A leaf alone of its shape and dtype is not
    kept apart (a stack of one is a reshape, and XLA fuses through its barrier); a caller that needs it
    materialized stages it with a partner (``pipeline.simulate`` pairs its stop flag with the flag's
    negation). XLA's CPU loop emitter computes each stacked leaf in its own loop, so a producer that several
    leaves of one stage share, and that is not itself staged, is computed once per leaf: stage such producers
    a level before (docs/performance.md section 5). Differentiable, vmappable, numerically
    the identity."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    groups = {}
    first = {}  # id of a leaf -> where it first occurs: a value the tree holds twice (a symmetric matrix's
    # mirrored entries) is stacked once
    dup = {}
    for i, x in enumerate(leaves):
        if isinstance(x, (int, float)):
            continue
        if id(x) in first:
            dup[i] = first[id(x)]
            continue
        first[id(x)] = i
        x = jnp.asarray(x)
        leaves[i] = x
        # Weakly typed leaves (derived from Python numbers only) pass through: stacking would make them
        # strongly typed, and a strong float64 (x64 enabled) would then promote a float32 run to float64.
        if not jax.typeof(x).weak_type:
            groups.setdefault((x.shape, x.dtype), []).append(i)
    for idx_all in groups.values():
        n_groups = -(-len(idx_all) // STAGE_GROUP)  # groups of near-equal size: 9 leaves are 5 + 4, not 8 + 1
        bounds = [len(idx_all) * g // n_groups for g in range(n_groups + 1)]
        for c0, c1 in zip(bounds[:-1], bounds[1:]):
            idx = idx_all[c0:c1]
            stacked = jax.lax.optimization_barrier(jnp.stack([leaves[i] for i in idx]))
            for k, i in enumerate(idx):
                leaves[i] = stacked[k]
    for i, i0 in dup.items():
        leaves[i] = leaves[i0]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def is_const(a, v):
    return isinstance(a, (int, float)) and a == v


def mul(a, b):
    if is_const(a, 0) or is_const(b, 0):
        return 0.0
    if is_const(a, 1):
        return b
    return a if is_const(b, 1) else a * b


def add(a, b):
    if is_const(a, 0):
        return b
    return a if is_const(b, 0) else a + b


def dot(u, v):
    """sum_i u_i v_i over two sequences of scalars."""
    r = 0.0
    for a, b in zip(u, v):
        r = add(r, mul(a, b))
    return r


def array(x, like):
    """A scalar entry as an array of ``like``'s shape and dtype (structural zeros are Python floats)."""
    return jnp.full_like(like, x) if isinstance(x, (int, float)) else x


def stack(nested, like):
    """Nested lists of scalars -> array whose leading axes follow the nesting (``like``: shape and dtype of
    one entry)."""
    if isinstance(nested, (list, tuple)):
        return jnp.stack([stack(r, like) for r in nested], axis=0)
    return array(nested, like)


def unstack(x, trailing=0):
    """Nested lists of scalars from an array (its leading axes; all but ``trailing`` batch axes at the end) or
    from nested lists (returned as they are: their leaves are scalars already, whatever their shape).
    trailing: 1 where arrays carry the batch on their last axis (the batch-last step, see
    ``jaxbiped.pipeline``): a per-run (k,) vector is then a (k, batch) array, a per-run scalar (batch,)."""
    if isinstance(x, (list, tuple)):
        return [unstack(y, trailing) if isinstance(y, (list, tuple)) else y for y in x]
    if hasattr(x, "ndim") and x.ndim > trailing:
        return [unstack(x[i], trailing) for i in range(x.shape[0])]
    return x


def rot(c, s, r0, r1):
    """R(phi) r with c = cos(phi), s = sin(phi) (convention of ``jaxbiped.params``), as two scalars."""
    return c * r0 + s * r1, -s * r0 + c * r1


def stack_fields(nt, like):
    """A NamedTuple whose fields are nested lists of scalars -> the same NamedTuple of stacked arrays."""
    return type(nt)(*(stack(x, like) for x in nt))


def where(c, a, b):
    """Elementwise select over matching nested lists (or arrays) a and b; an entry that is the same Python
    number in both (a structural constant) stays that number."""
    if isinstance(a, (list, tuple)):
        return [where(c, x, y) for x, y in zip(a, b)]
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and a == b:
        return a
    return jnp.where(c, a, b)


def scaled(s, M):
    """s M for a scalar s and a matrix given as rows (each entry scaled; structural zeros stay)."""
    return [[mul(s, x) for x in row] for row in M]


def outer(u, v, s=1.0):
    """The matrix s u v^T (entries s u_i v_j), u, v: sequences of scalars."""
    return [[mul(mul(a, b), s) for b in v] for a in u]


def gram(A, B, extra=None):
    """The symmetric matrix A^T B (+ extra) for A, B given as rows of equal length n (A^T B is symmetric when
    A's rows are multiples of B's, as m J and J): entry (i, j) = sum_r A[r][i] B[r][j] (+ extra[i][j]), computed
    for j >= i and mirrored."""
    n = len(A[0])
    G = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            v = dot([a[i] for a in A], [b[j] for b in B])
            G[i][j] = G[j][i] = v if extra is None else add(v, extra[i][j])
    return G


def sym_add(M, G):
    """M + G for symmetric matrices (rows of scalars; the upper triangle is summed and mirrored)."""
    n = len(G)
    out = [list(row) for row in M]
    for i in range(n):
        for j in range(i, n):
            out[i][j] = out[j][i] = add(M[i][j], G[i][j])
    return out


def matvec_t(A, v):
    """A^T v for A given as rows and v one scalar per row."""
    return [dot([a[i] for a in A], v) for i in range(len(A[0]))]


def matvec(M, v):
    """M v for a matrix given as rows (lists or an array) and a vector of scalars."""
    return [dot([M[i][j] for j in range(len(v))], v) for i in range(len(M))]


def transpose(M):
    return [[M[i][j] for i in range(len(M))] for j in range(len(M[0]))]


def vadd(*vs):
    """Elementwise sum of vectors of scalars."""
    out = list(vs[0])
    for v in vs[1:]:
        out = [add(a, b) for a, b in zip(out, v)]
    return out


def solve3(A, b, det_floor=None):
    """Solve the general 3x3 system A x = b by Cramer's rule (cofactors shared; A well conditioned away
    from singular poses). A: rows of scalars (lists or an array), or its ``factor3``; b: 3 scalars. Returns 3
    scalars. det_floor: if given, a determinant smaller than it in magnitude is replaced by it (a singular A
    then gives a huge, finite x instead of inf or NaN)."""
    f = A if isinstance(A, Factor3) else factor3(A, det_floor)
    c, inv_det = f.cof, f.inv_det
    # x = adj(A) b / det, adj(A)[j][i] = cofactor c_ij
    return [(c[0][0] * b[0] + c[1][0] * b[1] + c[2][0] * b[2]) * inv_det,
            (c[0][1] * b[0] + c[1][1] * b[1] + c[2][1] * b[2]) * inv_det,
            (c[0][2] * b[0] + c[1][2] * b[1] + c[2][2] * b[2]) * inv_det]


class Factor3(NamedTuple):
    """A 3x3 matrix readied for ``solve3``: its cofactors cof[i][j] and 1 / det."""

    cof: list
    inv_det: object


def factor3(A, det_floor=None):
    """The cofactors and inverse determinant of A (rows of scalars) that ``solve3`` uses: computed once for
    several right-hand sides, the same arithmetic as solving each alone (``stage`` the factor so that the
    solves' kernels share it instead of each recomputing it)."""
    a = [[A[i][j] for j in range(3)] for i in range(3)]
    c00 = a[1][1] * a[2][2] - a[1][2] * a[2][1]
    c01 = a[1][2] * a[2][0] - a[1][0] * a[2][2]
    c02 = a[1][0] * a[2][1] - a[1][1] * a[2][0]
    det = a[0][0] * c00 + a[0][1] * c01 + a[0][2] * c02
    if det_floor is not None:
        det = jnp.where(jnp.abs(det) < det_floor, det_floor, det)
    inv_det = 1.0 / det
    c10 = a[0][2] * a[2][1] - a[0][1] * a[2][2]
    c11 = a[0][0] * a[2][2] - a[0][2] * a[2][0]
    c12 = a[0][1] * a[2][0] - a[0][0] * a[2][1]
    c20 = a[0][1] * a[1][2] - a[0][2] * a[1][1]
    c21 = a[0][2] * a[1][0] - a[0][0] * a[1][2]
    c22 = a[0][0] * a[1][1] - a[0][1] * a[1][0]
    return Factor3([[c00, c01, c02], [c10, c11, c12], [c20, c21, c22]], inv_det)
