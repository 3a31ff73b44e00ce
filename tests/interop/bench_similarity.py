#!/usr/bin/env python3
"""Speed and accuracy of piflow's similarity fit against OpenCV, same run.

Runs `piflow bench --write-fields FILE --json` (which times piflow's RANSAC
fit and whole pipeline on synthetic 30x30 fields with outliers), then times
cv2.estimateAffinePartial2D (RANSAC, same threshold and confidence) on the
very same fields, and prints both errors against the known true transforms
and the speed ratio.

    .venv/bin/python tests/interop/bench_similarity.py [--piflow target/release/piflow]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import cv2
import numpy as np

MAGIC = b"PFBENCH1"
GRID = 30


def read_fields(path):
    """Returns (truths [n,4] = a, b, tx, ty; points [n, m, 4] = prev xy, cur xy)."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:8] != MAGIC:
        raise SystemExit(f"{path}: not a piflow bench field file")
    n, m = np.frombuffer(data, "<u4", 2, 8)
    body = np.frombuffer(data, "<f4", offset=16).reshape(n, 4 + 4 * m)
    return body[:, :4], body[:, 4:].reshape(n, m, 4)


def grid():
    k = np.arange(GRID * GRID)
    return np.stack([(k % GRID) * 16.0 - 232.0, (k // GRID) * 16.0 - 232.0], axis=1)


def transfer_error(matrix, truth):
    """Mean distance between the estimate and the truth over the grid (px)."""
    a, b, tx, ty = truth
    t = np.array([[a, -b, tx], [b, a, ty]])
    g = np.hstack([grid(), np.ones((GRID * GRID, 1))])
    return float(np.mean(np.linalg.norm(g @ matrix.T - g @ t.T, axis=1)))


def measure_opencv(truths, points, passes, threshold, confidence):
    prevs = [np.ascontiguousarray(p[:, :2], dtype=np.float32) for p in points]
    curs = [np.ascontiguousarray(p[:, 2:], dtype=np.float32) for p in points]
    estimates = []
    for prev, cur in zip(prevs, curs):  # warm-up and results
        m, _ = cv2.estimateAffinePartial2D(
            prev, cur, method=cv2.RANSAC, ransacReprojThreshold=threshold, confidence=confidence
        )
        estimates.append(m)
    start = time.perf_counter()
    for _ in range(passes):
        for prev, cur in zip(prevs, curs):
            cv2.estimateAffinePartial2D(
                prev, cur, method=cv2.RANSAC, ransacReprojThreshold=threshold, confidence=confidence
            )
    elapsed = time.perf_counter() - start
    transfer, angle, failures = [], [], 0
    for m, truth in zip(estimates, truths):
        if m is None:
            failures += 1
            continue
        transfer.append(transfer_error(m, truth))
        angle.append(abs(np.degrees(np.arctan2(m[1, 0], m[0, 0]) - np.arctan2(truth[1], truth[0]))))
    return {
        "us_per_frame": elapsed * 1e6 / (passes * len(prevs)),
        "transfer_err_px": float(np.mean(transfer)),
        "angle_err_deg": float(np.mean(angle)),
        "failures": failures,
    }


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    default_bin = os.path.join(here, "..", "..", "target", "release", "piflow")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--piflow", default=os.environ.get("PIFLOW", default_bin))
    ap.add_argument("--fields", type=int, default=50)
    ap.add_argument("--passes", type=int, default=200)
    ap.add_argument("--outliers", type=float, default=0.2)
    ap.add_argument("--threshold", type=float, default=2.0, help="RANSAC threshold (px), as piflow's default")
    args = ap.parse_args()

    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "fields.bin")
        out = subprocess.run(
            [args.piflow, "bench", "--json", "--fields", str(args.fields), "--passes", str(args.passes),
             "--outliers", str(args.outliers), "--write-fields", path],
            check=True, capture_output=True, text=True,
        )
        ours = json.loads(out.stdout)
        truths, points = read_fields(path)
    theirs = measure_opencv(truths, points, args.passes, args.threshold, 0.99)
    fit = ours["fit"]
    print(f"{len(truths)} fields of {points.shape[1]} vectors, {args.outliers * 100:.0f} % outliers, "
          f"OpenCV {cv2.__version__} (1 thread)")
    print(f"{'method':32} {'us/frame':>10} {'transfer px':>12} {'angle deg':>10} {'failures':>9}")
    print(f"{'piflow Ransac::fit':32} {fit['us_per_frame']:10.2f} {fit['transfer_err_px']:12.4f} "
          f"{fit['angle_err_deg']:10.4f} {fit['failures']:9d}")
    print(f"{'piflow Pipeline::process':32} {ours['pipeline_us_per_frame']:10.2f}")
    print(f"{'cv2.estimateAffinePartial2D':32} {theirs['us_per_frame']:10.2f} {theirs['transfer_err_px']:12.4f} "
          f"{theirs['angle_err_deg']:10.4f} {theirs['failures']:9d}")
    print(f"speed ratio (OpenCV / piflow fit):      {theirs['us_per_frame'] / fit['us_per_frame']:.1f}x")
    print(f"speed ratio (OpenCV / piflow pipeline): {theirs['us_per_frame'] / ours['pipeline_us_per_frame']:.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
