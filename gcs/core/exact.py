"""Compiled twins of the Python and numpy scalar operations the controller used to do one by one, equal
to them to the last bit (the offline log is reproducible bit for bit across this change: the closed loop
amplifies a single rounding difference to about 1e-6 relative within a few hundred steps).

- `py_hypot`: Python's `math.hypot` of two numbers (CPython's `vector_norm`: scaled, squared and summed
  without loss, then corrected once), which is not C's `hypot` (numpy's and numba's) in about 0.2 % of
  cases. The exact product error uses Dekker's split instead of an fma (the same value).
- `smooth_max3`'s arithmetic is plain IEEE (exp and log are the C library's, as in Python).
- numpy's sum of a few float64 values is the sequential sum; `a @ b` of two vectors is BLAS's ddot, which
  numba's `@` calls too. The tests hold each twin to its Python counterpart on random and recorded input.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, inline="always")
def _split(x: float) -> tuple[float, float]:
    t = x * 134217729.0  # 2^27 + 1 (Veltkamp)
    hi = t - (t - x)
    return hi, x - hi


@njit(cache=True, inline="always")
def _two_prod(x: float, y: float) -> tuple[float, float]:
    """x * y and its exact rounding error (what fma(x, y, -x * y) gives)."""
    z = x * y
    xh, xl = _split(x)
    yh, yl = _split(y)
    return z, xl * yl - (((z - xh * yh) - xl * yh) - xh * yl)


@njit(cache=True)
def py_hypot(a: float, b: float) -> float:
    """Python's math.hypot(a, b), bit for bit."""
    x0, x1 = abs(a), abs(b)
    nan = math.isnan(x0) or math.isnan(x1)
    top = 0.0
    if x0 > top:
        top = x0
    if x1 > top:
        top = x1
    if math.isinf(top):
        return top
    if nan:
        return math.nan
    if top == 0.0:
        return top
    _, e = math.frexp(top)
    if e < -1023:  # subnormal: as CPython, rescale by DBL_MIN
        tiny = 2.2250738585072014e-308
        return tiny * py_hypot(x0 / tiny, x1 / tiny)
    scale = math.ldexp(1.0, -e)
    csum, frac1, frac2 = 1.0, 0.0, 0.0
    for x in (x0 * scale, x1 * scale):
        hi, lo = _two_prod(x, x)
        s = csum + hi
        frac2 += (csum - s) + hi
        csum = s
        frac1 += lo
    h = math.sqrt(csum - 1.0 + (frac1 + frac2))
    hi, lo = _two_prod(-h, h)
    s = csum + hi
    frac2 += (csum - s) + hi
    csum = s
    frac1 += lo
    x = csum - 1.0 + (frac1 + frac2)
    h += x / (2.0 * h)
    return h / scale


@njit(cache=True)
def smooth_max3_nb(a: float, b: float, c: float, temperature: float) -> tuple[float, float]:
    """`gcs.core.barrier.smooth_max3` compiled (Python's max of three: the first largest)."""
    top = a
    if b > top:
        top = b
    if c > top:
        top = c
    ea = math.exp((a - top) / temperature)
    eb = math.exp((b - top) / temperature)
    ec = math.exp((c - top) / temperature)
    s = ea + eb + ec
    return top + temperature * math.log(s), ea / s
