"""The matcher: keypoint encoder -> L x (self, cross) attention with the prior -> Sinkhorn.

One readable file (LightGlue-style): :class:`MatcherConfig` states every knob and its default,
:class:`Matcher` is a thin Flax module whose forward pass reads like the paper, and the pure
functions it calls live in :mod:`jaxglue.attention` and :mod:`jaxglue.sinkhorn`.

Forward pass for a batch of B pairs padded to N (image 0 = A) and M (image 1 = B) keypoints::

    f_i   = W_in d_i (+ b)                  only when descriptor_dim != model_dim
    f_i  += MLP_kenc([x_i, y_i, score_i])   keypoint encoder ("penc"), positions normalised
                                            as (p - [W/2, H/2]) / (0.7 max(W, H))
    for l in 1..L:                          each layer = self step then cross step; the same
        f += MLP([f || attend(f, f, d2_self)])        weights serve both images
        f += MLP([f || attend(f, f_other, d2_cross)])
    S_ij  = <W f0_i + b, W f1_j + b> / sqrt(D)
    log P = log_optimal_transport(S, bin_score, sinkhorn_iterations)   [B, N+1, M+1]
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from typing import Any, Sequence

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxglue.attention import (MODES, RowPrior, attend, attend_in_chunks, chunk_rows_for, merge_heads,
                               split_heads)
from jaxglue.batch import PairBatch
from jaxglue.precision import CONFIG_DTYPES, dense_dot_general, resolve_compute_dtype
from jaxglue.prior import Prior, assignment_log_prior, cross_sqdist, normalize_keypoints, sqdist
from jaxglue.sinkhorn import (NEG, log_optimal_transport, optimal_transport_scaling,
                              optimal_transport_until_converged)

Array = jax.Array
NORMS = ("layer", "none")
KEYPOINT_SCORES = ("ignored", "detector")
DESCRIPTOR_NORMS = ("l2", "none")


@dataclasses.dataclass(frozen=True)
class MatcherConfig:
    """Every model knob, with the paper's defaults (2 layers, 1 head, probabilistic prior)."""

    descriptor_dim: int = 128          # C: input descriptor size (SIFT 128, SuperPoint 256)
    # "l2": the model divides every descriptor by its L2 norm first, as the features it was
    # trained on are (jaxglue.features, SuperPoint), so cv2.SIFT's raw descriptors (norm ~512)
    # and unit ones give the same matches; "none": descriptors are used as given
    descriptor_norm: str = "l2"
    model_dim: int = 256               # D: a linear input projection is added when C != D
    layers: int = 2                    # L: each layer is one self step and one cross step
    heads: int = 1                     # 1 for the prior modes (paper); 4 for SuperGlue
    attention: str = "probabilistic"   # "none" | "direct" | "probabilistic"
    keypoint_encoder: bool = True      # MLP of normalised (x, y, score) added to descriptors
    keypoint_encoder_layers: tuple[int, ...] = (32, 64, 128, 256)  # SuperGlue's
    # what the keypoint encoder's score input is, the same in training and in jaxglue.match:
    # "ignored" = always 1 (any detector works as is; scores passed to match are not used),
    # "detector" = the detection scores, which match then requires (jaxglue.features gives
    # response / max response per image; SuperPoint its heatmap value; imported SuperGlue)
    keypoint_scores: str = "ignored"
    mlp_norm: str = "layer"            # "layer" (LayerNorm) | "none" (e.g. BatchNorm folded)
    sinkhorn_iterations: int = 100
    sinkhorn_mode: str = "scaling"     # "scaling" (fast, matrix-vector) | "log" (reference)
    # iterations per loop step: the same result for every value; exports set 10 (an ONNX
    # Loop step costs onnxruntime ~0.4 ms on a CPU), XLA runs 1 as fast
    sinkhorn_unroll: int = 1
    # inference (jaxglue.match, match_batch) stops Sinkhorn once every real keypoint's total
    # probability (its row, dustbin included) is within this relative error of 1; the columns
    # are exact after every iteration; sinkhorn_iterations stays the most it runs; 0 = always
    # run sinkhorn_iterations (as does sinkhorn_mode="log", the reference). Training,
    # validation and exports run the fixed count. 3 % stops
    # the shipped model after a median 52 of 100 iterations on TUM test pairs with F1
    # unchanged to 3 digits on both real test splits (docs/speed.md).
    sinkhorn_tolerance: float = 3e-2
    match_threshold: float = 0.2       # on exp(log P) of mutual best matches
    # matches the prior rules out are dropped: m2 > prior_gate in either direction, m2 the
    # squared Mahalanobis distance to the prediction when the prior states its covariance
    # (else in units of 2 % of the image side; prior.gate_matches); 0 = off (every model
    # saved before the field existed); jaxglue.match(prior_gate=...) overrides it per call
    prior_gate: float = 0.0
    # probabilistic: initial sigma of every layer and step, in normalised units (d2 of 10 px
    # in a 640-px image is 2.4e-4: sigma = 0.1 would make the prior negligible at pixel scale)
    sigma_init: float = 1e-3
    direct_sigma: float = 0.1          # direct: fixed sigma (paper)
    bin_score_init: float = 1.0
    # the prior also enters the assignment scores as a robust log-likelihood
    # (prior.assignment_log_prior: -w * nu * log1p(m2 / nu), w and nu trainable), so a precise
    # prior can pick between look-alike keypoints as a window search does; False = the prior
    # enters attention only (the paper, and every model trained before the field existed)
    assignment_prior: bool = False
    assignment_prior_weight_init: float = 0.1   # w at initialisation
    assignment_prior_dof_init: float = 4.0      # nu at initialisation
    # the raw descriptors' cosine similarity also enters the assignment scores,
    # a * (cos - 1) with a trainable a > 0: the learned scores become a residual on the
    # descriptor match, so a room the GNN never saw (or a missing or poor prior) falls back
    # towards descriptor matching instead of below it; False = learned scores only (every
    # model trained before the field existed)
    descriptor_skip: bool = False
    descriptor_skip_init: float = 10.0          # a at initialisation
    # dtype of the GNN's matrix-product inputs. "bfloat16" runs them on the CPU's bf16 units
    # (AMX / AVX512-BF16: ~2-3x the float32 GEMM rate here) with float32 accumulation; the
    # residual stream, LayerNorm, softmax, prior, score matrix and Sinkhorn stay float32.
    # Not bit-compatible with float32 (99.6 % of matches identical, single probabilities of
    # ambiguous keypoints move by up to ~0.5; F1 unchanged to 3 digits on the real test splits).
    # "auto" = bfloat16 where the CPU has bf16 units, else float32, resolved when the model is
    # traced (precision.resolve_compute_dtype; $JAXGLUE_COMPUTE_DTYPE overrides), see docs/speed.md.
    compute_dtype: str = "auto"

    def __post_init__(self):
        def need(cond, field, what):
            if not cond:
                raise ValueError(f"MatcherConfig.{field}: expected {what}, got {getattr(self, field)!r}")

        need(self.descriptor_dim > 0, "descriptor_dim", "a positive int")
        need(self.descriptor_norm in DESCRIPTOR_NORMS, "descriptor_norm", f"one of {DESCRIPTOR_NORMS}")
        need(self.model_dim > 0, "model_dim", "a positive int")
        need(self.layers >= 1, "layers", "at least 1")
        need(self.heads >= 1 and self.model_dim % self.heads == 0, "heads",
             f"a divisor of model_dim={self.model_dim}")
        need(self.attention in MODES, "attention", f"one of {MODES}")
        need(self.mlp_norm in NORMS, "mlp_norm", f"one of {NORMS}")
        need(self.keypoint_scores in KEYPOINT_SCORES, "keypoint_scores", f"one of {KEYPOINT_SCORES}")
        need(self.sinkhorn_iterations >= 1, "sinkhorn_iterations", "at least 1")
        need(self.sinkhorn_mode in ("scaling", "log"), "sinkhorn_mode", "'scaling' or 'log'")
        need(self.sinkhorn_unroll >= 1, "sinkhorn_unroll", "at least 1")
        need(0.0 <= self.sinkhorn_tolerance < 1.0, "sinkhorn_tolerance", "a relative error in [0, 1) (0 = fixed count)")
        need(self.compute_dtype in CONFIG_DTYPES, "compute_dtype", f"one of {CONFIG_DTYPES}")
        need(0.0 <= self.match_threshold < 1.0, "match_threshold", "a value in [0, 1)")
        need(math.isfinite(self.prior_gate) and self.prior_gate >= 0, "prior_gate",
             "a finite number >= 0 (a squared Mahalanobis distance; 0 = off)")
        need(self.sigma_init > 0, "sigma_init", "a positive number")
        need(self.direct_sigma > 0, "direct_sigma", "a positive number")
        need(not self.assignment_prior or self.attention != "none", "assignment_prior",
             "False for attention='none' (a model without a prior)")
        need(self.assignment_prior_weight_init > 0, "assignment_prior_weight_init", "a positive number")
        need(self.assignment_prior_dof_init > 0, "assignment_prior_dof_init", "a positive number")
        need(self.descriptor_skip_init > 0, "descriptor_skip_init", "a positive number")
        object.__setattr__(self, "keypoint_encoder_layers", tuple(self.keypoint_encoder_layers))

    @property
    def uses_prior(self) -> bool:
        return self.attention != "none"

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict) -> "MatcherConfig":
        """A config from its JSON form (as saved in checkpoints), strictly: every field must be
        present with its type (ValueError naming the field), except fields added after the
        first checkpoints, which take the value that older models were trained with
        (:data:`LEGACY_FIELDS`)."""
        if not isinstance(d, dict):
            raise ValueError(f"MatcherConfig: expected a JSON object of fields, got {type(d).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(fields)
        if unknown:
            raise ValueError(f"MatcherConfig: unknown fields {sorted(unknown)} "
                             f"(written by a newer jaxglue?)")
        d = {**LEGACY_FIELDS, **d}
        missing = sorted(set(fields) - set(d))
        if missing:
            raise ValueError(f"MatcherConfig: missing fields {missing} (a truncated or hand-edited config; "
                             f"refusing to fill them with today's defaults)")
        for name, value in d.items():
            want = _FIELD_TYPES[name]
            ok = (isinstance(value, bool) if want is bool else
                  isinstance(value, int) and not isinstance(value, bool) if want is int else
                  isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                  if want is float else
                  isinstance(value, str) if want is str else
                  isinstance(value, (list, tuple)) and all(isinstance(v, int) and not isinstance(v, bool)
                                                           for v in value))
            if not ok:
                raise ValueError(f"MatcherConfig.{name}: expected {want.__name__ if want is not tuple else 'a list of ints'}, "
                                 f"got {value!r} ({type(value).__name__})")
        return cls(**d)


# fields added after the first saved models, with the value those models were trained with
LEGACY_FIELDS = {
    "keypoint_scores": "detector",   # the encoder saw detector scores before the field existed
    "sinkhorn_mode": "log",          # the only Sinkhorn before the scaling-domain one
    "compute_dtype": "float32",
    "sinkhorn_unroll": 1,            # changes the loop, not the result
    # an inference-only stopping rule (training never used it): older models get today's
    "sinkhorn_tolerance": 3e-2,
    # every earlier model was trained on unit descriptors: normalising is what they expect
    "descriptor_norm": "l2",
    "assignment_prior": False,       # the prior entered attention only
    "assignment_prior_weight_init": 0.1,
    "assignment_prior_dof_init": 4.0,
    "descriptor_skip": False,        # scores were the GNN's alone
    "descriptor_skip_init": 10.0,
    "prior_gate": 0.0,               # no gate
}
_FIELD_TYPES = {"descriptor_dim": int, "model_dim": int, "layers": int, "heads": int, "attention": str,
                "keypoint_encoder": bool, "keypoint_encoder_layers": tuple, "keypoint_scores": str,
                "mlp_norm": str, "sinkhorn_iterations": int, "sinkhorn_mode": str, "match_threshold": float,
                "sinkhorn_unroll": int, "sigma_init": float, "direct_sigma": float, "bin_score_init": float,
                "compute_dtype": str, "descriptor_norm": str, "sinkhorn_tolerance": float,
                "assignment_prior": bool, "assignment_prior_weight_init": float,
                "assignment_prior_dof_init": float, "descriptor_skip": bool, "descriptor_skip_init": float,
                "prior_gate": float}


@flax.struct.dataclass
class MatcherParams:
    """Model weights together with their config (the config is static pytree metadata)."""

    variables: Any
    config: MatcherConfig = flax.struct.field(pytree_node=False)

    def with_compute_dtype(self, compute_dtype: str) -> "MatcherParams":
        """The same weights run with another matrix-product dtype ("float32" | "bfloat16" |
        "auto", see :func:`jaxglue.precision.resolve_compute_dtype`).

        Weights are float32 in every case, so a model trained in one dtype runs in the other.
        """
        return MatcherParams(self.variables, dataclasses.replace(self.config, compute_dtype=compute_dtype))

    def with_prior_gate(self, prior_gate: float) -> "MatcherParams":
        """The same model with another default prior gate (``MatcherConfig.prior_gate``: drop
        matches whose squared Mahalanobis distance to the prior's prediction exceeds it; 0 =
        off). Inference only: the weights do not depend on it."""
        return MatcherParams(self.variables, dataclasses.replace(self.config, prior_gate=prior_gate))


# ----------------------------------------------------------------------------- modules

def dense(features: int, name: str, compute_dtype: str = "float32", **kw) -> nn.Dense:
    """nn.Dense whose product runs with `compute_dtype` inputs and a float32 result.

    float32 is plain nn.Dense. Otherwise the product is :func:`jaxglue.precision.matmul`
    (bf16 inputs, float32 accumulation, bf16 gradient products) plus the float32 bias.
    Parameters stay float32 under the same names, so checkpoints are shared.
    """
    if compute_dtype == "float32":
        return nn.Dense(features, name=name, **kw)
    return nn.Dense(features, name=name, dot_general=dense_dot_general(compute_dtype), **kw)


class MLP(nn.Module):
    """Dense -> [norm] -> ReLU ... -> Dense; the last bias starts at 0 (as SuperGlue)."""

    features: Sequence[int]
    norm: str = "layer"
    compute_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: Array) -> Array:
        for i, f in enumerate(self.features):
            last = i == len(self.features) - 1
            x = dense(f, f"dense_{i}", self.compute_dtype, bias_init=nn.initializers.zeros)(x)
            if not last:
                if self.norm == "layer":
                    x = nn.LayerNorm(name=f"norm_{i}")(x)
                x = nn.relu(x)
        return x


