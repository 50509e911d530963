"""A tracking run folder: trajectories (TUM), per-frame records, metrics, table and pictures.

Layout of ``OUT/``::

    config.json          sequence, frames, TrackerConfig, matchers, model, CPU
    groundtruth.txt      GT of the tracked frames (TUM format; evo_ape tum groundtruth.txt M/trajectory.txt -a)
    summary.json / .md   per matcher: ATE, RPE per second, losses, mean inliers, ms per frame
    trajectories.png     top view of every estimate against the GT
    inliers.png          PnP inliers over time, per matcher (lost frames marked)
    M/trajectory.txt     the estimate of matcher M (TUM format)
    M/frames.csv         one row per tracked frame (jaxglue.track.odometry.FrameRecord)
    M/worst.png          the matches at M's frame with the fewest inliers

A folder that exists, is not empty and was not written by this tool is never touched.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from jaxglue.track.odometry import FrameRecord, TrackResult
from jaxglue.track.trajectory import TrajectoryErrors, evo_available, evo_errors, trajectory_errors, write_tum

MARKER = ".jaxglue-track"


def prepare_out_dir(out: str | Path) -> Path:
    """Create `out`, or reuse it when it is empty or an earlier tracking run's folder."""
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise ValueError(f"--out {out}: exists and is not a folder; refusing to replace it")
        if any(out.iterdir()) and not (out / MARKER).exists():
            raise ValueError(f"--out {out}: a non-empty folder that is not a jaxglue.track run folder; "
                             f"refusing to write into it (choose a new or empty folder)")
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("written by python -m jaxglue.track\n")
    return out


def errors_of(res: TrackResult, use_evo: bool | None = None) -> TrajectoryErrors:
    """ATE / RPE-per-second of a result: evo's where installed (or use_evo=True), else our own."""
    use_evo = evo_available() if use_evo is None else use_evo
    return (evo_errors if use_evo else trajectory_errors)(res.t, res.poses, res.gt)


def summarize(res: TrackResult, use_evo: bool | None = None) -> dict:
    """One matcher's row: trajectory errors, losses, inliers, time per stage (medians, ms)."""
    e = errors_of(res, use_evo)
    rec = res.records[1:]  # the first frame is the start, not tracked
    dt = float(np.median(np.diff(res.t))) if len(res.t) > 1 else math.nan
    span_s = e.delta_frames * dt   # the RPE's time span (about 1 s)

    def med(field):
        return float(np.median([getattr(r, field) for r in rec])) if rec else math.nan

    ms = [r.ms_total for r in rec]

    return {
        "matcher": res.matcher, "frames": len(res.t), "ate_m": e.ate_m,
        "rpe_m_per_s": e.rpe_m / span_s, "rpe_deg_per_s": e.rpe_deg / span_s,
        "rpe_delta_frames": e.delta_frames, "metrics_tool": e.tool,
        "losses": res.losses, "keyframes": sum(r.new_keyframe for r in rec),
        "mean_inliers": float(np.mean([r.inliers for r in rec])) if rec else math.nan,
        "mean_matches": float(np.mean([r.matches for r in rec])) if rec else math.nan,
        "ms_frame": float(np.median(ms)) if rec else math.nan,
        # what a front end budgets for: the slowest frames (a mid-sequence compile shows here)
        "ms_frame_p95": float(np.percentile(ms, 95)) if rec else math.nan,
        "ms_frame_max": float(np.max(ms)) if rec else math.nan,
        "warmup_s": float(res.warmup_s),
        "ms_features": med("ms_features"), "ms_prior": med("ms_prior"), "ms_match": med("ms_match"),
        "ms_pnp": med("ms_pnp"), "lost_frames": [int(r.frame) for r in rec if r.lost],
    }


def write_records(path: Path, records: list[FrameRecord]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*FrameRecord._fields, "ms_total"])
        for r in records:
            w.writerow([*(f"{v:.3f}" if isinstance(v, float) else v for v in r), f"{r.ms_total:.3f}"])


