"""How large is the prior error a real IMU gives? Measured on EuRoC V1_01 (real ADIS16448 IMU).

    python benchmarks/imu_prior_error.py [--data ../shared/data/euroc_v101_micro]
                                         [--dt 0.033 0.1 0.2 0.333 0.5 0.7]
                                         [--velocity-error 0.02 0.05] [--out FILE.json]

jaxglue's prior models are trained with GT + U(0, 2) deg / U(0, 4) cm prior errors
(``train.py --prior-noise-deg 2 --prior-noise-cm 4``). This script shows where real IMU priors
fall in that box. It uses the 40 s V1_01 segment that has real 200 Hz IMU data and the Vicon
state estimate (pose, velocity, biases; ``extra_v101_segment_gt_imu_no_images/``). For many
frame pairs (t_A, t_A + dt) it predicts T_AB of cam0 with ``jaxglue.imu`` (SLS preintegration,
``imu.relative_pose``) from the IMU samples and the state at t_A, then compares it with the GT
T_AB. Each state at t_A is one of these cases:

- ``GT bias, GT velocity``: a converged VIO state (upper bound on quality);
- ``zero bias, GT velocity``: an uncalibrated IMU (gyro and accelerometer biases not removed);
- ``GT bias, velocity error V``: the velocity off by V m/s in a random direction (VIO velocity
  errors are typically cm/s).

Printed per case and dt: median / p90 / max rotation error (deg) and translation error (cm),
and the share of pairs inside the training box (<= 2 deg and <= 4 cm). Nothing is timed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from jaxglue import geometry as g
from jaxglue import imu
from jaxglue.data.euroc import read_yaml_numbers

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc_v101_micro"
G_W = np.array([0.0, 0.0, -9.81])
TRAIN_BOX = (2.0, 4.0)  # deg, cm: train.py's default prior-noise range


def load_segment(root: Path):
    seg = root / "extra_v101_segment_gt_imu_no_images"
    cam_yaml = root / "mav0" / "cam0" / "sensor.yaml"
    for p in (seg / "gt0_data.csv", seg / "imu0_data.csv", cam_yaml):
        if not p.is_file():
            raise SystemExit(f"--data: {p} not found (expected the euroc_v101_micro sample folder)")
    gt = np.loadtxt(seg / "gt0_data.csv", delimiter=",", comments="#")
    im = np.loadtxt(seg / "imu0_data.csv", delimiter=",", comments="#")
    T_c2i = read_yaml_numbers(cam_yaml)["T_BS"].reshape(4, 4)
    return gt, im, T_c2i


def gt_state(gt: np.ndarray, k: int):
    """(R_WB [3, 3], p_W [3], v_W [3], b_gyro [3], b_accel [3]) of GT row k (pair times are
    chosen on the 40 Hz GT rows)."""
    return (np.asarray(g.quat_to_rotmat(gt[k, 4:8], "wxyz"), np.float64), gt[k, 1:4], gt[k, 8:11],
            gt[k, 11:14], gt[k, 14:17])


def pose_errors(gt, im, T_c2i, dt: float, case: str, v_err: float, rng: np.random.Generator):
    """Rotation (deg) and translation (cm) errors of the IMU-predicted T_AB over all windows."""
    tg, ti = gt[:, 0] * 1e-9, im[:, 0] * 1e-9
    t0 = ti[0]
    e_R, e_t = [], []
    stride = max(1, int(round(0.25 / np.median(np.diff(tg)))))  # a window every 0.25 s
    for i in range(0, len(tg), stride):
        j = int(np.argmin(np.abs(tg - (tg[i] + dt))))
        if j <= i or abs(tg[j] - tg[i] - dt) > 0.02 or tg[i] < ti[0] or tg[j] > ti[-1]:
            continue
        R_i, p_i, v_i, bg, ba = gt_state(gt, i)
        R_j, p_j = gt_state(gt, j)[:2]
        if case == "zero bias":
            bg, ba = np.zeros(3), np.zeros(3)
        if case == "velocity error":
            d = rng.normal(size=3)
            v_i = v_i + v_err * d / np.linalg.norm(d)
        win = imu.imu_window(ti - t0, im[:, 1:4], im[:, 4:7], tg[i] - t0, tg[j] - t0)
        pre = imu.preintegrate(win.t, win.gyro, win.accel, win.mask, gyro_bias=bg, accel_bias=ba)
        T_AB = imu.relative_pose(pre, R_i.T @ v_i, R_i.T @ G_W, T_c2i)
        pose_A = np.asarray(g.se3(R_i, p_i)) @ T_c2i
        pose_B = np.asarray(g.se3(R_j, p_j)) @ T_c2i
        r, t = g.pose_error(np.asarray(T_AB, np.float64), g.relative_pose_from_world(pose_A, pose_B))
        e_R.append(float(r))
        e_t.append(float(t) * 100.0)
    return np.array(e_R), np.array(e_t)


def summarise(e_R: np.ndarray, e_t: np.ndarray) -> dict:
    inside = (e_R <= TRAIN_BOX[0]) & (e_t <= TRAIN_BOX[1])
    return {"pairs": int(len(e_R)),
            "rot_deg": {"median": float(np.median(e_R)), "p90": float(np.percentile(e_R, 90)),
                        "max": float(e_R.max())},
            "trans_cm": {"median": float(np.median(e_t)), "p90": float(np.percentile(e_t, 90)),
                         "max": float(e_t.max())},
            "inside_training_box": float(inside.mean())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the euroc_v101_micro folder")
    ap.add_argument("--dt", type=float, nargs="+", default=[0.033, 0.1, 0.2, 0.333, 0.5, 0.7],
                    help="pair time spans, s (TUM frame gaps 1/3/10 at 30 Hz = 0.033/0.1/0.333; "
                         "HoloLens gaps 1-7 at 10 Hz = 0.1-0.7)")
    ap.add_argument("--velocity-error", type=float, nargs="+", default=[0.02, 0.05],
                    help="velocity errors (m/s) of the VIO state at t_A")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = ap.parse_args(argv)
    for name in ("dt", "velocity_error"):
        if any(not np.isfinite(v) or v < 0 or (name == "dt" and v == 0) for v in getattr(args, name)):
            ap.error(f"--{name.replace('_', '-')}: expected positive numbers, got {getattr(args, name)}")
    gt, im, T_c2i = load_segment(args.data)
    rng = np.random.default_rng(args.seed)
    cases = [("GT bias, GT velocity", "ideal", 0.0), ("zero bias, GT velocity", "zero bias", 0.0)]
    cases += [(f"GT bias, velocity error {v:g} m/s", "velocity error", v) for v in args.velocity_error]
    print(f"EuRoC V1_01 segment: {len(gt)} GT states, {len(im)} IMU samples "
          f"({(im[-1, 0] - im[0, 0]) * 1e-9:.1f} s); GT gyro bias {np.round(gt[0, 11:14], 4)} rad/s")
    print(f"{'case':38s} {'dt s':>6s} {'pairs':>5s}  rot deg med/p90/max   trans cm med/p90/max   "
          f"in {TRAIN_BOX[0]:g} deg/{TRAIN_BOX[1]:g} cm")
    results = []
    for label, case, v in cases:
        for dt in args.dt:
            e_R, e_t = pose_errors(gt, im, T_c2i, dt, case, v, rng)
            if len(e_R) == 0:
                raise SystemExit(f"--dt {dt}: no window of the segment spans it")
            s = summarise(e_R, e_t)
            results.append({"case": label, "dt_s": dt, **s})
            r, t = s["rot_deg"], s["trans_cm"]
            print(f"{label:38s} {dt:6.3f} {s['pairs']:5d}  {r['median']:5.2f} / {r['p90']:5.2f} / {r['max']:5.2f}"
                  f"   {t['median']:5.2f} / {t['p90']:5.2f} / {t['max']:5.2f}   {100 * s['inside_training_box']:5.1f} %")
    if args.out:
        args.out.write_text(json.dumps({"data": str(args.data), "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