def unit_descriptors(desc: Array) -> Array:
    """[..., C] descriptors divided by their L2 norm; zero rows (padding) stay zero.

    Scaled by the largest |component| first, so that descriptors whose squares overflow
    float32 (|d| > ~1e19) still come out as unit vectors instead of zeros."""
    peak = jnp.max(jnp.abs(desc), -1, keepdims=True)
    d = desc / jnp.maximum(peak, jnp.finfo(desc.dtype).tiny)
    return d * jax.lax.rsqrt(jnp.maximum(jnp.sum(d * d, -1, keepdims=True), jnp.finfo(desc.dtype).tiny))


def descriptor_cosine(unit0: Array, unit1: Array) -> Array:
    """[B, N, M] cosine similarity of unit descriptors unit0 [B, N, C] and unit1 [B, M, C]
    (:func:`unit_descriptors`; zero rows, i.e. padding, give 0), in float32."""
    return jnp.einsum("bnc,bmc->bnm", unit0.astype(jnp.float32), unit1.astype(jnp.float32),
                      precision=jax.lax.Precision.HIGHEST)


def normalize_for_encoder(kpts: Array, size: Array) -> Array:
    """SuperGlue's keypoint normalisation: (p - [W/2, H/2]) / (0.7 max(W, H)).

    kpts: [B, N, 2] pixels; size: [B, 2] (H, W) -> [B, N, 2].
    """
    wh = size[:, ::-1].astype(kpts.dtype)
    return (kpts - wh[:, None, :] / 2) / (0.7 * jnp.max(wh, -1))[:, None, None]


