#!/usr/bin/env python3
"""The accuracy matrix: trajectories x textures x noise x altitude x fps x
seeds x flow sources, through `piflow sim` and `piflow eval`.

    .venv/bin/python tests/interop/matrix.py run [--quick] [--jobs 2] [--results FILE]
    .venv/bin/python tests/interop/matrix.py report [--results FILE] [--markdown FILE] [--plot FILE]

`run` simulates each scenario once (`piflow sim --luma`, `--glint` for the
`grass+glint` texture level), encodes its luma planes with x264 Baseline
through PyAV into the dataset's `stream.h264`, evaluates it with every flow
source (`piflow eval --flow cme|sad|lk|h264 --json --per-frame`), appends
one JSON line per scenario and flow source to the results file and deletes
the dataset. A scenario whose lines are all in the results file, made by
the same piflow binary (each line names its build: the first 12 hex digits
of the binary's SHA-256), is not run again, so an interrupted run resumes
where it stopped, and a rebuilt binary starts afresh in the same file;
each line is written and flushed as soon as it is known. `report` reads
the lines of one build (by default that of the last line).

The full product (4 x 7 x 2 x 5 x 3 x seeds x 4) is too big for a small
machine, so the cells are:
1. one-factor-at-a-time sweeps around three base scenarios (every level of
   every factor, the other factors at the base's levels), each for seeds
   1, 2, 3;
2. a random sample of the full product (`--random N`, drawn with
   `--sample-seed`; seeds drawn from 100..999, so not the sweeps' seeds).
They run in an order that covers every factor level early: the sweeps with
seed 1, the first third of the random sample, the sweeps with seeds 2 and
3, then the rest of the sample. `--quick` runs seven short scenarios that
together visit every level of every factor once.

Each line carries the eval figures, the bars of issue 14 (velocity error
mean <= 0.02 m/s; yaw error mean <= 0.5 deg at nominal, <= 1 deg at harsh
noise; drift <= 1 % on squares and circles, <= 2 % on flight; hover-yaw,
which moves 0.6 m, has no drift bar) with pass/fail, and the relation
between the per-frame quality and the per-frame velocity error (Spearman
and Pearson over the scored frames with a velocity). `report` turns the
results into the Markdown tables of the README and a PNG of where it fails.
"""

import argparse
import concurrent.futures
import csv
import hashlib
import itertools
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_BIN = ROOT / "target" / "release" / "piflow"
DEFAULT_RESULTS = ROOT / "out" / "matrix" / "results.jsonl"

TRAJECTORIES = ["squares", "circles", "hover-yaw", "flight"]
TEXTURES = ["grass", "gravel", "procedural", "bricks", "weak", "patchy", "grass+glint"]
NOISES = ["nominal", "harsh"]
ALTITUDES = [0.3, 0.46, 1.0, 2.0, 3.0]
FPS = [30, 60, 90]
FLOWS = ["cme", "sad", "lk", "h264"]
FACTORS = {
    "trajectory": TRAJECTORIES,
    "texture": TEXTURES,
    "noise": NOISES,
    "altitude": ALTITUDES,
    "fps": FPS,
}
BASES = [
    {"trajectory": "squares", "texture": "grass", "noise": "nominal", "altitude": 0.46, "fps": 30},
    {"trajectory": "circles", "texture": "bricks", "noise": "harsh", "altitude": 1.0, "fps": 30},
    {"trajectory": "flight", "texture": "gravel", "noise": "nominal", "altitude": 2.0, "fps": 30},
]
SWEEP_SEEDS = [1, 2, 3]
# Every level of every factor once, in seven short scenarios.
QUICK = [
    ("squares", "grass", "nominal", 0.46, 30),
    ("circles", "gravel", "harsh", 0.3, 60),
    ("hover-yaw", "procedural", "nominal", 1.0, 90),
    ("flight", "bricks", "harsh", 2.0, 30),
    ("squares", "weak", "nominal", 3.0, 30),
    ("circles", "patchy", "harsh", 0.46, 30),
    ("flight", "grass+glint", "nominal", 1.0, 30),
]

