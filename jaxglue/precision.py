"""Matrix products in a chosen input dtype: float32, or bfloat16 for the CPU's bf16 units.

:func:`matmul` (dense layers) and :func:`bmm` (batched attention products) are plain
``lax.dot_general`` for "float32". For "bfloat16" the inputs are rounded to bfloat16 and the
product accumulates to a float32 result; the gradient is computed the same way (cotangent
rounded to bf16, both transposed products with bf16 inputs and float32 accumulation). That is
the usual mixed-precision recipe: float32 weights, optimizer state, norms, softmax and sums;
bf16 products.

Why a custom VJP: autodiff of a mixed-dtype product gives float32-cotangent x bf16-operand
products, which XLA:CPU runs as float32 GEMMs; and products that contract the leading axis
(the weight gradient x^T g) fall back to float32 unless the transposed operand is materialised
row-major first (:func:`_swap_last`). Measured on this project's 2-core CPU (AMX), see
``benchmarks/NOTES.md``.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

Array = jax.Array
COMPUTE_DTYPES = ("float32", "bfloat16")


def _check(compute_dtype: str) -> None:
    if compute_dtype not in COMPUTE_DTYPES:
        raise ValueError(f"compute_dtype: expected one of {COMPUTE_DTYPES}, got {compute_dtype!r}")


def matmul(x: Array, w: Array, compute_dtype: str = "float32") -> Array:
    """x [..., K] @ w [K, F] -> [..., F], products in `compute_dtype`.

    "float32" is the plain product in the inputs' own dtype (float64 under x64); "bfloat16"
    has bf16 inputs and a float32 result (a bf16 *result* would make XLA:CPU fall back to a
    float32 GEMM, 4x slower).
    """
    _check(compute_dtype)
    if compute_dtype == "float32":
        return lax.dot_general(x, w, (((x.ndim - 1,), (0,)), ((), ())))
    cdt = jnp.dtype(compute_dtype)
    # the casts sit outside the custom VJP: their transposes return float32 cotangents
    return _lp_matmul(x.astype(cdt), w.astype(cdt))


def bmm(a: Array, b: Array, compute_dtype: str = "float32", transpose_b: bool = False) -> Array:
    """Batched a [..., N, K] @ b [..., K, M] (or b^T for b [..., M, K] when `transpose_b`)
    -> [..., N, M], products in `compute_dtype` ("float32": the plain product in the inputs'
    dtype; "bfloat16": bf16 inputs, float32 result)."""
    _check(compute_dtype)
    if compute_dtype == "float32":
        return lax.dot_general(a, b, _bmm_dims(a.ndim, transpose_b))
    cdt = jnp.dtype(compute_dtype)
    return _lp_bmm(a.astype(cdt), b.astype(cdt), transpose_b)


def _bmm_dims(ndim: int, transpose_b: bool):
    batch = tuple(range(ndim - 2))
    return (((ndim - 1,), (ndim - 1 if transpose_b else ndim - 2,)), (batch, batch))


def _swap_last(a: Array) -> Array:
    """a with its last two axes swapped, as a row-major copy.

    A bare transpose is folded into the next product as a column-major layout, which XLA:CPU's
    bf16 GEMM does not take (it then converts both operands to float32). Padding one column and
    slicing it off again makes the transpose a real copy (a [512, 512] bf16 copy: ~0.1 ms).
    """
    t = jnp.swapaxes(a, -1, -2)
    return jnp.pad(t, [(0, 0)] * (t.ndim - 1) + [(0, 1)])[..., :-1]


def _f32_dot(a, b, dims, dtype):
    return lax.dot_general(a, b, dims, preferred_element_type=jnp.float32).astype(dtype)


@jax.custom_vjp
def _lp_matmul(x, w):
    return lax.dot_general(x, w, (((x.ndim - 1,), (0,)), ((), ())), preferred_element_type=jnp.float32)


def _lp_matmul_fwd(x, w):
    return _lp_matmul(x, w), (x, w)


def _lp_matmul_bwd(res, g):
    x, w = res
    g = g.astype(x.dtype)
    dx = _f32_dot(g, w, (((g.ndim - 1,), (1,)), ((), ())), x.dtype)           # g @ w^T
    x2, g2 = x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1])
    dw = _f32_dot(_swap_last(x2), g2, (((1,), (0,)), ((), ())), w.dtype)        # x^T @ g
    return dx, dw


_lp_matmul.defvjp(_lp_matmul_fwd, _lp_matmul_bwd)


@partial(jax.custom_vjp, nondiff_argnums=(2,))
def _lp_bmm(a, b, transpose_b):
    return lax.dot_general(a, b, _bmm_dims(a.ndim, transpose_b), preferred_element_type=jnp.float32)


def _lp_bmm_fwd(a, b, transpose_b):
    return _lp_bmm(a, b, transpose_b), (a, b)


def _lp_bmm_bwd(transpose_b, res, g):
    a, b = res
    g = g.astype(a.dtype)
    nn, nt = _bmm_dims(a.ndim, False), _bmm_dims(a.ndim, True)
    if transpose_b:   # y = a b^T:  da = g b,  db = g^T a
        return _f32_dot(g, b, nn, a.dtype), _f32_dot(_swap_last(g), a, nn, b.dtype)
    # y = a b:  da = g b^T,  db = a^T g
    return _f32_dot(g, b, nt, a.dtype), _f32_dot(_swap_last(a), g, nn, b.dtype)


_lp_bmm.defvjp(_lp_bmm_fwd, _lp_bmm_bwd)


def dense_dot_general(compute_dtype: str):
    """A ``dot_general`` for ``nn.Dense(dot_general=...)``: :func:`matmul` (Flax passes the
    standard dense dimension numbers and `precision`, which is unused)."""
    _check(compute_dtype)

    def dg(x, kernel, dimension_numbers, precision=None, preferred_element_type=None):
        del precision, preferred_element_type
        if dimension_numbers != (((x.ndim - 1,), (0,)), ((), ())):
            raise ValueError(f"dense_dot_general: expected dense dimension numbers, got {dimension_numbers}")
        return matmul(x, kernel, compute_dtype)

    return dg
