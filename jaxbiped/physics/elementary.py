"""The step's transcendentals, vectorized for XLA's CPU backend: ``sin_cos``, ``exponential``, ``logarithm``
and ``inv_sqrt`` of arrays of any shape (float32 or float64; the results have the argument's shape and dtype).

Why: XLA's CPU backend evaluates its own ``sin``, ``cos``, ``exp`` and ``log`` one element at a time (per
element, float32 sin + cos 7.2 ns, float64 18 ns), while the arithmetic here vectorizes like the rest of the
step (float32 sin + cos 1.1-1.5 ns, float64 2.4-3.6 ns). Each is the textbook method (docs/physics.md section
11): reduce the argument by a multiple of pi/2 or ln 2 split in parts, then a truncated series whose remainder
is below half an ulp on the reduced interval. Accuracy against numpy's float64 functions: at most 2.5 ulp in
float32, 2 ulp in float64 (tests/physics/test_algebra.py). Derivatives are the analytic ones
(``jax.custom_jvp``).

What they buy (docs/performance.md section 6, in-process pairs at the benchmark's shape, batch 4096 on 2 CPU
devices): ``sin_cos``, ``exponential`` and ``logarithm`` 1.085x in float32 and 1.17x in float64 (MLIR
emitters), then ``inv_sqrt`` a further 1.09x in float64 (float32 keeps XLA's ``rsqrt``: the same program).

Where they run: only on the CPU backend. Each function is ``jax.lax.platform_dependent`` of the vectorized
arithmetic (``cpu``) and XLA's built-in (``default``: ``lax.sin``/``lax.cos``, ``lax.exp``, ``lax.log``,
``lax.rsqrt``), so a program lowered for a GPU or TPU gets the built-ins, which those backends evaluate
element-parallel already; the choice is made when the program is lowered for its platform, and XLA's
compiler sees only the chosen branch.

``JAXBIPED_ELEMENTARY`` (read once, when this module is imported; ``MODE``) chooses for an A/B comparison:
``vector`` (the default) as above; ``xla``: XLA's built-ins on every backend, the CPU included.
"""
from __future__ import annotations

import decimal
import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxbiped.errors import UsageError

MODES = ("vector", "xla")


def read_mode(environ=None):
    """``JAXBIPED_ELEMENTARY`` of ``environ`` (default ``os.environ``): "vector" (also when unset or empty)
    or "xla"; a one-line UsageError for anything else (the CLI reports it with exit status 2)."""
    env = os.environ if environ is None else environ
    raw = env.get("JAXBIPED_ELEMENTARY", "").strip().lower() or "vector"
    if raw not in MODES:
        raise UsageError(f"JAXBIPED_ELEMENTARY must be vector or xla, not {raw!r}")
    return raw


MODE = read_mode()  # the implementation every function below selects, at trace time


def _split(value, dtype, bits):
    """``value`` (a decimal string) as hi + mid + lo in ``dtype``, hi and mid with ``bits`` significant bits,
    so that k hi and k mid are exact for integers |k| < 2^(mantissa bits - bits)."""
    with decimal.localcontext(prec=60):
        rest, parts = decimal.Decimal(value), []
        for _ in range(2):
            m, e = np.frexp(float(rest))
            part = float(np.ldexp(np.trunc(m * 2.0 ** bits), e - bits))
            parts.append(part)
            rest -= decimal.Decimal(part)
    parts.append(float(dtype(float(rest))))
    return tuple(parts)


_PI_2 = "1.57079632679489661923132169163975144209858469968755291"
_LN2 = "0.693147180559945309417232121458176568075500134360255254"
_LOG2E, _SQRT2 = 1.0 / math.log(2.0), math.sqrt(2.0)  # Python floats: weakly typed in any dtype


class _Elem(NamedTuple):
    """The constants of the elementary functions in one dtype."""

    pi_2: tuple        # pi/2 as hi + mid + lo (``_split``)
    ln2: tuple         # ln 2 as hi + mid + lo
    n_sin: int         # Taylor terms of sin r
    n_cos: int         # Taylor terms of cos r
    n_exp: int         # Taylor terms of e^r
    n_log: int         # atanh terms of ln(1 + f)
    mant: int          # mantissa bits
    bias: int          # exponent bias
    itype: object      # the integer type of the same width
    exp_clamp: tuple   # exp's argument clamp (lo, hi)


_ELEM = {
    "float32": _Elem(_split(_PI_2, np.float32, 12), _split(_LN2, np.float32, 16), 5, 6, 8, 5, 23, 127, jnp.int32,
                     (-104.0, 89.0)),
    "float64": _Elem(_split(_PI_2, np.float64, 33), _split(_LN2, np.float64, 32), 9, 9, 14, 10, 52, 1023,
                     jnp.int64, (-746.0, 710.0)),
}