class AttentionalStep(nn.Module):
    """One self or cross step for both images with shared weights (a SuperGlue GNN layer)."""

    config: MatcherConfig

    @nn.compact
    def __call__(self, f0, f1, mask0, mask1, cross: bool, prior_0: RowPrior | None = None,
                 prior_1: RowPrior | None = None, sigma=None):
        """f0: [B, N, D], f1: [B, M, D]; prior_0 is the prior of image 0's queries (its d2
        [B, N, N] self / [B, N, M] cross), prior_1 likewise. Returns updated (f0, f1)."""
        cfg = self.config
        D, H, cdt = cfg.model_dim, cfg.heads, cfg.compute_dtype
        # q, k, v are float32 even though only bf16 products read them (see precision.matmul)
        q_proj, k_proj, v_proj = (dense(D, n, cdt) for n in ("q", "k", "v"))
        merge = dense(D, "merge", cdt)
        mlp = MLP((2 * D, D), cfg.mlp_norm, cdt, name="mlp")
        # the attention maps are kept only when asked for (forward(capture_attention=True))
        capture = self.is_mutable_collection("intermediates")

        def attend_with(q, k, v, mask, prior, tag):
            chunk = None if capture else chunk_rows_for(q.shape[2], k.shape[2])
            if chunk is not None:   # large logits: row chunks that stay in the cache
                return attend_in_chunks(q, k, v, mask, cfg.attention, prior, sigma, cdt, chunk)
            d2, valid = (None, None) if prior is None else (prior.d2(), prior.valid)
            m, a = attend(q, k, v, mask, cfg.attention, d2, valid, sigma, cdt)
            self.sow("intermediates", tag, a)
            return m

        # the shared dense layers run once on both images' rows ([B, N + M, D]): one product
        # of twice the rows instead of two (each row's result is the same)
        N = f0.shape[1]
        f = jnp.concatenate([f0, f1], 1)
        q, k, v = (split_heads(p(f), H) for p in (q_proj, k_proj, v_proj))
        (q0, q1), (k0, k1), (v0, v1) = ((x[:, :, :N], x[:, :, N:]) for x in (q, k, v))
        src0, src1 = ((k1, v1, mask1), (k0, v0, mask0)) if cross else ((k0, v0, mask0), (k1, v1, mask1))
        m0 = attend_with(q0, *src0, prior_0, "attention0")
        m1 = attend_with(q1, *src1, prior_1, "attention1")
        delta = mlp(jnp.concatenate([f, merge(merge_heads(jnp.concatenate([m0, m1], 2)))], -1))
        return f0 + delta[:, :N], f1 + delta[:, N:]


