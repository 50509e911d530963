"""Matrix products in a chosen input dtype: float32, or bfloat16 for the CPU's bf16 units.

:func:`matmul` (dense layers) and :func:`bmm` (batched attention products) are plain
``lax.dot_general`` for "float32". For "bfloat16" the inputs are rounded to bfloat16 and the
product accumulates to a float32 result; the gradient is computed the same way (cotangent
rounded to bf16, both transposed products with bf16 inputs and float32 accumulation). That is
the usual mixed-precision recipe: float32 weights, optimizer state, norms, softmax and sums;
bf16 products. "auto" (the default of :class:`jaxglue.MatcherConfig` and :func:`jaxglue.load`)
picks bf16 only where the CPU has bf16 units (:func:`resolve_compute_dtype`).

Why a custom VJP: autodiff of a mixed-dtype product gives float32-cotangent x bf16-operand
products, which XLA:CPU runs as float32 GEMMs; and products that contract the leading axis
(the weight gradient x^T g) fall back to float32 unless the transposed operand is materialised
row-major first (:func:`_swap_last`). Measured on this project's 2-core CPU (AMX), see
``benchmarks/NOTES.md``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import platform
from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

Array = jax.Array
COMPUTE_DTYPES = ("float32", "bfloat16")
# what a MatcherConfig may hold: a product dtype, or "auto" (resolved per machine, see
# resolve_compute_dtype)
AUTO = "auto"
CONFIG_DTYPES = (*COMPUTE_DTYPES, AUTO)
# environment override of what "auto" resolves to (the test suite pins it to float32)
ENV_VAR = "JAXGLUE_COMPUTE_DTYPE"
# /proc/cpuinfo flags of native bf16 products: AMX tiles, or AVX512-BF16 dot products
BF16_FLAGS = ("amx_bf16", "avx512_bf16")


@dataclasses.dataclass(frozen=True)
class CpuInfo:
    """The host CPU as /proc/cpuinfo names it, and the flags that matter for bf16 products."""

    name: str
    flags: frozenset[str]

    @property
    def native_bf16(self) -> bool:
        """True when the CPU multiplies bf16 natively (AMX or AVX512-BF16); without those units
        XLA:CPU converts bf16 operands and bf16 products are no faster than float32 (measured:
        docs/speed.md)."""
        return any(f in self.flags for f in BF16_FLAGS)

    def describe(self) -> str:
        """e.g. "Intel(R) Xeon(R) ... (amx_bf16, avx512_bf16, avx512f)"."""
        shown = [f for f in (*BF16_FLAGS, "avx512f", "avx2") if f in self.flags]
        return f"{self.name} ({', '.join(shown) or 'no AVX2/AVX-512/bf16 flags'})"


def parse_cpuinfo(text: str) -> CpuInfo:
    """CpuInfo from the text of /proc/cpuinfo (first processor's model name, union of flags)."""
    name, flags = "", set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and not name:
            name = value.strip()
        elif key in ("flags", "Features"):  # x86, ARM
            flags.update(value.split())
    return CpuInfo(name or platform.processor() or "unknown CPU", frozenset(flags))


@functools.cache
def cpu_info() -> CpuInfo:
    """This machine's CPU, read once from /proc/cpuinfo (Linux). Elsewhere the flags are
    unknown (empty), so "auto" resolves to float32, the safe choice."""
    try:
        with open("/proc/cpuinfo") as f:
            return parse_cpuinfo(f.read())
    except OSError:
        return CpuInfo(platform.processor() or platform.machine() or "unknown CPU", frozenset())


def resolve_compute_dtype(compute_dtype: str, cpu: CpuInfo | None = None, backend: str | None = None,
                          env: dict | None = None) -> str:
    """The product dtype that `compute_dtype` ("float32" | "bfloat16" | "auto") means here.

    "auto" is "bfloat16" on a CPU backend whose CPU has native bf16 products (AMX /
    AVX512-BF16, :attr:`CpuInfo.native_bf16`), else "float32" (also on GPUs/TPUs, where the
    bf16 path has not been measured). On the real test splits bf16 products leave F1
    unchanged to three digits (docs/speed.md). ``$JAXGLUE_COMPUTE_DTYPE`` (float32 | bfloat16)
    overrides what "auto" picks. `cpu`, `backend` and `env` default to this process's
    (:func:`cpu_info`, ``jax.default_backend()``, ``os.environ``).
    """
    return _resolve(compute_dtype, cpu, backend, env)[0]


def describe_compute_dtype(compute_dtype: str) -> str:
    """One line for logs: what `compute_dtype` resolves to here and why."""
    got, why = _resolve(compute_dtype)
    return f"matrix products in {got}" + (f" (compute_dtype='auto': {why})" if compute_dtype == AUTO else "")


def _resolve(compute_dtype: str, cpu: CpuInfo | None = None, backend: str | None = None,
             env: dict | None = None) -> tuple[str, str]:
    """(dtype, the reason) for :func:`resolve_compute_dtype` and :func:`describe_compute_dtype`."""
    if compute_dtype in COMPUTE_DTYPES:
        return compute_dtype, "asked for"
    if compute_dtype != AUTO:
        raise ValueError(f"compute_dtype: expected one of {CONFIG_DTYPES}, got {compute_dtype!r}")
    forced = (os.environ if env is None else env).get(ENV_VAR)
    if forced:
        if forced not in COMPUTE_DTYPES:
            raise ValueError(f"${ENV_VAR}: expected one of {COMPUTE_DTYPES}, got {forced!r}")
        return forced, f"${ENV_VAR}={forced}"
    backend = jax.default_backend() if backend is None else backend
    if backend != "cpu":
        return "float32", f"backend {backend}"
    cpu = cpu_info() if cpu is None else cpu
    return ("bfloat16" if cpu.native_bf16 else "float32"), \
        f"CPU {cpu.describe()}: {'native' if cpu.native_bf16 else 'no native'} bf16"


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
