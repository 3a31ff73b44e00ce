#!/usr/bin/env python3
"""Speed and accuracy of piflow's CPU flow estimators against OpenCV, same run.

Runs `piflow bench --flows --write-pairs DIR --json` (rendered frame pairs
with a known motion; piflow's block matching, Lucas-Kanade and PX4Flow's
algorithm timed on them), then on the very same pairs, one thread:

- cv2.calcOpticalFlowPyrLK at piflow's LK points, same window, levels,
  iterations and epsilon, with the same forward-backward check (a second
  call backwards from the point found, starting at the point it came from
  as piflow does, OPTFLOW_USE_INITIAL_FLOW; points kept within the same
  distance), and without it
  (one call, against piflow's LK without the check). OpenCV 5.1's Python
  binding takes images, not prebuilt pyramids, so each call builds both
  pyramids (piflow builds one per frame: that is part of what is compared);
- cv2.DISOpticalFlow (PRESET_ULTRAFAST), read at the same points.

Errors are against the true motion: mean end-point error of the vectors
kept, and the error of the frame's translation (the median vector's).
Prints one table per frame size with the ratios.

    .venv/bin/python tests/interop/bench_flow.py [--piflow target/release/piflow]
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


def prev_of(points, angle, shift, width, height):
    """Where the current frame's points were in the previous frame."""
    c = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    s, co = np.sin(angle), np.cos(angle)
    d = points - c
    return np.stack([co * d[:, 0] - s * d[:, 1], s * d[:, 0] + co * d[:, 1]], axis=1) + c + shift


def errors(cur, prev, ok, motion, width, height):
    """(vectors kept, mean end-point error, translation error) of one frame."""
    cur, prev = cur[ok], prev[ok]
    if len(cur) == 0:
        return 0, float("nan"), float("nan")
    truth = prev_of(cur, motion["angle"], np.array(motion["shift"]), width, height)
    epe = float(np.mean(np.linalg.norm(prev - truth, axis=1)))
    median = np.median(prev - cur, axis=0)
    return len(cur), epe, float(np.linalg.norm(median - np.array(motion["shift"])))


def load(directory, index, width, height):
    def plane(name):
        path = os.path.join(directory, f"{index:03d}_{name}.raw")
        return np.fromfile(path, dtype=np.uint8).reshape(height, width)

    return plane("prev"), plane("cur")


def opencv_lk(pairs, lk, width, height, passes):
    """Times and scores calcOpticalFlowPyrLK with the forward-backward check."""
    win = (lk["window"], lk["window"])
    levels = lk["levels"] - 1
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, lk["iterations"], lk["epsilon"])
    points = np.array(lk["points"], dtype=np.float32).reshape(-1, 1, 2)
    fb_max = lk["fb_max"]

    def track(prev, cur, fb):
        q, st, _ = cv2.calcOpticalFlowPyrLK(
            cur, prev, points, None, winSize=win, maxLevel=levels, criteria=criteria
        )
        ok = st[:, 0] == 1
        if fb:
            # Back from the point found, starting at the point it came from,
            # as piflow does.
            back, st2, _ = cv2.calcOpticalFlowPyrLK(
                prev, cur, q, points.copy(), winSize=win, maxLevel=levels, criteria=criteria,
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
            )
            ok &= (st2[:, 0] == 1) & (np.linalg.norm((back - points)[:, 0, :], axis=1) <= fb_max)
        return q[:, 0, :], ok

    results = []
    for fb in (True, False):
        best, scores = float("inf"), []
        for p in range(passes):
            elapsed = 0.0
            for (prev, cur), motion in pairs:
                start = time.thread_time()
                q, ok = track(prev, cur, fb)
                elapsed += time.thread_time() - start
                if p == 0:
                    scores.append(errors(points[:, 0, :], q, ok, motion, width, height))
            best = min(best, elapsed)
        results.append((best / len(pairs) * 1e6, scores))
    return results