def self_row_prior(kpts: Array, size: Array) -> RowPrior:
    """The self prior of one image's keypoints [B, N, 2] (pixels; size [B, 2] = (H, W)):
    d2 = :func:`jaxglue.prior.self_sqdist`, row by row."""
    def d2_of_rows(rows):
        return sqdist(normalize_keypoints(rows, size), normalize_keypoints(kpts, size))
    return RowPrior(kpts, d2_of_rows).with_full()


def cross_row_prior(pred: Array, valid: Array, metric: Array | None, kpts_other: Array, size_other: Array) -> RowPrior:
    """The cross prior of one image's predictions pred [B, N, 2] (valid [B, N], metric
    [B, N, 2, 2] or None) against the other image's keypoints [B, M, 2]:
    d2 = :func:`jaxglue.prior.cross_sqdist`, row by row."""
    def d2_of_rows(rows):
        p, v, m = rows
        return cross_sqdist(p, v, kpts_other, size_other, m)
    return RowPrior((pred, valid, metric), d2_of_rows, valid).with_full()


def step_priors(batch: PairBatch) -> tuple[dict, dict]:
    """The priors of the self and the cross steps (``prior_0`` / ``prior_1`` of
    :class:`AttentionalStep`), row by row: large attention computes its distances chunk by
    chunk, the other steps read one matrix computed once. The self prior needs only the
    keypoints; the cross prior ({} without ``batch.prior``) comes from the predictions, padded
    rows invalid whatever the caller padded them with (padded keys are masked in attend)."""
    kw_self = dict(prior_0=self_row_prior(batch.kpts0, batch.size0), prior_1=self_row_prior(batch.kpts1, batch.size1))
    pr = batch.prior
    if pr is None:
        return kw_self, {}
    vA, vB = pr.valid_A & batch.mask0, pr.valid_B & batch.mask1
    return kw_self, dict(prior_0=cross_row_prior(pr.pred_AB, vA, pr.metric_AB, batch.kpts1, batch.size1),
                         prior_1=cross_row_prior(pr.pred_BA, vB, pr.metric_BA, batch.kpts0, batch.size0))