VEL_BAR = 0.02
YAW_BAR = {"nominal": 0.5, "harsh": 1.0}
DRIFT_BAR = {"squares": 1.0, "circles": 1.0, "flight": 2.0, "hover-yaw": None}


def key(s):
    """A scenario's identity in the results file."""
    return (f"{s['trajectory']}|{s['texture']}|{s['noise']}|{s['altitude']:g}|{s['fps']}"
            f"|{s['seed']}|{s['duration']:g}|{s['rest']:g}")


def scenario(values, seed, duration, rest, origin):
    s = dict(zip(FACTORS, values)) if not isinstance(values, dict) else dict(values)
    s.update(seed=seed, duration=duration, rest=rest, origin=origin)
    return s


# The order in which a sweep visits a factor's levels: the hard ones first.
SWEEP_ORDER = {
    "texture": ["weak", "bricks", "patchy", "grass+glint", "gravel", "procedural", "grass"],
    "altitude": [1.0, 3.0, 0.3, 2.0, 0.46],
    "fps": [90, 60, 30],
}


def sweep(base):
    """Every one-factor change of `base`, as (rank, factor index, cell):
    the rank-th other level of that factor."""
    cells = []
    for f, (factor, levels) in enumerate(FACTORS.items()):
        levels = SWEEP_ORDER.get(factor, levels)
        others = [level for level in levels if level != base[factor]]
        cells += [(rank, f, {**base, factor: level}) for rank, level in enumerate(others)]
    return cells


def sweeps(seed, duration, rest):
    """The bases, then their one-factor changes, interleaved so that a
    partial run has changed every factor of every base about as often:
    the first other level of each factor of each base, then the second..."""
    changes = sorted((rank, f, b, cell) for b, base in enumerate(BASES)
                     for rank, f, cell in sweep(base))
    cells = [(b, base) for b, base in enumerate(BASES)] + [(b, c) for _, _, b, c in changes]
    return [scenario(c, seed, duration, rest, f"sweep{b + 1}") for b, c in cells]


def design(args):
    """The scenarios to run, in order, without duplicates."""
    if args.quick:
        cells = [scenario(v, 1, args.duration, args.rest, "quick") for v in QUICK]
    else:
        rng = random.Random(args.sample_seed)
        product = list(itertools.product(*FACTORS.values()))
        sample = [scenario(rng.choice(product), rng.randrange(100, 1000), args.duration,
                           args.rest, "random") for _ in range(args.random)]
        third = len(sample) // 3
        first, *others = [sweeps(seed, args.duration, args.rest) for seed in SWEEP_SEEDS]
        cells = first + sample[:third] + sum(others, []) + sample[third:]
    seen, out = set(), []
    for c in cells:
        if key(c) not in seen:
            seen.add(key(c))
            out.append(c)
    return out[: args.cells] if args.cells else out


def bars(s):
    return VEL_BAR, YAW_BAR[s["noise"]], DRIFT_BAR[s["trajectory"]]


def judge(s, e):
    """Pass/fail of each bar (None: no bar)."""
    vel_bar, yaw_bar, drift_bar = bars(s)
    return {
        # No valid frame: no velocity, which no bar accepts.
        "vel_ok": e["vel_err_mean_mps"] is not None and e["vel_err_mean_mps"] <= vel_bar,
        "yaw_ok": e["yaw_err_mean_deg"] <= yaw_bar,
        "drift_ok": None if drift_bar is None else e["drift_pct"] <= drift_bar,
    }


def ranks(x):
    order = np.argsort(x, kind="stable")
    r = np.empty(len(x))
    r[order] = np.arange(len(x))
    # Average ranks of ties.
    values, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=r)
    return (sums / counts)[inverse]


def correlation(a, b):
    if len(a) < 3 or np.std(a) == 0 or np.std(b) == 0:
        return None
    return float(np.corrcoef(a, b)[0, 1])