def _elem(x) -> _Elem:
    name = jnp.result_type(x).name
    if name not in _ELEM:
        raise TypeError(f"elementary: the functions take float32 or float64, not {name}")
    return _ELEM[name]


def _select(x, vector, builtin):
    """``vector(x)`` on the CPU backend and ``builtin(x)`` on the others (``MODE`` "vector"), or ``builtin(x)``
    everywhere (``MODE`` "xla"). x: an array, float32 or float64 (checked here)."""
    x = jnp.asarray(x)
    _elem(x)
    if MODE == "xla":
        return builtin(x)
    return lax.platform_dependent(x, cpu=vector, default=builtin)


def _horner(z, coeffs):
    """sum_i coeffs[i] z^i (coeffs: Python numbers), in lax operations (which trace ~10x faster than jnp's)."""
    acc = _c(z, coeffs[-1])
    for c in coeffs[-2::-1]:
        acc = lax.add(lax.mul(z, acc), _c(z, c))
    return acc


def _c(x, v):
    """The constant v in x's dtype (lax does not promote, and a Python float is float64 under x64)."""
    return np.asarray(v, x.dtype)


def _reduce(x, k, parts):
    """x - k (hi + mid + lo), subtracting the parts in turn (x - k hi exact where |k| fits hi's spare bits)."""
    hi, mid, lo = parts
    return lax.sub(lax.sub(lax.sub(x, lax.mul(k, _c(x, hi))), lax.mul(k, _c(x, mid))), lax.mul(k, _c(x, lo)))


def sin_cos(x):
    """(sin x, cos x) of an array x [rad] (float32 or float64), each of x's shape and dtype: ``_sin_cos_vector``
    on the CPU backend, ``lax.sin`` and ``lax.cos`` elsewhere (``MODE``)."""
    return _select(x, _sin_cos_vector, _sin_cos_builtin)


def _sin_cos_builtin(x):
    return lax.sin(x), lax.cos(x)


@jax.custom_jvp
def _sin_cos_vector(x):
    """(sin x, cos x), vectorized (docs/physics.md section 11). x = k pi/2 + r with |r| <= pi/4 (pi/2 in three
    parts: the reduction's first product is exact for |x| < ~6e3 rad in float32 and ~1.6e6 rad in float64, and
    larger arguments lose accuracy gradually), then the Taylor series of sin r and cos r and the quadrant
    k mod 4. NaN or infinite x gives NaN."""
    x = jnp.asarray(x)
    e = _elem(x)
    itype = e.itype
    k = lax.round(lax.mul(x, _c(x, 2.0 / math.pi)), lax.RoundingMethod.TO_NEAREST_EVEN)
    r = _reduce(x, k, e.pi_2)
    z = lax.mul(r, r)
    s = lax.mul(r, _horner(z, [(-1.0) ** j / math.factorial(2 * j + 1) for j in range(e.n_sin)]))
    c = _horner(z, [(-1.0) ** j / math.factorial(2 * j) for j in range(e.n_cos)])
    q = lax.convert_element_type(k, itype)  # the quadrant is q mod 4: its low two bits
    odd = lax.ne(lax.bitwise_and(q, np.array(1, itype)), np.array(0, itype))
    sn, cn = lax.select(odd, c, s), lax.select(odd, s, c)
    neg_s = lax.ne(lax.bitwise_and(q, np.array(2, itype)), np.array(0, itype))
    neg_c = lax.ne(lax.bitwise_and(lax.add(q, np.array(1, itype)), np.array(2, itype)), np.array(0, itype))
    return lax.select(neg_s, lax.neg(sn), sn), lax.select(neg_c, lax.neg(cn), cn)


@_sin_cos_vector.defjvp
def _sin_cos_jvp(primals, tangents):
    s, c = _sin_cos_vector(primals[0])
    return (s, c), (c * tangents[0], -s * tangents[0])


def _pow2(k, e: _Elem):
    """2^k for integer-valued float arrays k with |k| <= the exponent bias, built from its bits."""
    bits = lax.shift_left(lax.add(lax.convert_element_type(k, e.itype), np.array(e.bias, e.itype)),
                          np.array(e.mant, e.itype))
    return lax.bitcast_convert_type(bits, k.dtype)


def exponential(x):
    """e^x of an array x (float32 or float64), of x's shape and dtype: ``_exponential_vector`` on the CPU
    backend, ``lax.exp`` elsewhere (``MODE``)."""
    return _select(x, _exponential_vector, lax.exp)


