"""Pictures and plots of evaluation results (matplotlib with the Agg backend, OpenCV drawing).

* :func:`draw_matches` - the two images side by side, correct matches green, wrong red,
  matches of keypoints the GT ignores (no depth, 3-5 px band) grey.
* :func:`draw_attention` - the paper's attention figure: for a few keypoints of A, the
  cross-attention over B's keypoints in layers 1 and 2, with the prior's predicted position
  and its width (d2 = sigma ellipse) overlaid.
* :func:`plot_f1_curve`, :func:`plot_prior_noise`, :func:`plot_per_gap` - result plots.
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import cv2
import numpy as np

from jaxglue.groundtruth import IGNORE


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _bgr(img: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img


def side_by_side(img0: np.ndarray, img1: np.ndarray, gap: int = 8) -> tuple[np.ndarray, int]:
    """One canvas with both images (top-aligned); returns (canvas, x offset of image 1)."""
    a, b = _bgr(img0), _bgr(img1)
    H = max(a.shape[0], b.shape[0])
    canvas = np.full((H, a.shape[1] + gap + b.shape[1], 3), 255, np.uint8)
    canvas[:a.shape[0], :a.shape[1]] = a
    canvas[:b.shape[0], a.shape[1] + gap:] = b
    return canvas, a.shape[1] + gap


def draw_matches(img0, img1, kpts0, kpts1, matches0, gt_matches0, path: Path, title: str = "") -> Path:
    """Write the match picture of one pair to `path` (format from its suffix)."""
    canvas, dx = side_by_side(img0, img1)
    m0, gt = np.asarray(matches0), np.asarray(gt_matches0)
    n_ok = n_bad = 0
    for i in np.nonzero(m0 >= 0)[0]:
        j = int(m0[i])
        if gt[i] == IGNORE:
            color = (160, 160, 160)
        elif gt[i] == j:
            color, n_ok = (0, 200, 0), n_ok + 1
        else:
            color, n_bad = (0, 0, 255), n_bad + 1
        p = tuple(int(round(v)) for v in kpts0[i])
        q = (int(round(kpts1[j][0])) + dx, int(round(kpts1[j][1])))
        cv2.line(canvas, p, q, color, 1, cv2.LINE_AA)
        cv2.circle(canvas, p, 2, color, -1, cv2.LINE_AA)
        cv2.circle(canvas, q, 2, color, -1, cv2.LINE_AA)
    label = f"{title}  correct {n_ok}  wrong {n_bad}"
    cv2.putText(canvas, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(canvas, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), canvas):
        raise OSError(f"could not write {path}")
    return path


def cross_attention(params, pair, prior) -> list[np.ndarray]:
    """Cross-attention of A's keypoints over B's, per layer: L arrays [N_A, N_B] (head mean)."""
    import jax

    from jaxglue.api import pad_pair
    from jaxglue.model import forward

    batch, (nA, nB) = pad_pair(params, (pair.feats0.kpts, pair.feats1.kpts), (pair.feats0.desc, pair.feats1.desc),
                               prior, image_size=(pair.size0, pair.size1),
                               scores=(pair.feats0.scores, pair.feats1.scores))
    _, inter = jax.jit(partial(forward, capture_attention=True))(params, batch)
    out = []
    for layer in range(params.config.layers):
        a = np.asarray(inter[f"layers_{2 * layer + 1}"]["attention0"][0])  # [1, H, N, M]
        out.append(a[0].mean(0)[:nA, :nB])
    return out


def draw_attention(params, pair, prior, img0, img1, path: Path, queries: int = 3) -> Path | None:
    """The attention figure for a prior model (see the module docstring); None if no keypoint
    of A has both a GT match and a prior prediction."""
    from jaxglue.model import sigmas

    gt = np.asarray(pair.gt_matches0)
    pred0 = np.asarray(prior.pred_AB)
    cand = np.nonzero((gt >= 0) & np.asarray(prior.valid_A, bool))[0]
    if len(cand) == 0:
        return None
    qs = cand[np.linspace(0, len(cand) - 1, min(queries, len(cand))).round().astype(int)]
    att = cross_attention(params, pair, prior)[:2]
    sig = sigmas(params)
    sig = None if sig is None else np.asarray(sig)[:, 1]
    plt = _plt()
    H1, W1 = pair.size1
    fig, axes = plt.subplots(len(qs), 1 + len(att), figsize=(4.2 * (1 + len(att)), 3.3 * len(qs)), squeeze=False)
    k0, k1 = pair.feats0.kpts, pair.feats1.kpts
    for r, i in enumerate(qs):
        ax = axes[r, 0]
        ax.imshow(cv2.cvtColor(_bgr(img0), cv2.COLOR_BGR2RGB))
        ax.scatter([k0[i, 0]], [k0[i, 1]], s=60, c="yellow", edgecolors="k")
        ax.set_title(f"A: keypoint {i}", fontsize=9)
        for l, a in enumerate(att):
            ax = axes[r, 1 + l]
            ax.imshow(cv2.cvtColor(_bgr(img1), cv2.COLOR_BGR2RGB), alpha=0.6)
            w = a[i] / max(a[i].max(), 1e-12)
            top = np.argsort(-w)[:60]
            ax.scatter(k1[top, 0], k1[top, 1], s=8 + 80 * w[top], c=w[top], cmap="magma", vmin=0, vmax=1)
            ax.scatter([pred0[i, 0]], [pred0[i, 1]], marker="+", s=120, c="cyan", label="prior prediction")
            j = int(gt[i])
            ax.scatter([k1[j, 0]], [k1[j, 1]], s=90, facecolors="none", edgecolors="lime", label="GT match")
            if sig is not None:
                from matplotlib.patches import Ellipse

                r_n = float(np.sqrt(sig[l]))  # d2 = sigma: the prior weight is exp(-1) there
                ax.add_patch(Ellipse((pred0[i, 0], pred0[i, 1]), 2 * r_n * W1, 2 * r_n * H1, fill=False,
                                     color="cyan", lw=1))
            ax.set_xlim(0, W1)
            ax.set_ylim(H1, 0)
            ax.set_title(f"B: layer {l + 1} cross-attention (max {a[i].max():.2f})", fontsize=9)
            if r == 0 and l == 0:
                ax.legend(fontsize=7, loc="lower right")
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    _plt().close(fig)
    return Path(path)


def plot_f1_curve(res: dict, path: Path) -> Path:
    """F1 over the confidence threshold for the models (a dot at the threshold each was counted
    at, ``res["methods"][name]["threshold"]``); baselines as horizontal lines. With pose pairs,
    a second panel: rotation AUC at the first AUC threshold over the confidence threshold."""
    plt = _plt()
    pose = res.get("pose_curve") or {}
    fig, axes = plt.subplots(1, 2 if pose else 1, figsize=(11 if pose else 6, 4), squeeze=False)
    ax = axes[0, 0]
    ts = res["thresholds"]
    for name, c in res["f1_curve"].items():
        line, = ax.plot(ts, c["f1"], "o-", ms=3, label=name)
        t = res["methods"].get(name, {}).get("threshold")
        if t is not None:
            ax.plot([t], [res["methods"][name]["f1"]], "o", ms=8, mfc="none", color=line.get_color())
    for name, r in res["methods"].items():
        if name not in res["f1_curve"]:
            ax.axhline(r["f1"], ls="--", lw=1, label=f"{name} (no confidence)", color=f"C{len(ax.lines) % 10}")
    ax.set(xlabel="match confidence threshold", ylabel="F1", ylim=(0, 1), title="F1 over threshold")
    ax.legend(fontsize=7)
    if pose:
        ax = axes[0, 1]
        for k, (name, c) in enumerate(pose.items()):
            ax.plot(res["pose_thresholds"], [100 * a[0] for a in c["rotation_auc"]], "o-", ms=3, label=name, color=f"C{k}")
        for name, r in res["methods"].items():
            if name not in pose and "rotation_auc" in r:
                ax.axhline(100 * r["rotation_auc"][0], ls="--", lw=1, label=name, color=f"C{len(ax.lines) % 10}")
        ax.set(xlabel="match confidence threshold", ylabel=f"rotation AUC@{res.get('auc_thresholds', [5])[0]:g}° (%)", title="pose over threshold")
        ax.legend(fontsize=7)
    return _save(fig, path)


def plot_prior_noise(res: dict, path: Path) -> Path:
    """F1 per prior-quality level for every prior-using method."""
    plt = _plt()
    levels = res["levels"]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    names = list(next(iter(res["prior_noise"].values())).keys())
    for name in names:
        ax.plot(range(len(levels)), [res["prior_noise"][lv][name]["f1"] for lv in levels], "o-", label=name)
    for name, r in res["methods"].items():
        if name not in names:
            ax.axhline(r["f1"], ls="--", lw=1, color="grey")
            ax.text(len(levels) - 1, r["f1"], name, fontsize=7, ha="right", va="bottom")
    ax.set_xticks(range(len(levels)), levels, rotation=20, fontsize=8)
    ax.set(xlabel="prior error (rotation / translation)", ylabel="F1", ylim=(0, 1), title="robustness to the prior")
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_per_gap(res: dict, support_px: float, path: Path) -> Path:
    """F1 per frame gap for every method, and the GT-error proxy on a second axis."""
    plt = _plt()
    gaps = list(res["per_gap"])
    x = [int(g) for g in gaps]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name in res["methods"]:
        ax.plot(x, [res["per_gap"][g]["f1"][name] for g in gaps], "o-", ms=3, label=name)
    ax.set(xlabel="frame gap", ylabel="F1", ylim=(0, 1))
    ax2 = ax.twinx()
    proxy = [res["per_gap"][g]["gt_proxy_px"] for g in gaps]
    ax2.plot(x, [np.nan if p is None else p for p in proxy], "k:", label="GT proxy (px)")
    ax2.axhline(support_px, color="k", lw=0.6)
    ax2.set_ylabel("GT error proxy (px)")
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title("per frame gap")
    return _save(fig, path)


def plot_curves(rows: list[dict], out: Path, threshold: float) -> Path | None:
    """The training curves (train/val loss, validation F1, sigma) of a run's log rows
    (``training.read_log``) as a picture at `out`; None without rows. `threshold`: the match
    confidence the validation P/R/F1 were counted at (the model's ``match_threshold``)."""
    if not rows:
        return None
    plt = _plt()

    steps = [r["step"] for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].plot(steps, [r["train_loss"] if r["train_loss"] is not None else np.nan for r in rows], "o-", label="train")
    ax[0].plot(steps, [r["val_loss"] for r in rows], "o-", label="val")
    ax[0].set(xlabel="step", ylabel="loss", title="loss")
    ax[0].legend()
    ax[1].plot(steps, [r["val_f1"] for r in rows], "o-", label="F1")
    ax[1].plot(steps, [r["val_precision"] for r in rows], ".--", label="P")
    ax[1].plot(steps, [r["val_recall"] for r in rows], ".--", label="R")
    ax[1].set(xlabel="step", title=f"validation matching (conf. {threshold:g})", ylim=(0, 1))
    ax[1].legend()
    if rows[0].get("sigma") is not None:
        s = np.array([r["sigma"] for r in rows])  # [epochs, L, 2]
        for l in range(s.shape[1]):
            ax[2].plot(steps, s[:, l, 0], label=f"layer {l + 1} self")
            ax[2].plot(steps, s[:, l, 1], "--", label=f"layer {l + 1} cross")
        ax[2].set(xlabel="step", title="sigma (normalised units)", yscale="log")
        ax[2].legend(fontsize=7)
    else:
        ax[2].axis("off")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