def quality_relation(per_frame):
    """Spearman and Pearson between per-frame quality and velocity error
    (scored frames with a velocity), and the share of scored frames with a
    velocity."""
    with open(per_frame, newline="") as f:
        rows = list(csv.DictReader(f))
    scored = np.array([r["scored"] == "1" for r in rows], dtype=bool)
    err = np.array([float(r["vel_err"]) if r["vel_err"] else np.nan for r in rows])
    quality = np.array([float(r["quality"]) for r in rows])
    ok = scored & np.isfinite(err)
    q, e = quality[ok], err[ok]
    return {
        "valid_frac": float(ok.sum() / max(scored.sum(), 1)),
        "spearman_q_err": correlation(ranks(q), ranks(e)) if len(q) else None,
        "pearson_q_err": correlation(q, e),
        "vel_err_p95": float(np.percentile(e, 95)) if len(e) else None,
    }


def nice(cmd):
    return ["nice", "-n", "19", *map(str, cmd)]


def simulate(piflow, s, out):
    texture, glint = (s["texture"].split("+") + [""])[:2]
    cmd = [piflow, "sim", "--trajectory", s["trajectory"], "--texture", texture,
           "--noise", s["noise"], "--altitude", s["altitude"], "--fps", s["fps"],
           "--seed", s["seed"], "--duration", s["duration"], "--rest", s["rest"],
           "--luma", "--out", out]
    if glint == "glint":
        cmd.append("--glint")
    subprocess.run(nice(cmd), check=True, capture_output=True)


def encode(dataset):
    """Encodes the dataset's luma planes into `stream.h264`: libx264,
    Baseline profile (CAVLC), one reference frame as the Raspberry Pi's
    encoder, one slice, a single I frame at the start, preset fast, CRF
    23 (x264's default). Returns the encoding time, s."""
    import av

    meta = json.loads((dataset / "meta.json").read_text())
    w, h, n = meta["width"], meta["height"], meta["frames"]
    luma = np.memmap(dataset / "luma.raw", dtype=np.uint8, mode="r", shape=(n, h, w))
    chroma = np.full((h // 2, w), 128, dtype=np.uint8)
    start = time.process_time()
    with av.open(str(dataset / "stream.h264"), "w", format="h264") as out:
        stream = out.add_stream("libx264", rate=int(round(meta["fps"])))
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"profile": "baseline", "preset": "fast", "threads": "1",
                          "x264-params": "keyint=infinite:scenecut=0:ref=1"}
        for plane in luma:
            frame = av.VideoFrame.from_ndarray(np.vstack([plane, chroma]), format="yuv420p")
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return time.process_time() - start


def evaluate(piflow, dataset, flow):
    per_frame = dataset / f"per-frame-{flow}.csv"
    res = subprocess.run(nice([piflow, "eval", dataset, "--flow", flow, "--json",
                               "--per-frame", per_frame]),
                         check=True, capture_output=True, text=True)
    e = json.loads(res.stdout)
    e.update(quality_relation(per_frame))
    return e


def run_scenario(args, s, flows):
    """Simulates, encodes and evaluates one scenario; returns its lines."""
    if args.work:
        Path(args.work).mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="matrix-", dir=args.work))
    dataset = tmp / "d"
    try:
        start = time.time()
        simulate(args.piflow, s, dataset)
        lines = []
        for flow in flows:
            if flow == "h264":
                enc = subprocess.run(nice([sys.executable, __file__, "encode", dataset]),
                                     check=True, capture_output=True, text=True)
                encode_s = float(enc.stdout.strip())
            e = evaluate(args.piflow, dataset, flow)
            if flow == "h264":
                e["encode_cpu_s"] = encode_s
            line = {"key": key(s), **s, "flow": flow, **e, **judge(s, e)}
            line["pass"] = all(v is not False for v in judge(s, e).values())
            lines.append(line)
        for line in lines:
            line["wall_s"] = round(time.time() - start, 1)
        return lines
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def build_id(piflow):
    """The first 12 hex digits of the binary's SHA-256: which build made a line."""
    return hashlib.sha256(Path(piflow).read_bytes()).hexdigest()[:12]


