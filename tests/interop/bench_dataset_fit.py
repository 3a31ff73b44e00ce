#!/usr/bin/env python3
"""piflow's similarity fit against OpenCV, fit for fit, on a dataset's real fields.

Runs `piflow bench --dataset DIR --flow F --write-fits FILE --json` (per-stage
times of the per-frame work on the dataset's own frames; every field as the
pipeline prepares it for its fit: undistorted, derotated, in ideal pixels,
with piflow's fit and inliers), then cv2.estimateAffinePartial2D (RANSAC,
the same threshold and confidence, one thread) on the very same pairs, and
prints, in one run: piflow's stage times, both fits' times and their ratio,
and how far the two fits are apart (translation, angle, scale, the models'
mean distance over the field's points, inlier masks agreeing).

Without --dataset, a 10 s squares flight on grass with luma planes is
simulated into a temporary directory first.

    .venv/bin/python tests/interop/bench_dataset_fit.py [--dataset DIR] [--flow cme,sad,lk]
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

MAGIC = b"PFFITS01"


def read_fits(path):
    """Returns [(has_model, model a b tx ty, piflow fit µs, pairs [n,4], inlier mask [n])]."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:8] != MAGIC:
        raise SystemExit(f"{path}: not a piflow fit file")
    count = int(np.frombuffer(data, "<u4", 1, 8)[0])
    at, fits = 12, []
    for _ in range(count):
        n, has = np.frombuffer(data, "<u4", 2, at)
        at += 8
        head = np.frombuffer(data, "<f4", 5, at)
        at += 20
        pairs = np.frombuffer(data, "<f4", 4 * int(n), at).reshape(int(n), 4)
        at += 16 * int(n)
        mask = np.frombuffer(data, "u1", int(n), at).astype(bool)
        at += int(n)
        fits.append((bool(has), head[:4], float(head[4]), pairs, mask))
    return fits


def matrix(a, b, tx, ty):
    return np.array([[a, -b, tx], [b, a, ty]], dtype=np.float64)


def opencv_fits(fits, passes, threshold, confidence):
    """OpenCV on every field: results, then the mean time per field (µs)."""
    prevs = [np.ascontiguousarray(f[3][:, :2]) for f in fits]
    curs = [np.ascontiguousarray(f[3][:, 2:]) for f in fits]

    def fit(p, c):
        return cv2.estimateAffinePartial2D(
            p, c, method=cv2.RANSAC, ransacReprojThreshold=threshold, confidence=confidence
        )

    results = [fit(p, c) for p, c in zip(prevs, curs)]
    start = time.thread_time()
    for _ in range(passes):
        for p, c in zip(prevs, curs):
            fit(p, c)
    elapsed = time.thread_time() - start
    return results, elapsed * 1e6 / (passes * max(len(fits), 1))


def agreement(fits, results):
    """Per-field differences between piflow's and OpenCV's fits."""
    rows = []
    for (has, model, _, pairs, mask), (m, cv_mask) in zip(fits, results):
        if not has or m is None:
            continue
        ours = matrix(*model)
        g = np.hstack([pairs[:, :2], np.ones((len(pairs), 1))])
        transfer = np.linalg.norm(g @ m.T - g @ ours.T, axis=1).mean()
        angle = np.degrees(np.arctan2(m[1, 0], m[0, 0]) - np.arctan2(ours[1, 0], ours[0, 0]))
        scale = np.hypot(m[0, 0], m[1, 0]) - np.hypot(ours[0, 0], ours[1, 0])
        same = float(np.mean(cv_mask[:, 0].astype(bool) == mask))
        rows.append((np.hypot(*(m[:, 2] - ours[:, 2])), abs(angle), abs(scale), transfer, same))
    return np.array(rows)


def run_one(args, dataset, flow, tmp):
    path = os.path.join(tmp, f"fits-{flow}.bin")
    cmd = [args.piflow, "bench", "--dataset", dataset, "--flow", flow, "--json",
           "--write-fits", path, "--passes", str(args.passes)]
    ours = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    fits = read_fits(path)
    results, cv_us = opencv_fits(fits, args.passes, args.threshold, 0.99)
    pf_us = float(np.mean([f[2] for f in fits])) if fits else float("nan")
    failures = sum(1 for m, _ in results if m is None), sum(1 for f in fits if not f[0])
    diff = agreement(fits, results)
    print(f"\n{ours['width']}x{ours['height']}, --flow {flow}: {ours['frames']} frames, "
          f"{ours['vectors']:.0f} vectors per field (thread CPU time, µs per frame)")
    print("| stage | mean | p95 | max |")
    print("|---|---:|---:|---:|")
    for key, name in [("flow_stage", "flow"), ("selection", "vector selection"), ("fit", "fit"),
                      ("odometry", "odometry (rest of process)"), ("process", "process"),
                      ("total", "total per frame")]:
        s = ours[key]
        print(f"| {name} | {s['mean_us']:.1f} | {s['p95_us']:.1f} | {s['max_us']:.1f} |")
    print(f"fit for fit on {len(fits)} fields: piflow Ransac::fit {pf_us:.1f} µs, "
          f"cv2.estimateAffinePartial2D {cv_us:.1f} µs: ratio OpenCV / piflow {cv_us / pf_us:.2f}x; "
          f"no model: piflow {failures[1]}, OpenCV {failures[0]}")
    if len(diff):
        med = np.median(diff, axis=0)
        p95 = np.percentile(diff, 95, axis=0)
        print(f"  apart (median / 95th pct): translation {med[0]:.4f} / {p95[0]:.4f} px, "
              f"angle {med[1]:.5f} / {p95[1]:.5f}°, scale {med[2]:.6f} / {p95[2]:.6f}, "
              f"models' distance {med[3]:.4f} / {p95[3]:.4f} px; inlier masks agree on "
              f"{100 * np.mean(diff[:, 4]):.2f} % of pairs")


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    default_bin = os.path.join(here, "..", "..", "target", "release", "piflow")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--piflow", default=os.environ.get("PIFLOW", default_bin))
    ap.add_argument("--dataset", help="dataset directory (default: a simulated one)")
    ap.add_argument("--flow", default="cme,sad,lk", help="estimators, comma-separated")
    ap.add_argument("--passes", type=int, default=10, help="timing repetitions of each fit")
    ap.add_argument("--threshold", type=float, default=2.0,
                    help="RANSAC threshold (px), piflow's default")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"OpenCV {cv2.__version__} (1 thread), load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as tmp:
        dataset = args.dataset
        if dataset is None:
            dataset = os.path.join(tmp, "dataset")
            subprocess.run([args.piflow, "sim", "--trajectory", "squares", "--texture", "grass",
                            "--duration", "10", "--luma", "--out", dataset],
                           check=True, capture_output=True)
        for flow in args.flow.split(","):
            run_one(args, dataset, flow, tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