def opencv_dis(pairs, lk, width, height, passes):
    """Times DIS (ultrafast) on the whole frame; scores it at the LK points."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
    points = np.array(lk["points"], dtype=np.float32)
    ix = np.round(points).astype(int)
    best, scores = float("inf"), []
    for p in range(passes):
        elapsed = 0.0
        for (prev, cur), motion in pairs:
            start = time.thread_time()
            flow = dis.calc(cur, prev, None)  # current → previous, as piflow
            elapsed += time.thread_time() - start
            if p == 0:
                d = flow[ix[:, 1], ix[:, 0]]
                ok = np.ones(len(points), dtype=bool)
                scores.append(errors(points, points + d, ok, motion, width, height))
        best = min(best, elapsed)
    return best / len(pairs) * 1e6, scores


def summary(us, scores):
    s = np.array(scores, dtype=float)
    return {"us_per_frame": us, "vectors": float(np.mean(s[:, 0])),
            "epe_px": float(np.nanmean(s[:, 1])), "translation_err_px": float(np.nanmean(s[:, 2]))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--piflow", default="target/release/piflow")
    ap.add_argument("--pairs", type=int, default=20)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--max-shift", type=float, default=3.5)
    ap.add_argument("--texture", default="grass")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [args.piflow, "bench", "--flows", "--json", "--write-pairs", tmp,
               "--pairs", str(args.pairs), "--passes", str(args.passes),
               "--max-shift", str(args.max_shift), "--texture", args.texture]
        ours = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
        for report in ours:
            w, h = report["width"], report["height"]
            directory = os.path.join(tmp, f"{w}x{h}")
            with open(os.path.join(directory, "pairs.json")) as f:
                meta = json.load(f)
            pairs = [(load(directory, i, w, h), m) for i, m in enumerate(meta["pairs"])]
            lk = meta["lk"]
            rows = list(report["results"])
            with_fb, without_fb = opencv_lk(pairs, lk, w, h, args.passes)
            rows.append({"name": "OpenCV calcOpticalFlowPyrLK, same points, fb check",
                         **summary(*with_fb)})
            rows.append({"name": "OpenCV calcOpticalFlowPyrLK, same points, no fb check",
                         **summary(*without_fb)})
            rows.append({"name": "OpenCV DISOpticalFlow ultrafast (at the LK points)",
                         **summary(*opencv_dis(pairs, lk, w, h, args.passes))})
            print_table(w, h, rows)
    return 0


def print_table(w, h, rows):
    print(f"\n{w}x{h}, one thread, CPU time per frame")
    print(f"| estimator | µs/frame | vectors | EPE px | translation err px |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['name']} | {r['us_per_frame']:.0f} | {r['vectors']:.0f} | "
              f"{r['epe_px']:.4f} | {r['translation_err_px']:.4f} |")
    def find(prefix):
        return next(r for r in rows if r["name"].startswith(prefix))

    lk, lk_nofb, sad = find("lk:"), find("lk (no fb"), find("sad:")
    cv_lk = find("OpenCV calcOpticalFlowPyrLK, same points, fb")
    cv_nofb = find("OpenCV calcOpticalFlowPyrLK, same points, no fb")
    dis = find("OpenCV DIS")
    print(f"OpenCV LK / piflow LK (fb check): {cv_lk['us_per_frame'] / lk['us_per_frame']:.2f}x")
    print(f"OpenCV LK / piflow LK (no fb check): "
          f"{cv_nofb['us_per_frame'] / lk_nofb['us_per_frame']:.2f}x")
    print(f"OpenCV DIS / piflow LK: {dis['us_per_frame'] / lk['us_per_frame']:.2f}x")
    for p in (r for r in rows if r["name"].startswith("px4flow")):
        print(f"{p['name']} / piflow sad: {p['us_per_frame'] / sad['us_per_frame']:.2f}x")

if __name__ == "__main__":
    sys.exit(main())