def done_keys(results, build):
    """The flow sources done per scenario key by `build` (lines of other
    builds do not count: a changed binary runs everything again)."""
    done = {}
    if results.exists():
        for text in results.read_text().splitlines():
            if text.strip():
                line = json.loads(text)
                if line.get("build") == build:
                    done.setdefault(line["key"], set()).add(line["flow"])
    return done


def run(args):
    results = Path(args.results)
    results.parent.mkdir(parents=True, exist_ok=True)
    flows = args.flows.split(",")
    build = build_id(args.piflow)
    done = done_keys(results, build)
    todo = [s for s in design(args) if not set(flows) <= done.get(key(s), set())]
    print(f"{len(todo)} scenarios to run ({len(design(args)) - len(todo)} already in {results}"
          f" from build {build})", flush=True)
    lock = threading.Lock()
    failures = 0
    with concurrent.futures.ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(run_scenario, args, s,
                               [f for f in flows if f not in done.get(key(s), set())]): s
                   for s in todo}
        for n, future in enumerate(concurrent.futures.as_completed(futures), 1):
            s = futures[future]
            try:
                lines = future.result()
            except subprocess.CalledProcessError as err:
                failures += 1
                print(f"[{n}/{len(todo)}] {key(s)}: {err}: {err.stderr}", flush=True)
                continue
            except Exception:  # one broken scenario must not stop the others
                failures += 1
                print(f"[{n}/{len(todo)}] {key(s)}: {traceback.format_exc()}", flush=True)
                continue
            with lock, results.open("a") as f:
                for line in lines:
                    f.write(json.dumps({**line, "build": build}) + "\n")
                f.flush()
                os.fsync(f.fileno())
            summary = " ".join(f"{l['flow']}:{'ok' if l['pass'] else 'FAIL'}" for l in lines)
            print(f"[{n}/{len(todo)}] {key(s)} {summary} ({lines[0]['wall_s']} s)", flush=True)
    return 1 if failures else 0


# ---------------------------------------------------------------- report


def load(results, build=None):
    """The lines of `build` (default: the build that made the last line);
    of a key and flow source, the last line wins."""
    lines = [json.loads(t) for t in Path(results).read_text().splitlines() if t.strip()]
    build = build or (lines[-1].get("build") if lines else None)
    lines = [l for l in lines if l.get("build") == build]
    return list({(l["key"], l["flow"]): l for l in lines}.values())


def fmt(v, digits):
    return "–" if v is None else f"{v:.{digits}f}"


def median(values):
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def level_summary(lines, flows):
    out = ["| factor | level | " + " | ".join(f"{f}: pass / cells · vel m/s · yaw ° · drift %"
                                              for f in flows) + " |",
           "|---|---|" + "---|" * len(flows)]
    for factor, levels in FACTORS.items():
        for level in levels:
            cells = []
            for flow in flows:
                sel = [l for l in lines if l["flow"] == flow and l[factor] == level]
                if not sel:
                    cells.append("")
                    continue
                passed = sum(l["pass"] for l in sel)
                cells.append(f"{passed}/{len(sel)} · {fmt(median(l['vel_err_mean_mps'] for l in sel), 4)}"
                             f" · {fmt(median(l['yaw_err_mean_deg'] for l in sel), 2)}"
                             f" · {fmt(median(l['drift_pct'] for l in sel), 2)}")
            out.append(f"| {factor} | {level:g} | " if isinstance(level, float)
                       else f"| {factor} | {level} | ")
            out[-1] += " | ".join(cells) + " |"
    return out


def mark(ok):
    return "" if ok is None else (" ✓" if ok else " ✗")


def cell_row(l):
    return (f"| {l['trajectory']} | {l['texture']} | {l['noise']} | {l['altitude']:g} | {l['fps']} "
            f"| {l['seed']} | {l['flow']} | {fmt(l['vel_err_mean_mps'], 4)}{mark(l['vel_ok'])} "
            f"| {l['yaw_err_mean_deg']:.2f}{mark(l['yaw_ok'])} | {l['drift_pct']:.2f}{mark(l['drift_ok'])} "
            f"| {100 * l['valid_frac']:.0f} | {l['quality_mean']:.0f} |")


