"""Speed of the H.264 vector parser against libavcodec decoding with
export_mvs, on the same 480x480 streams, one thread, same run.

    cargo build --release && .venv/bin/python tests/interop/bench_h264.py

Encodes each scene with libx264 (Baseline, one reference frame, as the
Raspberry Pi's encoder; --qp sets the quantiser), then per stream:
libavcodec (PyAV, flags2=+export_mvs, thread_count 1) decodes the packets
already in memory and hands out each picture's vectors; `piflow h264
--json` parses the same stream into motion fields (after one untimed
pass). The two alternate, --rounds times (one libavcodec pass, then three
piflow passes), so that both see the same load on a shared machine; each
side's best per-picture time is printed, and their ratio.
"""

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

import av

from conftest import PIFLOW
from h264_streams import encode, frames

SCENES = {
    "translate": {"motion": "translate"},
    "rotate": {"motion": "rotate"},
    "fast": {"motion": "translate", "speed": (13.5, 9.25)},
    "mixed": {"motion": "mixed"},
    "flat": {"motion": "translate", "flat": True},
    "skip-heavy": {"motion": "still"},
}


def libavcodec_us_per_picture(data):
    """Per-picture time of one pass decoding with export_mvs, one thread."""
    ctx = av.CodecContext.create("h264", "r")
    ctx.options = {"flags2": "+export_mvs"}
    ctx.thread_type = "NONE"
    ctx.thread_count = 1
    packets = ctx.parse(data) + ctx.parse(None)
    start = time.perf_counter()
    n = 0
    for packet in packets + [None]:
        for frame in ctx.decode(packet):
            sd = frame.side_data.get("MOTION_VECTORS")
            if sd is not None:
                sd.to_ndarray()
            n += 1
    return (time.perf_counter() - start) * 1e6 / n, n


def piflow_us_per_picture(path):
    """Best per-picture time of three passes of `piflow h264`, and the count."""
    out = subprocess.run([str(PIFLOW), "h264", str(path), "--json", "--passes", "3"],
                         check=True, capture_output=True, text=True).stdout
    ours = json.loads(out)
    return ours["us_per_picture_min"], ours["pictures"]


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", type=int, default=480)
    ap.add_argument("--qp", default="26")
    ap.add_argument("--rounds", type=int, default=10)
    args = ap.parse_args()
    print(f"| stream ({args.size}x{args.size}, {args.frames} frames, qp {args.qp}) | bytes/frame "
          f"| libavcodec + export_mvs µs/frame | piflow h264 µs/frame | ratio |")
    print("|---|---:|---:|---:|---:|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, scene in SCENES.items():
            path = Path(tmp) / f"{name}.h264"
            imgs = frames(scene, args.frames, args.size, args.size)
            encode(path, imgs, args.size, args.size, {"x264-params": "ref=1", "qp": args.qp})
            data = path.read_bytes()
            theirs = us = float("inf")
            for _ in range(args.rounds):
                t, n = libavcodec_us_per_picture(data)
                o, pictures = piflow_us_per_picture(path)
                assert pictures == n
                theirs, us = min(theirs, t), min(us, o)
            size = path.stat().st_size / n
            print(f"| {name} | {size:.0f} | {theirs:.1f} | {us:.1f} | {theirs / us:.1f}× |")


if __name__ == "__main__":
    main()
