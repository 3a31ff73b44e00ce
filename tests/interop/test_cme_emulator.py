"""The simulator's CME emulator against an independent referee: OpenCV's
DIS dense optical flow computed on the same rendered frames.

For every macroblock, the emulator's vector (current block -> its match in
the previous frame, even pixels) must agree with the median DIS flow from
the current to the previous frame over that block.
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
         "--noise", noise, "--duration", "1.5", "--width", "320", "--height", "240",
         "--frames", "--out", str(out)],
        check=True, capture_output=True, text=True)
    cme_ms = float(re.search(r"CME ([0-9.]+) ms", done.stdout).group(1))
    meta = json.loads((out / "meta.json").read_text())
    w, h = meta["width"], meta["height"]
    cols, rows = -(-w // 16) + 1, -(-h // 16)
    imv = np.fromfile(out / "vectors.imv", dtype=np.dtype([("x", "i1"), ("y", "i1"), ("sad", "<u2")]))
    assert imv.size == meta["frames"] * cols * rows
    return meta, imv.reshape(meta["frames"], rows, cols), cme_ms


@pytest.mark.parametrize("trajectory,texture,noise", [
    ("squares", "grass", "nominal"),
    ("flight", "gravel", "nominal"),
    ("hover-yaw", "procedural", "harsh"),
])
def test_emulator_agrees_with_dis_flow(tmp_path, trajectory, texture, noise):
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
    assert agree / total >= 0.9, f"{agree}/{total} blocks agree with DIS"