CELL_HEADER = ["| trajectory | texture | noise | alt. m | fps | seed | flow | vel. err m/s | yaw err ° "
               "| drift % | valid % | quality |",
               "|---|---|---|---|---|---|---|---|---|---|---|---|"]


def order(l):
    return (TRAJECTORIES.index(l["trajectory"]), TEXTURES.index(l["texture"]),
            NOISES.index(l["noise"]), l["altitude"], l["fps"], l["seed"], FLOWS.index(l["flow"]))


def failing(lines):
    return CELL_HEADER + [cell_row(l) for l in sorted(lines, key=order) if not l["pass"]]


def quality_table(lines, flows):
    out = ["| flow | cells | per frame: Spearman(quality, vel. err) median [range] | Pearson median "
           "| across cells: Spearman(mean quality, vel. err mean) "
           "| quality of passing cells | quality of failing cells | valid % of failing cells |",
           "|---|---|---|---|---|---|---|---|"]
    for flow in flows:
        sel = [l for l in lines if l["flow"] == flow]
        if not sel:
            continue
        sp = [l["spearman_q_err"] for l in sel if l["spearman_q_err"] is not None]
        pe = [l["pearson_q_err"] for l in sel if l["pearson_q_err"] is not None]
        ok = [l["quality_mean"] for l in sel if l["pass"]]
        bad = [l for l in sel if not l["pass"]]
        rng = f" [{min(sp):.2f}, {max(sp):.2f}]" if sp else ""
        measured = [l for l in sel if l["vel_err_mean_mps"] is not None]
        q = np.array([l["quality_mean"] for l in measured])
        e = np.array([l["vel_err_mean_mps"] for l in measured])
        across = correlation(ranks(q), ranks(e))
        out.append(f"| {flow} | {len(sel)} | {fmt(median(sp), 2)}{rng} | {fmt(median(pe), 2)} "
                   f"| {fmt(across, 2)} "
                   f"| {fmt(np.mean(ok) if ok else None, 0)} "
                   f"| {fmt(np.mean([l['quality_mean'] for l in bad]) if bad else None, 0)} "
                   f"| {fmt(np.mean([100 * l['valid_frac'] for l in bad]) if bad else None, 0)} |")
    return out


def side_by_side(lines, a, b, where):
    """Scenario by scenario, flow `a` beside flow `b`, for the scenarios
    `where` selects."""
    by = {(l["key"], l["flow"]): l for l in lines}
    keys = sorted({l["key"] for l in lines if where(l)},
                  key=lambda k: order(by.get((k, a)) or by[(k, b)]))
    out = [f"| trajectory | texture | noise | alt. m | fps | seed | vel. err m/s {a} / {b} "
           f"| yaw err ° {a} / {b} | drift % {a} / {b} |", "|---|---|---|---|---|---|---|---|---|"]
    for k in keys:
        la, lb = by.get((k, a)), by.get((k, b))
        if not (la and lb):
            continue
        out.append(f"| {la['trajectory']} | {la['texture']} | {la['noise']} | {la['altitude']:g} "
                   f"| {la['fps']} | {la['seed']} "
                   f"| {fmt(la['vel_err_mean_mps'], 4)} / {fmt(lb['vel_err_mean_mps'], 4)} "
                   f"| {la['yaw_err_mean_deg']:.2f} / {lb['yaw_err_mean_deg']:.2f} "
                   f"| {la['drift_pct']:.2f} / {lb['drift_pct']:.2f} |")
    return out


CPU_BARS = (0.015, 0.3, 0.5)