class Matcher(nn.Module):
    """Attentional GNN + optimal transport. ``apply(variables, batch) -> log P [B, N+1, M+1]``."""

    config: MatcherConfig

    @nn.compact
    def __call__(self, batch: PairBatch, early_stop: bool = False) -> Array:
        """`early_stop`: stop Sinkhorn at ``config.sinkhorn_tolerance`` (inference only: not
        reverse-differentiable); False runs ``sinkhorn_iterations`` exactly."""
        # "auto" becomes this machine's product dtype here, at trace time
        cfg = dataclasses.replace(self.config, compute_dtype=resolve_compute_dtype(self.config.compute_dtype))
        f0, f1 = batch.desc0, batch.desc1
        if cfg.descriptor_norm == "l2" or cfg.descriptor_skip:
            u0, u1 = unit_descriptors(f0), unit_descriptors(f1)
        # float32 cosine of the inputs, whatever the compute dtype and descriptor_norm
        skip = descriptor_cosine(u0, u1) if cfg.descriptor_skip else None
        if cfg.descriptor_norm == "l2":
            f0, f1 = u0, u1
        if cfg.descriptor_dim != cfg.model_dim:
            proj = dense(cfg.model_dim, "input_proj", cfg.compute_dtype)
            f0, f1 = proj(f0), proj(f1)
        if cfg.keypoint_encoder:
            kenc = MLP((*cfg.keypoint_encoder_layers, cfg.model_dim), cfg.mlp_norm, cfg.compute_dtype,
                       name="kenc")
            s0, s1 = batch.scores0, batch.scores1
            if cfg.keypoint_scores == "ignored":
                s0, s1 = jnp.ones_like(s0), jnp.ones_like(s1)
            x0 = jnp.concatenate([normalize_for_encoder(batch.kpts0, batch.size0), s0[..., None]], -1)
            x1 = jnp.concatenate([normalize_for_encoder(batch.kpts1, batch.size1), s1[..., None]], -1)
            f0, f1 = f0 + kenc(x0.astype(f0.dtype)), f1 + kenc(x1.astype(f1.dtype))

        pr = batch.prior if cfg.uses_prior else None
        kw_self, kw_cross = step_priors(batch) if cfg.uses_prior else ({}, {})
        if cfg.attention == "probabilistic":
            # sigma = exp(log_sigma) > 0 always; [L, 2] = (self, cross) per layer
            log_sigma = self.param("log_sigma", nn.initializers.constant(jnp.log(cfg.sigma_init)),
                                   (cfg.layers, 2))
            sigmas = jnp.exp(log_sigma)
        else:
            sigmas = jnp.full((cfg.layers, 2), cfg.direct_sigma)

        for layer in range(cfg.layers):
            s_self = dict(kw_self, sigma=sigmas[layer, 0]) if cfg.uses_prior else {}
            s_cross = dict(kw_cross, sigma=sigmas[layer, 1]) if pr is not None else {}
            f0, f1 = AttentionalStep(cfg, name=f"layers_{2 * layer}")(
                f0, f1, batch.mask0, batch.mask1, False, **s_self)
            f0, f1 = AttentionalStep(cfg, name=f"layers_{2 * layer + 1}")(
                f0, f1, batch.mask0, batch.mask1, True, **s_cross)

        # the score matrix stays float32 in every compute dtype: |S| reaches tens, and bf16's
        # 3 significant digits there would move log P by ~0.1
        final = nn.Dense(cfg.model_dim, name="final_proj")
        m0, m1 = final(f0), final(f1)
        scores = jnp.einsum("bnd,bmd->bnm", m0, m1) / jnp.sqrt(jnp.asarray(cfg.model_dim, m0.dtype))
        if cfg.assignment_prior:
            # [2] = log (weight, dof); trained at the prior widths' learning rate
            log_ap = self.param("log_assignment_prior", lambda _: initial_log_assignment_prior(cfg))
            if pr is not None:
                w, dof = jnp.exp(log_ap[0]), jnp.exp(log_ap[1])
                p0, p1 = kw_cross["prior_0"], kw_cross["prior_1"]
                scores = scores + assignment_log_prior(p0.d2(), p0.valid, p1.d2(), p1.valid, w, dof)
        if skip is not None:
            log_a = self.param("log_descriptor_skip", nn.initializers.constant(jnp.log(cfg.descriptor_skip_init)), ())
            scores = scores + jnp.exp(log_a) * (skip - 1.0)
        bin_score = self.param("bin_score", nn.initializers.constant(cfg.bin_score_init), ())
        if early_stop and cfg.sinkhorn_mode == "scaling" and cfg.sinkhorn_tolerance > 0:
            log_P, _ = optimal_transport_until_converged(scores, bin_score, cfg.sinkhorn_iterations,
                                                         cfg.sinkhorn_tolerance, batch.mask0, batch.mask1)
            return log_P
        ot = optimal_transport_scaling if cfg.sinkhorn_mode == "scaling" else log_optimal_transport
        return ot(scores, bin_score, cfg.sinkhorn_iterations, batch.mask0, batch.mask1, cfg.sinkhorn_unroll)


