"""Import pretrained SuperGlue weights (PyTorch ``state_dict``) into jaxglue.

SuperGlue's public release (no-prior, 4 heads, L layers = 2L GNN layers alternating self and
cross) maps onto :class:`jaxglue.model.Matcher` with ``attention="none"``, ``heads=4``,
``mlp_norm="none"``:

* ``kenc.encoder.{0,3,6,9,12}`` (Conv1d k=1) -> ``kenc/dense_{0..4}``; the eval-mode BatchNorm
  layers ``kenc.encoder.{1,4,7,10}`` are folded exactly into the preceding convolution.
* ``gnn.layers.{i}.attn.proj.{0,1,2}`` -> ``layers_{i}/{q,k,v}``, ``attn.merge`` -> ``merge``,
  ``mlp.{0,1,3}`` (conv, BN, conv) -> ``mlp/dense_0`` (BN folded), ``mlp/dense_1``.
* ``final_proj`` -> ``final_proj``; ``bin_score`` -> ``bin_score``.
* SuperGlue splits channels into heads with ``view(B, dim_per_head, heads, N)``, i.e. channel
  c = d * heads + h; jaxglue uses c = h * dim_per_head + d, so q/k/v outputs and merge inputs
  are permuted accordingly.

Input: a ``.npz`` of the state dict's tensors (key -> array), a ``.pth``/``.pt`` file when
PyTorch happens to be installed (it is not a dependency), or a mapping of arrays.
Command line: ``python -m jaxglue.convert superglue_outdoor.pth OUT_DIR`` writes a jaxglue
checkpoint that ``jaxglue.load`` and ``train.py --init`` read.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys
from pathlib import Path
from typing import Mapping

import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from jaxglue.api import init
from jaxglue.model import MatcherConfig, MatcherParams, initial_log_assignment_prior

BN_EPS = 1e-5  # torch.nn.BatchNorm1d default, used by SuperGlue


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Tensors of a SuperGlue checkpoint file (.npz, or .pth/.pt with torch installed)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path: no such file {path}")
    if path.suffix == ".npz":
        with np.load(path) as f:
            return {k: np.asarray(f[k]) for k in f.files}
    if path.suffix in (".pth", ".pt"):
        try:
            import torch  # noqa: PLC0415 - optional dependency
        except ImportError as e:
            raise ValueError(
                f"path: reading {path.name} needs PyTorch, which jaxglue does not depend on. "
                "Convert it once where torch is installed: python -c \"import torch, numpy as np; "
                f"sd = torch.load('{path.name}', map_location='cpu'); "
                "np.savez('superglue.npz', **{k: v.numpy() for k, v in sd.items()})\"") from e
        sd = torch.load(str(path), map_location="cpu")
        return {k: v.detach().cpu().numpy() for k, v in sd.items()}
    raise ValueError(f"path: expected a .npz, .pth or .pt file, got {path.name}")


def _get(sd: Mapping[str, np.ndarray], key: str) -> np.ndarray:
    if key not in sd:
        raise ValueError(f"state_dict: missing key {key!r} (is this a SuperGlue checkpoint?)")
    return np.asarray(sd[key], np.float32)


def _conv(sd, prefix) -> tuple[np.ndarray, np.ndarray]:
    """Conv1d(k=1) weight [out, in, 1] and bias -> (W [out, in], b [out])."""
    w = _get(sd, prefix + ".weight")
    if w.ndim == 3:
        w = w[..., 0]
    return w, _get(sd, prefix + ".bias")


def _fold_bn(w, b, sd, prefix) -> tuple[np.ndarray, np.ndarray]:
    """Fold eval-mode BatchNorm y = g (x - mu) / sqrt(var + eps) + beta into (w, b)."""
    g, beta = _get(sd, prefix + ".weight"), _get(sd, prefix + ".bias")
    mu, var = _get(sd, prefix + ".running_mean"), _get(sd, prefix + ".running_var")
    s = g / np.sqrt(var + BN_EPS)
    return w * s[:, None], s * (b - mu) + beta


def _dense(w, b) -> dict:
    return {"kernel": jnp.asarray(w.T), "bias": jnp.asarray(b)}


def head_permutation(dim: int, heads: int) -> np.ndarray:
    """perm[c_jaxglue] = c_superglue for c_jaxglue = h * dh + d, c_superglue = d * heads + h."""
    dh = dim // heads
    c = np.arange(dim)
    return (c % dh) * heads + c // dh


def from_superglue(state_dict: Mapping[str, np.ndarray], heads: int = 4,
                   sinkhorn_iterations: int = 100, match_threshold: float = 0.2) -> MatcherParams:
    """MatcherParams equivalent to a SuperGlue ``state_dict`` (no prior, `heads` heads)."""
    sd = dict(state_dict)
    gnn = sorted({int(m.group(1)) for k in sd if (m := re.match(r"gnn\.layers\.(\d+)\.", k))})
    if not gnn or gnn != list(range(len(gnn))) or len(gnn) % 2:
        raise ValueError(f"state_dict: expected gnn.layers.0..2L-1 (self/cross pairs), found {gnn}")
    enc = sorted({int(m.group(1)) for k in sd if (m := re.match(r"kenc\.encoder\.(\d+)\.weight", k))})
    convs = [i for i in enc if _get(sd, f"kenc.encoder.{i}.weight").ndim == 3]
    final_w, _ = _conv(sd, "final_proj")
    D = final_w.shape[0]
    if D % heads:
        raise ValueError(f"heads: {heads} does not divide the descriptor dim {D}")
    kenc_layers = tuple(_get(sd, f"kenc.encoder.{i}.weight").shape[0] for i in convs[:-1])
    config = MatcherConfig(descriptor_dim=D, model_dim=D, layers=len(gnn) // 2, heads=heads,
                           attention="none", keypoint_encoder=bool(convs), keypoint_scores="detector",
                           keypoint_encoder_layers=kenc_layers or (32, 64, 128, 256), mlp_norm="none",
                           sinkhorn_iterations=sinkhorn_iterations, match_threshold=match_threshold,
                           # the published model's fixed count, so imports reproduce the reference
                           sinkhorn_tolerance=0.0)
    params: dict = {}
    if convs:
        kenc = {}
        for n, i in enumerate(convs):
            w, b = _conv(sd, f"kenc.encoder.{i}")
            if n < len(convs) - 1:
                w, b = _fold_bn(w, b, sd, f"kenc.encoder.{i + 1}")
            kenc[f"dense_{n}"] = _dense(w, b)
        params["kenc"] = kenc
    perm = head_permutation(D, heads)
    for i in gnn:
        p = f"gnn.layers.{i}"
        layer = {}
        for name, j in (("q", 0), ("k", 1), ("v", 2)):
            w, b = _conv(sd, f"{p}.attn.proj.{j}")
            layer[name] = _dense(w[perm], b[perm])
        w, b = _conv(sd, f"{p}.attn.merge")
        layer["merge"] = _dense(w[:, perm], b)
        w0, b0 = _fold_bn(*_conv(sd, f"{p}.mlp.0"), sd, f"{p}.mlp.1")
        w1, b1 = _conv(sd, f"{p}.mlp.3")
        layer["mlp"] = {"dense_0": _dense(w0, b0), "dense_1": _dense(w1, b1)}
        params[f"layers_{i}"] = layer
    params["final_proj"] = _dense(*_conv(sd, "final_proj"))
    params["bin_score"] = jnp.asarray(_get(sd, "bin_score").reshape(()))
    return MatcherParams({"params": params}, config)


def with_prior(params: MatcherParams, attention: str = "probabilistic",
               sigma_init: float | None = None) -> MatcherParams:
    """Switch a (e.g. imported SuperGlue) model to a prior mode for fine-tuning.

    The weights are kept; "probabilistic" adds the trainable log-sigma [L, 2] at `sigma_init`
    (default: the config's ``sigma_init``, the value a fresh model starts from).
    """
    sigma_init = params.config.sigma_init if sigma_init is None else sigma_init
    if params.config.uses_prior:
        raise ValueError(f"params: the model already uses the prior ({params.config.attention!r})")
    config = dataclasses.replace(params.config, attention=attention, sigma_init=sigma_init)
    new = dict(params.variables["params"])
    if attention == "probabilistic":
        new["log_sigma"] = jnp.full((config.layers, 2), np.log(sigma_init), jnp.float32)
    return MatcherParams({**params.variables, "params": new}, config)


def with_assignment_prior(params: MatcherParams, weight_init: float | None = None,
                          dof_init: float | None = None) -> MatcherParams:
    """Add the score-level prior (``MatcherConfig.assignment_prior``) to a prior model, e.g. to
    fine-tune a model trained without it. Every weight is kept; the new log (weight, dof) starts
    at the given values (default: the config's)."""
    cfg = params.config
    if not cfg.uses_prior:
        raise ValueError("params: the model has no prior (attention='none'); add one with with_prior first")
    if cfg.assignment_prior:
        raise ValueError("params: the model already has the assignment prior")
    config = dataclasses.replace(
        cfg, assignment_prior=True,
        assignment_prior_weight_init=cfg.assignment_prior_weight_init if weight_init is None else weight_init,
        assignment_prior_dof_init=cfg.assignment_prior_dof_init if dof_init is None else dof_init)
    new = dict(params.variables["params"])
    new["log_assignment_prior"] = initial_log_assignment_prior(config)
    return MatcherParams({**params.variables, "params": new}, config)


def with_descriptor_skip(params: MatcherParams, skip_init: float | None = None) -> MatcherParams:
    """Add the descriptor-similarity term (``MatcherConfig.descriptor_skip``) to a model, e.g. to
    fine-tune one trained without it. Every weight is kept; the new log scale starts at
    log(skip_init) (default: the config's ``descriptor_skip_init``)."""
    cfg = params.config
    if cfg.descriptor_skip:
        raise ValueError("params: the model already has the descriptor skip")
    config = dataclasses.replace(cfg, descriptor_skip=True,
                                 descriptor_skip_init=cfg.descriptor_skip_init if skip_init is None else skip_init)
    new = dict(params.variables["params"])
    new["log_descriptor_skip"] = jnp.asarray(np.log(config.descriptor_skip_init), jnp.float32)
    return MatcherParams({**params.variables, "params": new}, config)


def with_descriptor_dim(params: MatcherParams, descriptor_dim: int, key=0) -> tuple[MatcherParams, list[str]]:
    """The same model for descriptors of another size (e.g. a SIFT-128 model to start an ORB-256
    fine-tune from).

    Every weight whose name and shape exist in the new architecture is kept; the rest, i.e. the
    descriptor input projection (``input_proj``, present only when descriptor_dim != model_dim),
    is dropped or initialised fresh from `key`. Returns (params, names initialised fresh).
    """
    if not isinstance(descriptor_dim, int) or descriptor_dim < 1:
        raise ValueError(f"descriptor_dim: expected a positive int, got {descriptor_dim!r}")
    config = dataclasses.replace(params.config, descriptor_dim=descriptor_dim)
    fresh = traverse_util.flatten_dict(init(config, key).variables, sep="/")
    old = traverse_util.flatten_dict(params.variables, sep="/")
    out, new_names = {}, []
    for name, leaf in fresh.items():
        if name in old and np.shape(old[name]) == np.shape(leaf):
            out[name] = old[name]
        else:
            out[name] = leaf
            new_names.append(name)
    return MatcherParams(traverse_util.unflatten_dict(out, sep="/"), config), new_names


def main(argv: list[str] | None = None) -> int:
    from jaxglue.checkpoint import save

    ap = argparse.ArgumentParser(description="Convert SuperGlue weights to a jaxglue checkpoint.")
    ap.add_argument("weights", help="SuperGlue state_dict as .npz (or .pth with torch installed)")
    ap.add_argument("out", help="output checkpoint folder")
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--prior", choices=("none", "direct", "probabilistic"), default="none",
                    help="switch the imported model to a prior mode (for fine-tuning)")
    ap.add_argument("--sigma-init", type=float, default=None,
                    help=f"initial prior width, normalised units (default {MatcherConfig.sigma_init})")
    args = ap.parse_args(argv)
    try:
        params = from_superglue(read_state_dict(args.weights), heads=args.heads)
        if args.prior != "none":
            params = with_prior(params, args.prior, args.sigma_init)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    path = save(params, args.out, extra={"source": f"superglue:{Path(args.weights).name}"})
    c = params.config
    print(f"wrote {path}: {c.layers} layers, {c.heads} heads, D={c.model_dim}, attention={c.attention}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