def cpu_matrix(lines):
    """Issue 12's bars for a CPU estimator (squares and circles at 0.46 m,
    30 fps, nominal noise: velocity <= 0.015 m/s, yaw <= 0.3 deg, drift <=
    0.5 %), by texture and noise level, for sad and lk beside cme."""
    out = ["| texture | noise | flow | runs | vel. err m/s median [max] | yaw err ° median [max] "
           "| drift % median [max] | runs within issue 12's bars |",
           "|---|---|---|---|---|---|---|---|"]
    sel = [l for l in lines if l["trajectory"] in ("squares", "circles")
           and l["altitude"] == 0.46 and l["fps"] == 30]
    for texture, noise, flow in itertools.product(TEXTURES, NOISES, ["cme", "sad", "lk"]):
        g = [l for l in sel if (l["texture"], l["noise"], l["flow"]) == (texture, noise, flow)]
        if not g:
            continue
        within = sum(l["vel_ok"] and l["vel_err_mean_mps"] <= CPU_BARS[0]
                     and l["yaw_err_mean_deg"] <= CPU_BARS[1] and l["drift_pct"] <= CPU_BARS[2]
                     for l in g)

        def stat(name, d):
            v = [l[name] for l in g if l[name] is not None]
            return f"{np.median(v):.{d}f} [{max(v):.{d}f}]" if v else "–"

        out.append(f"| {texture} | {noise} | {flow} | {len(g)} | {stat('vel_err_mean_mps', 4)} "
                   f"| {stat('yaw_err_mean_deg', 2)} | {stat('drift_pct', 2)} | {within}/{len(g)} |")
    return out


def markdown(lines):
    flows = [f for f in FLOWS if any(l["flow"] == f for l in lines)]
    scenarios = {l["key"] for l in lines}
    passed = sum(l["pass"] for l in lines)
    builds = sorted({l.get("build") for l in lines})
    md = [f"{len(scenarios)} scenarios, {len(lines)} cells (scenario × flow source), "
          f"{passed} pass every bar, {len(lines) - passed} fail (piflow build "
          f"{', '.join(map(str, builds))}).", "",
          "By factor level (medians over the cells at that level):", ""]
    md += level_summary(lines, flows)
    md += ["", "Quality against the velocity error (per frame: over each cell's scored frames "
           "with a velocity, one coefficient per cell; across cells: one point per cell):", ""]
    md += quality_table(lines, flows)
    md += ["", "H.264 (x264 Baseline, quarter-pel vectors) beside CME on the same datasets "
           "(squares and circles at 0.46 m, 30 fps):", ""]
    md += side_by_side(lines, "cme", "h264", lambda l: l["trajectory"] in ("squares", "circles")
                       and l["altitude"] == 0.46 and l["fps"] == 30)
    md += ["", "CPU estimators (issue 12's bars) by texture and noise, squares and circles at "
           "0.46 m, 30 fps:", ""]
    md += cpu_matrix(lines)
    md += ["", "Failing cells:", ""]
    md += failing(lines)
    return "\n".join(md) + "\n"


def heat(ax, lines, rows, cols, row_key, col_key, metric, bar_of, title):
    """A heatmap of the median of metric / its bar."""
    import matplotlib.colors as mcolors

    grid = np.full((len(rows), len(cols)), np.nan)
    counts = np.zeros_like(grid, dtype=int)
    for i, r in enumerate(rows):
        for j, c in enumerate(cols):
            # A cell without the figure (no valid frame) fails its bar.
            v = [(np.inf if l[metric] is None else l[metric]) / bar_of(l) for l in lines
                 if l[row_key] == r and l[col_key] == c and bar_of(l)]
            if v:
                grid[i, j], counts[i, j] = np.median(v), len(v)
    norm = mcolors.LogNorm(vmin=0.1, vmax=10)
    im = ax.imshow(np.clip(grid, 0.1, 10), cmap="RdYlGn_r", norm=norm, aspect="auto")
    for i, j in itertools.product(range(len(rows)), range(len(cols))):
        if counts[i, j]:
            ax.text(j, i, f"{grid[i, j]:.2g}\n({counts[i, j]})", ha="center", va="center",
                    fontsize=6)
    ax.set_xticks(range(len(cols)), [f"{c:g}" if isinstance(c, float) else str(c) for c in cols],
                  fontsize=6, rotation=45)
    ax.set_yticks(range(len(rows)), [f"{r:g}" if isinstance(r, float) else str(r) for r in rows],
                  fontsize=6)
    ax.set_title(title, fontsize=9)
    return im


