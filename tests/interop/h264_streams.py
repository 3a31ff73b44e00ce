"""H.264 test streams and FFmpeg's reference motion vectors.

Encodes synthetic camera motions (translation, rotation, zoom, textured and
flat scenes, fast motion, several slices, intra refresh, skip-heavy scenes,
several reference frames with 4x4 partitions, High profile with CAVLC and
8x8 transforms) with libx264 through PyAV, and decodes each stream with
libavcodec (flags2=+export_mvs) for the vectors it exports.

    .venv/bin/python tests/interop/h264_streams.py [OUT_DIR]

writes, per stream, NAME.h264 (Annex B) and NAME.mvs (the reference) into
OUT_DIR (default tests/fixtures/h264). The .mvs format, little-endian:
b"PFMV", u32 frame count, then per frame a u32 vector count and per vector
i16 dst_x, i16 dst_y, u8 w, u8 h, i16 motion_x, i16 motion_y (quarter
pixels; AVMotionVector's fields, source -1, motion_scale 4), in the order
libavcodec exports them.
"""

import struct
import sys
from pathlib import Path

import av
import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
TEXTURES = ROOT.parent / "shared" / "textures"
FIXTURES = ROOT / "tests" / "fixtures" / "h264"


def ground(size=768, seed=1):
    """A colour ground image: a real texture for luma, smooth hues for chroma."""
    path = TEXTURES / "grass.png"
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) if path.exists() else None
    rng = np.random.default_rng(seed)
    if gray is None:
        gray = cv2.GaussianBlur(rng.integers(0, 255, (512, 512)).astype(np.uint8), (0, 0), 2)
    gray = cv2.resize(gray, (size, size), interpolation=cv2.INTER_CUBIC)
    hue = cv2.resize(rng.integers(0, 180, (6, 6)).astype(np.uint8), (size, size),
                     interpolation=cv2.INTER_CUBIC)
    hsv = np.dstack([hue, np.full_like(gray, 120), gray])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def flat(size=768):
    """A nearly uniform scene: a gentle gradient and faint marks."""
    y, x = np.mgrid[0:size, 0:size].astype(np.float32)
    g = 110 + 20 * np.sin(x / 90.0) + 15 * np.cos(y / 70.0)
    g[(x.astype(int) // 97 + y.astype(int) // 83) % 7 == 0] += 6
    g = np.clip(g, 0, 255).astype(np.uint8)
    return np.dstack([g, g, g])


def warp(image, w, h, t, angle=0.0, scale=1.0):
    """The w x h view of `image` centred at its centre + t, rotated and scaled."""
    cy, cx = image.shape[0] / 2, image.shape[1] / 2
    m = cv2.getRotationMatrix2D((cx + t[0], cy + t[1]), angle, scale)
    m[0, 2] -= cx + t[0] - w / 2
    m[1, 2] -= cy + t[1] - h / 2
    return cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT)


def frames(scene, n, w, h):
    """The frames of one scene: a list of RGB images."""
    kind = scene["motion"]
    img = flat() if scene.get("flat") else ground()
    out = []
    for i in range(n):
        if kind == "translate":
            v = scene.get("speed", (1.3, -0.7))
            out.append(warp(img, w, h, (v[0] * i, v[1] * i)))
        elif kind == "rotate":
            out.append(warp(img, w, h, (0, 0), angle=0.8 * i))
        elif kind == "zoom":
            out.append(warp(img, w, h, (0, 0), scale=1.012 ** i))
        elif kind == "mixed":
            out.append(warp(img, w, h, (2.1 * i, 0.9 * i), angle=0.5 * i, scale=1.004 ** i))
        elif kind == "still":
            f = warp(img, w, h, (0, 0)).copy()
            x = 40 + 3 * i
            f[60:100, x:x + 40] = (200, 60, 60)
            out.append(f)
    return out


# name: scene, x264 options. Baseline unless stated; threads=1 (one slice
# per picture unless `slices`); x264's 3 reference frames unless `ref`
# (one, as the Raspberry Pi's encoder, for `translate`; two, whose ref_idx
# is a single bit, for `rotate`).
STREAMS = {
    "translate": ({"motion": "translate"}, {"x264-params": "ref=1"}),
    "rotate": ({"motion": "rotate"}, {"x264-params": "ref=2"}),
    "zoom": ({"motion": "zoom"}, {}),
    "flat": ({"motion": "translate", "flat": True}, {}),
    "fast": ({"motion": "translate", "speed": (13.5, 9.25)}, {}),
    "slices": ({"motion": "mixed"}, {"x264-params": "slices=4"}),
    "intra_refresh": ({"motion": "translate"}, {"x264-params": "intra-refresh=1:keyint=8"}),
    "skip_heavy": ({"motion": "still"}, {}),
    "multiref_p4x4": ({"motion": "mixed"},
                      {"x264-params": "ref=4:partitions=all:subme=7", "qp": "22"}),
    "high_cavlc": ({"motion": "mixed"},
                   {"profile": "high", "x264-params": "cabac=0:bframes=0:8x8dct=1:partitions=all"}),
}
# Refused by the parser (CABAC); not compared.
CABAC_STREAM = ({"motion": "translate"}, {"profile": "main", "x264-params": "bframes=0"})


def encode(path, images, w, h, options, fps=30):
    """Encodes RGB images to an Annex B file with libx264."""
    opts = {"profile": "baseline", "preset": "medium", "threads": "1", "qp": "30"}
    opts.update(options)
    params = "keyint=250:scenecut=0"
    if "x264-params" in opts:
        params += ":" + opts.pop("x264-params")
    opts["x264-params"] = params
    with av.open(str(path), "w", format="h264") as out:
        s = out.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.options = opts
        for img in images:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            for packet in s.encode(frame):
                out.mux(packet)
        for packet in s.encode():
            out.mux(packet)


def reference_vectors(path):
    """Per decoded frame, libavcodec's exported vectors as (dst_x, dst_y, w,
    h, motion_x, motion_y) tuples."""
    result = []
    with av.open(str(path), format="h264") as c:
        s = c.streams.video[0]
        s.codec_context.options = {"flags2": "+export_mvs"}
        s.thread_type = "NONE"
        for frame in c.decode(s):
            sd = frame.side_data.get("MOTION_VECTORS")
            vecs = []
            if sd is not None:
                for v in sd.to_ndarray():
                    assert v["source"] == -1 and v["motion_scale"] == 4
                    vecs.append((int(v["dst_x"]), int(v["dst_y"]), int(v["w"]), int(v["h"]),
                                 int(v["motion_x"]), int(v["motion_y"])))
            result.append(vecs)
    return result


def write_mvs(path, per_frame):
    with open(path, "wb") as f:
        f.write(b"PFMV" + struct.pack("<I", len(per_frame)))
        for vecs in per_frame:
            f.write(struct.pack("<I", len(vecs)))
            for v in vecs:
                f.write(struct.pack("<hhBBhh", *v))


def read_mvs(path):
    data = Path(path).read_bytes()
    assert data[:4] == b"PFMV"
    (n,) = struct.unpack_from("<I", data, 4)
    off, out = 8, []
    for _ in range(n):
        (k,) = struct.unpack_from("<I", data, off)
        off += 4
        out.append([struct.unpack_from("<hhBBhh", data, off + 10 * i) for i in range(k)])
        off += 10 * k
    return out


def generate(out_dir, w=256, h=192, n=24):
    """Writes every stream and its reference into out_dir; returns the names."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, (scene, options) in STREAMS.items():
        stream = out_dir / f"{name}.h264"
        encode(stream, frames(scene, n, w, h), w, h, dict(options))
        write_mvs(out_dir / f"{name}.mvs", reference_vectors(stream))
    scene, options = CABAC_STREAM
    encode(out_dir / "cabac.h264", frames(scene, 3, 64, 48), 64, 48, dict(options))
    return list(STREAMS)


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else FIXTURES
    for name in generate(target):
        refs = read_mvs(target / f"{name}.mvs")
        size = (target / f"{name}.h264").stat().st_size
        print(f"{name}: {size} bytes, {len(refs)} frames, {sum(map(len, refs))} vectors")