@jax.custom_jvp
def _exponential_vector(x):
    """e^x, vectorized (docs/physics.md section 11): x = k ln 2 + r with |r| <= ln 2 / 2, the Taylor series of
    e^r, times 2^k (as two powers of two, so that results near the overflow limit round as the exact value
    would). Overflows to inf and underflows to 0 (XLA's CPU arithmetic flushes subnormals to zero); NaN gives
    NaN."""
    x = jnp.asarray(x)
    e = _elem(x)
    x_lo, x_hi = e.exp_clamp
    x = lax.max(lax.min(x, _c(x, x_hi)), _c(x, x_lo))  # (NaN stays NaN)
    k = lax.round(lax.mul(x, _c(x, _LOG2E)), lax.RoundingMethod.TO_NEAREST_EVEN)
    r = _reduce(x, k, e.ln2)
    p = _horner(r, [1.0 / math.factorial(j) for j in range(e.n_exp)])
    k1 = lax.floor(lax.mul(k, _c(x, 0.5)))
    return lax.mul(lax.mul(p, _pow2(k1, e)), _pow2(lax.sub(k, k1), e))


@_exponential_vector.defjvp
def _exponential_jvp(primals, tangents):
    y = _exponential_vector(primals[0])
    return y, y * tangents[0]


def logarithm(x):
    """ln x of an array x (float32 or float64), of x's shape and dtype: ``_logarithm_vector`` on the CPU
    backend, ``lax.log`` elsewhere (``MODE``)."""
    return _select(x, _logarithm_vector, lax.log)


@jax.custom_jvp
def _logarithm_vector(x):
    """ln x, vectorized (docs/physics.md section 11): x = 2^e (1 + f) with sqrt(1/2) <= 1 + f < sqrt(2) read
    from the bits, then ln(1 + f) = 2 atanh(f / (2 + f)) by its series. 0 (either sign) gives -inf, inf gives
    inf, negative x or NaN gives NaN; a subnormal x is 0, as in all of XLA's CPU arithmetic (it flushes
    subnormals to zero). The special cases are read from the bits, and the division is one reciprocal: XLA
    then fuses the whole function into its consumer's kernel (tested against x, it left the base's select and
    the division in kernels of their own)."""
    x = jnp.asarray(x)
    cst = _elem(x)
    (h, m, lo), nl, mant, bias, itype = cst.ln2, cst.n_log, cst.mant, cst.bias, cst.itype
    dtype = x.dtype
    bits = lax.bitcast_convert_type(x, itype)
    field = lax.bitwise_and(lax.shift_right_logical(bits, np.array(mant, itype)), np.array(2 * bias + 1, itype))
    frac = lax.bitcast_convert_type(lax.bitwise_or(lax.bitwise_and(bits, np.array((1 << mant) - 1, itype)),
                                                   np.array(bias << mant, itype)), dtype)  # in [1, 2)
    big = lax.gt(frac, _c(x, _SQRT2))
    frac = lax.select(big, lax.mul(frac, _c(x, 0.5)), frac)
    e = lax.add(lax.convert_element_type(lax.sub(field, np.array(bias, itype)), dtype),
                lax.convert_element_type(big, dtype))
    f = lax.sub(frac, _c(x, 1.0))
    s = lax.mul(f, lax.div(_c(x, 1.0), lax.add(f, _c(x, 2.0))))
    z = lax.mul(s, s)
    R = lax.mul(z, _horner(z, [2.0 / (2 * j + 3) for j in range(nl)]))  # 2 atanh(s) = 2 s + s R
    y = lax.add(lax.mul(e, _c(x, h)), lax.add(lax.sub(f, lax.mul(s, lax.sub(f, R))), lax.mul(e, _c(x, m + lo))))
    zero, top = np.array(0, itype), np.array(2 * bias + 1, itype)
    inf_bits = np.array(np.asarray(np.inf, dtype).view(itype), itype)
    ok = lax.bitwise_and(lax.gt(bits, zero), lax.bitwise_and(lax.ne(field, zero), lax.ne(field, top)))
    special = lax.select(lax.eq(field, zero), lax.full_like(x, -np.inf),
                         lax.select(lax.eq(bits, inf_bits), lax.full_like(x, np.inf), lax.full_like(x, np.nan)))
    return lax.select(ok, y, special)


@_logarithm_vector.defjvp
def _logarithm_jvp(primals, tangents):
    return _logarithm_vector(primals[0]), tangents[0] / primals[0]


def inv_sqrt(x):
    """1 / sqrt(x) of an array x > 0 (float32 or float64), of x's shape and dtype: ``_inv_sqrt_vector`` on
    the CPU backend, ``lax.rsqrt`` elsewhere (``MODE``). Within 2 ulp in either dtype
    (tests/physics/test_algebra.py)."""
    return _select(x, _inv_sqrt_vector, lax.rsqrt)


def _inv_sqrt_vector(x):
    """float32: XLA's ``rsqrt`` (0.33 ns per element); float64: sqrt(1 / x), since XLA's float64 ``rsqrt``
    (and the ``1 / sqrt`` it rewrites to it) takes 4.8 ns per element against 1.2 ns with the MLIR emitters
    (docs/performance.md section 6)."""
    return lax.rsqrt(x) if x.dtype == jnp.float32 else lax.sqrt(lax.div(_c(x, 1.0), x))
