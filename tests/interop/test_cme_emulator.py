"""The simulator's CME emulator against an independent referee: OpenCV's
DIS dense optical flow computed on the same rendered frames.

For every macroblock, the emulator's vector (current block -> its match in
the previous frame, even pixels) is compared with the median DIS flow from
the current to the previous frame over that block. Without noise they must
agree; with noise, the emulator injects the VideoCore's failure modes, and
the share of disagreeing blocks must be that level's intended share of wrong
vectors (10-15 % nominal, 25-30 % harsh, plus up to 2 % for DIS itself).
"""

import json
import os
import re
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
PIFLOW = Path(os.environ.get("PIFLOW", ROOT / "target" / "release" / "piflow"))


def read_pgm(path):
    data = path.read_bytes()
    magic, size, maxval, pixels = data.split(b"\n", 3)
    assert magic == b"P5" and maxval == b"255"
    w, h = map(int, size.split())
    return np.frombuffer(pixels, dtype=np.uint8).reshape(h, w)


def simulate(out, trajectory, texture, noise):
    """Runs `piflow sim`; returns meta, the CME entries and the emulator's
    CPU time per frame (ms) from the summary line."""
    done = subprocess.run(
        [str(PIFLOW), "sim", "--trajectory", trajectory, "--texture", texture,
         "--noise", noise, "--duration", "1.5", "--rest", "0", "--width", "320", "--height", "240",
         "--frames", "--out", str(out)],
        check=True, capture_output=True, text=True)
    cme_ms = float(re.search(r"CME ([0-9.]+) ms", done.stdout).group(1))
    meta = json.loads((out / "meta.json").read_text())
    w, h = meta["width"], meta["height"]
    cols, rows = -(-w // 16) + 1, -(-h // 16)
    imv = np.fromfile(out / "vectors.imv", dtype=np.dtype([("x", "i1"), ("y", "i1"), ("sad", "<u2")]))
    assert imv.size == meta["frames"] * cols * rows
    return meta, imv.reshape(meta["frames"], rows, cols), cme_ms


@pytest.mark.parametrize("trajectory,texture,noise,low,high", [
    ("circles", "gravel", "none", 0.97, 1.0),
    ("squares", "grass", "nominal", 0.83, 0.90),
    ("flight", "gravel", "nominal", 0.83, 0.90),
    ("hover-yaw", "procedural", "harsh", 0.68, 0.75),
])
def test_emulator_agrees_with_dis_flow(tmp_path, trajectory, texture, noise, low, high):
    meta, imv, cme_ms = simulate(tmp_path, trajectory, texture, noise)
    assert not imv[0].view(np.uint32).any(), "first frame carries no vectors"
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    rows, cols = imv.shape[1], imv.shape[2]
    agree = total = 0
    dis_s = 0.0
    prev = read_pgm(tmp_path / "frames" / "000000.pgm")
    for i in range(1, meta["frames"]):
        cur = read_pgm(tmp_path / "frames" / f"{i:06d}.pgm")
        # flow(x) such that cur(x) ~ prev(x + flow): the CME convention.
        start = time.process_time()
        flow = dis.calc(cur, prev, None)
        dis_s += time.process_time() - start
        for r in range(1, rows - 1):
            for c in range(1, cols - 2):
                block = flow[r * 16:(r + 1) * 16, c * 16:(c + 1) * 16].reshape(-1, 2)
                ref = np.median(block, axis=0)
                if np.abs(ref).max() > 60:
                    continue
                total += 1
                v = imv[i, r, c]
                agree += abs(v["x"] - ref[0]) <= 1.5 and abs(v["y"] - ref[1]) <= 1.5
        assert not imv[i, :, cols - 1].view(np.uint32).any(), "padding column is zero"
        prev = cur
    dis_ms = 1e3 * dis_s / (meta["frames"] - 1)
    print(f"{trajectory}/{texture}/{noise}: {agree}/{total} blocks agree with DIS; "
          f"CPU per frame: emulator {cme_ms:.2} ms, DIS {dis_ms:.2} ms (ratio {dis_ms / cme_ms:.1f})")
    assert total > 1000
    assert low <= agree / total <= high, f"{agree}/{total} blocks agree with DIS"


def similarity_residual(src, dst):
    """RMS residual (px) of the least-squares similarity src -> dst."""
    a = np.zeros((2 * len(src), 4))
    a[0::2] = np.column_stack([src[:, 0], -src[:, 1], np.ones(len(src)), np.zeros(len(src))])
    a[1::2] = np.column_stack([src[:, 1], src[:, 0], np.zeros(len(src)), np.ones(len(src))])
    b = dst.reshape(-1)
    p, *_ = np.linalg.lstsq(a, b, rcond=None)
    return float(np.sqrt(np.mean((a @ p - b) ** 2)))


def test_rendered_distortion_follows_opencv_model(tmp_path):
    """Between two views of the flat ground, ideal (undistorted) points move
    by a similarity. Undistorting DIS correspondences with OpenCV and the
    dataset's intrinsics must remove the non-similar part that the lens
    distortion adds; the opposite distortion must make it worse."""
    subprocess.run(
        [str(PIFLOW), "sim", "--trajectory", "squares", "--texture", "gravel", "--noise", "none",
         "--duration", "4", "--rest", "0", "--frames", "--out", str(tmp_path)],
        check=True, capture_output=True)
    meta = json.loads((tmp_path / "meta.json").read_text())
    truth = np.genfromtxt(tmp_path / "truth.csv", delimiter=",", names=True)
    # The fastest moment, and a frame gap that makes the shift 30-40 px.
    speed = np.hypot(truth["vx"], truth["vy"])
    i = int(np.argmax(speed[:-8]))
    per_frame = speed[i] / meta["fps"] / truth["altitude"][i] * meta["intrinsics"]["fx"]
    gap = int(np.clip(np.ceil(30 / per_frame), 1, 8))
    cur = read_pgm(tmp_path / "frames" / f"{i + gap:06d}.pgm")
    prev = read_pgm(tmp_path / "frames" / f"{i:06d}.pgm")
    flow = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM).calc(cur, prev, None)
    ys, xs = np.mgrid[48:meta["height"] - 48:12, 48:meta["width"] - 48:12]
    pts = np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64)
    matched = pts + flow[ys.ravel(), xs.ravel()]
    shift = np.median(np.linalg.norm(matched - pts, axis=1))
    assert shift > 25, f"need a large displacement to see the distortion ({shift:.1f} px)"
    intr = meta["intrinsics"]
    k = np.array([[intr["fx"], 0, intr["cx"]], [0, intr["fy"], intr["cy"]], [0, 0, 1]])

    def ideal(p, dist):
        return cv2.undistortPoints(p.reshape(-1, 1, 2), k, np.array(dist), P=k).reshape(-1, 2)

    raw = similarity_residual(pts, matched)
    right = similarity_residual(ideal(pts, meta["distortion"]), ideal(matched, meta["distortion"]))
    wrong_dist = [-c for c in meta["distortion"]]
    wrong = similarity_residual(ideal(pts, wrong_dist), ideal(matched, wrong_dist))
    print(f"similarity residual: raw {raw:.3f} px, undistorted {right:.3f} px, opposite {wrong:.3f} px")
    assert right < 0.5 * raw
    assert wrong > raw