def markdown_table(rows: list[dict]) -> str:
    head = ("| matcher | ATE (m) | RPE (m/s) | RPE (°/s) | losses | keyframes | mean inliers | ms/frame "
            "(features + prior + match + PnP) | p95 / max ms | warm-up s |")
    lines = [head, "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['matcher']} | {r['ate_m']:.3f} | {r['rpe_m_per_s']:.3f} | {r['rpe_deg_per_s']:.2f} | "
                     f"{r['losses']} | {r['keyframes']} | {r['mean_inliers']:.0f} | {r['ms_frame']:.0f} "
                     f"({r['ms_features']:.0f} + {r['ms_prior']:.0f} + {r['ms_match']:.0f} + {r['ms_pnp']:.0f}) | "
                     f"{r['ms_frame_p95']:.0f} / {r['ms_frame_max']:.0f} | {r['warmup_s']:.1f} |")
    return "\n".join(lines)


def _top_axes(gt: np.ndarray) -> tuple[int, int]:
    """The two world axes with the largest GT extent (the 'top view')."""
    ext = np.ptp(gt[:, :3, 3], axis=0)
    a, b = sorted(np.argsort(ext)[-2:])
    return int(a), int(b)


def plot_trajectories(results: dict[str, TrackResult], path: Path) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxglue.track.trajectory import align_rigid
    any_res = next(iter(results.values()))
    a, b = _top_axes(any_res.gt)
    fig, ax = plt.subplots(figsize=(6, 5))
    ax.plot(any_res.gt[:, a, 3], any_res.gt[:, b, 3], "k-", lw=2, label="GT")
    for name, r in results.items():
        S = align_rigid(r.poses[:, :3, 3], r.gt[:, :3, 3])
        p = r.poses[:, :3, 3] @ S[:3, :3].T + S[:3, 3]
        line, = ax.plot(p[:, a], p[:, b], "-", lw=1, label=f"{name} ({r.losses} lost)")
        lost = [i for i, rec in enumerate(r.records) if rec.lost]
        if lost:
            ax.plot(p[lost, a], p[lost, b], "x", color=line.get_color(), ms=5)
    ax.set_xlabel(f"{'xyz'[a]} (m)")
    ax.set_ylabel(f"{'xyz'[b]} (m)")
    ax.set_aspect("equal", "datalim")
    ax.legend(fontsize=7)
    ax.set_title("estimate (SE(3)-aligned) vs GT; x = lost frame")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_inliers(results: dict[str, TrackResult], path: Path, min_inliers: int) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    for name, r in results.items():
        t = r.t - r.t[0]
        ax.plot(t[1:], [rec.inliers for rec in r.records[1:]], lw=1, label=name)
    ax.axhline(min_inliers, color="r", ls=":", lw=1, label=f"lost below {min_inliers}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("PnP inliers")
    ax.set_yscale("symlog", linthresh=10)
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_run(out: Path, seq, results: dict[str, TrackResult], config: dict, use_evo: bool | None = None,
              draw_worst=None) -> list[dict]:
    """Write every file of the run folder (see the module docstring); returns the summary rows."""
    out = prepare_out_dir(out)
    first = next(iter(results.values()))
    write_tum(out / "groundtruth.txt", first.t, first.gt)
    rows = []
    for name, r in results.items():
        d = out / name
        d.mkdir(exist_ok=True)
        write_tum(d / "trajectory.txt", r.t, r.poses)
        write_records(d / "frames.csv", r.records)
        rows.append(summarize(r, use_evo))
        if draw_worst is not None:
            draw_worst(r, d / "worst.png")
    (out / "config.json").write_text(json.dumps(config, indent=2, default=str) + "\n")
    (out / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    cpu = config.get("cpu", "")
    md = [f"# Tracking {config.get('sequence', '')}: frames {config.get('frames', '')}", "",
          markdown_table(rows), "",
          f"ATE after SE(3) alignment; RPE over {rows[0]['rpe_delta_frames']} tracked frames (1 s), "
          f"via {rows[0]['metrics_tool']}; motion prior: {config.get('tracker', {}).get('motion')}; "
          f"times are medians on {cpu}."]
    (out / "summary.md").write_text("\n".join(md) + "\n")
    plot_trajectories(results, out / "trajectories.png")
    plot_inliers(results, out / "inliers.png", config.get("tracker", {}).get("min_inliers", 15))
    return rows