def plot(lines, file):
    """Heatmaps, one row per flow source: the median error / bar of the
    velocity, yaw and drift by altitude x texture, then by fps x noise."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    flows = [f for f in FLOWS if any(l["flow"] == f for l in lines)]
    metrics = [("vel_err_mean_mps", lambda l: VEL_BAR, "velocity"),
               ("yaw_err_mean_deg", lambda l: YAW_BAR[l["noise"]], "yaw"),
               ("drift_pct", lambda l: DRIFT_BAR[l["trajectory"]], "drift")]
    fig, axes = plt.subplots(len(flows), 6, figsize=(19, 2.9 * len(flows)), squeeze=False,
                             gridspec_kw={"width_ratios": [7, 7, 7, 2.6, 2.6, 2.6]},
                             constrained_layout=True)
    im = None
    for r, flow in enumerate(flows):
        sel = [l for l in lines if l["flow"] == flow]
        for c, (metric, bar_of, name) in enumerate(metrics):
            top = r == 0
            im = heat(axes[r][c], sel, ALTITUDES, TEXTURES, "altitude", "texture", metric, bar_of,
                      f"{name}: altitude m × texture" if top else "")
            heat(axes[r][c + 3], sel, FPS, NOISES, "fps", "noise", metric, bar_of,
                 f"{name}: fps × noise" if top else "")
        axes[r][0].set_ylabel(f"{flow}\naltitude m", fontsize=9)
        axes[r][3].set_ylabel("fps", fontsize=7)
    fig.colorbar(im, ax=axes, shrink=0.5, label="median error / bar (> 1 fails); (n) cells")
    fig.savefig(file, dpi=80)


def report(args):
    lines = load(args.results, args.build)
    text = markdown(lines)
    if args.markdown:
        Path(args.markdown).write_text(text)
    else:
        sys.stdout.write(text)
    if args.plot:
        plot(lines, args.plot)
    return 0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run the matrix (resumes)")
    r.add_argument("--piflow", default=os.environ.get("PIFLOW", str(DEFAULT_BIN)))
    r.add_argument("--results", default=str(DEFAULT_RESULTS), help="JSON lines, appended")
    r.add_argument("--jobs", type=int, default=2, help="scenarios run at once (each at nice 19)")
    r.add_argument("--quick", action="store_true", help="seven short scenarios, every level once")
    r.add_argument("--duration", type=float, help="s per run (default 30, --quick 6)")
    r.add_argument("--rest", type=float, default=2.0, help="still period at the start, s")
    r.add_argument("--random", type=int, default=60, help="random cells of the full product")
    r.add_argument("--sample-seed", type=int, default=14)
    r.add_argument("--cells", type=int, help="run only the first N scenarios of the design")
    r.add_argument("--flows", default=",".join(FLOWS))
    r.add_argument("--work", default=None, help="where datasets are made (deleted after each)")
    p = sub.add_parser("report", help="Markdown tables and a PNG from the results")
    p.add_argument("--results", default=str(DEFAULT_RESULTS))
    p.add_argument("--markdown", help="write the tables here (stdout otherwise)")
    p.add_argument("--plot", help="write the heatmaps here (PNG)")
    p.add_argument("--build", help="the lines of this build (default: that of the last line)")
    e = sub.add_parser("encode", help="(internal) encode DIR/luma.raw into DIR/stream.h264")
    e.add_argument("dir", type=Path)
    args = ap.parse_args()
    if args.command == "encode":
        print(f"{encode(args.dir):.2f}")
        return 0
    if args.command == "report":
        return report(args)
    if args.duration is None:
        args.duration = 6.0 if args.quick else 30.0
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
