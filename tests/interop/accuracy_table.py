#!/usr/bin/env python3
"""Accuracy table of piflow on the simulated rig: every texture x trajectory.

Simulates each scenario with `piflow sim`, evaluates it with
`piflow eval --json` and prints a Markdown table (the README's "Accuracy").

    python3 tests/interop/accuracy_table.py [--duration 30] [--rest 2] [--noise nominal] [--out DIR]
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

TEXTURES = ["grass", "gravel", "procedural"]
TRAJECTORIES = ["squares", "circles", "hover-yaw", "flight"]
# The reference bars: (velocity error m/s, yaw error deg, drift %), None = no bar.
BARS = {
    "squares": (0.02, 0.5, 1.0),
    "circles": (0.02, 0.5, 1.0),
    "hover-yaw": (None, None, None),
    "flight": (None, None, 2.0),
}


def mark(value, bar):
    if bar is None:
        return ""
    return " ✓" if value <= bar else " ✗"


def velocity(e, bar):
    """Mean / σ of the velocity error with its mark; none without a valid frame."""
    if e["vel_err_mean_mps"] is None:
        return "– (no valid frame)" + ("" if bar is None else " ✗")
    return (f"{e['vel_err_mean_mps']:.4f} / {e['vel_err_std_mps']:.4f}"
            f"{mark(e['vel_err_mean_mps'], bar)}")


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    default_bin = os.path.join(here, "..", "..", "target", "release", "piflow")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--piflow", default=os.environ.get("PIFLOW", default_bin))
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--rest", type=float, default=2.0,
                    help="still period at the start of each run, s (part of the duration)")
    ap.add_argument("--noise", default="nominal")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", help="keep the datasets here (default: a temporary directory)")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = args.out or tmp
        print(f"{args.duration:.0f} s per run (still for the first {args.rest:g} s), "
              f"noise {args.noise}, seed {args.seed}\n")
        print("| trajectory | texture | path m | vel. err mean / σ m/s | yaw err mean ° | drift % | quality | ms/frame |")
        print("|---|---|---|---|---|---|---|---|")
        for trajectory in TRAJECTORIES:
            for texture in TEXTURES:
                out = os.path.join(root, f"{trajectory}-{texture}")
                subprocess.run(
                    [args.piflow, "sim", "--trajectory", trajectory, "--texture", texture,
                     "--duration", str(args.duration), "--rest", str(args.rest), "--noise", args.noise,
                     "--seed", str(args.seed), "--out", out],
                    check=True, capture_output=True,
                )
                res = subprocess.run([args.piflow, "eval", out, "--json"],
                                     check=True, capture_output=True, text=True)
                e = json.loads(res.stdout)
                vel_bar, yaw_bar, drift_bar = BARS[trajectory]
                print(f"| {trajectory} | {texture} | {e['distance_m']:.1f} "
                      f"| {velocity(e, vel_bar)} "
                      f"| {e['yaw_err_mean_deg']:.2f}{mark(e['yaw_err_mean_deg'], yaw_bar)} "
                      f"| {e['drift_pct']:.2f}{mark(e['drift_pct'], drift_bar)} "
                      f"| {e['quality_mean']:.0f} | {e['ms_per_frame']:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