def initial_log_assignment_prior(config: MatcherConfig) -> Array:
    """[2] log (weight, dof) the assignment prior starts from (``log_assignment_prior``)."""
    return jnp.log(jnp.asarray([config.assignment_prior_weight_init, config.assignment_prior_dof_init], jnp.float32))


# ----------------------------------------------------------------------------- pure wrappers

def sigmas(params: MatcherParams) -> Array | None:
    """Current prior widths [L, 2] (self, cross) of a probabilistic model, else None."""
    if params.config.attention != "probabilistic":
        return None
    return jnp.exp(params.variables["params"]["log_sigma"])


def forward(params: MatcherParams, batch: PairBatch, capture_attention: bool = False,
            early_stop: bool = False):
    """log P [B, N+1, M+1] of a batch (and the attention maps when `capture_attention`).

    `early_stop`: Sinkhorn stops at ``config.sinkhorn_tolerance`` (what ``jaxglue.match``
    runs; not reverse-differentiable); the default runs ``sinkhorn_iterations`` exactly."""
    model = Matcher(params.config)
    if capture_attention:
        out, state = model.apply(params.variables, batch, early_stop, mutable=["intermediates"])
        return out, state["intermediates"]
    return model.apply(params.variables, batch, early_stop)


def first_argmax(x: Array, axis: int) -> Array:
    """``jnp.argmax(x, axis)`` for finite x (the first index of the maximum), as two plain
    reductions: XLA:CPU runs argmax's (value, index) reduction as a scalar loop, ~8x slower
    on a [2049, 2049] matrix (19 vs 2.2 ms). Indices are compared as float32, exact below 2^24.
    A row holding NaN gives its last index instead of NaN's (callers reject non-finite
    assignments anyway)."""
    n = x.shape[axis]
    mx = jnp.max(x, axis, keepdims=True)
    iota = jax.lax.broadcasted_iota(jnp.float32, x.shape, axis)
    idx = jnp.min(jnp.where(x == mx, iota, jnp.float32(n)), axis)
    return jnp.minimum(idx, n - 1).astype(jnp.int32)


def extract_matches(log_P: Array, mask0: Array, mask1: Array, threshold: float):
    """Mutual-argmax matches of the assignment without dustbins, above `threshold`.

    Args:
      log_P: [B, N+1, M+1]; mask0: [B, N]; mask1: [B, M]; threshold on exp(log P).

    Returns:
      matches0 [B, N] int32 (-1 = unmatched), matches1 [B, M], matching_scores0 [B, N],
      matching_scores1 [B, M]: SuperGlue's scores, exp(log P) of each keypoint's mutual best
      match *before* the threshold (so a mutual pair below it keeps its probability while
      its match is -1), 0 for keypoints without a mutual best (and for padding).
    """
    P = log_P[:, :-1, :-1]
    max0 = jnp.max(P, 2)
    idx0, idx1 = first_argmax(P, 2), first_argmax(P, 1)
    N, M = P.shape[1], P.shape[2]
    mutual0 = jnp.take_along_axis(idx1, idx0, 1) == jnp.arange(N)[None]
    mutual1 = jnp.take_along_axis(idx0, idx1, 1) == jnp.arange(M)[None]
    # a maximum at NEG is a padded column, not a match
    mutual0 = mutual0 & mask0 & (max0 > NEG / 2)
    ms0 = jnp.where(mutual0, jnp.exp(max0), 0.0)
    ms1 = jnp.where(mutual1 & mask1, jnp.take_along_axis(ms0, idx1, 1), 0.0)
    valid0 = mutual0 & (ms0 > threshold)
    # gathered as int32: ONNX Runtime has no Where/Gather kernels for bool (keeps it exportable)
    valid1 = mutual1 & mask1 & (jnp.take_along_axis(valid0.astype(jnp.int32), idx1, 1) > 0)
    matches0 = jnp.where(valid0, idx0, -1).astype(jnp.int32)
    matches1 = jnp.where(valid1, idx1, -1).astype(jnp.int32)
    return matches0, matches1, ms0, ms1


def init_variables(config: MatcherConfig, key: Array) -> Any:
    """Fresh weights for `config` (shapes do not depend on the keypoint count).

    Compiled once per config (the key is traced, so every seed reuses it): flax's init runs the
    whole forward pass on a dummy pair, which op by op costs ~15 s on a 2-core CPU against ~6 s
    compiled, with the same values to the bit."""
    return _init_compiled(config, key)


@functools.partial(jax.jit, static_argnums=0)
def _init_compiled(config: MatcherConfig, key: Array) -> Any:
    n, C = 4, config.descriptor_dim
    k, v, size = jnp.zeros((1, n, 2)), jnp.ones((1, n), bool), jnp.array([[480.0, 640.0]])
    prior = Prior(k, k, k, v, k, v, size, size) if config.uses_prior else None
    dummy = PairBatch(k, k, jnp.zeros((1, n, C)), jnp.zeros((1, n, C)), jnp.ones((1, n)), jnp.ones((1, n)),
                      v, v, size, size, prior)
    return Matcher(config).init(key, dummy)
