"""The accuracy-matrix runner on one short scenario: every flow source
(the H.264 one through x264 and our parser), a line per source in the
results file, a resumed run that runs nothing again, and the report's
tables and plot (about 15 s)."""

import json
import subprocess
import sys
from pathlib import Path

from conftest import PIFLOW

MATRIX = Path(__file__).resolve().parent / "matrix.py"


def run_matrix(*args):
    return subprocess.run([sys.executable, str(MATRIX), *map(str, args)],
                          check=True, capture_output=True, text=True, timeout=300)


def test_one_scenario_every_flow_source_resumes_and_reports(tmp_path):
    results = tmp_path / "results.jsonl"
    common = ["run", "--piflow", PIFLOW, "--results", results, "--quick", "--cells", "1",
              "--duration", "4", "--jobs", "1", "--work", tmp_path]
    out = run_matrix(*common).stdout
    assert "1 scenarios to run" in out, out
    lines = [json.loads(t) for t in results.read_text().splitlines()]
    assert [l["flow"] for l in lines] == ["cme", "sad", "lk", "h264"]
    for l in lines:
        assert l["scored_frames"] > 50 and l["valid_frac"] > 0.9, l
        # Squares on grass at 0.46 m, nominal: every source measures motion.
        assert l["vel_err_mean_mps"] < 0.03, l
        assert l["pass"] == all(l[k] is not False for k in ("vel_ok", "yaw_ok", "drift_ok"))
    # The datasets are gone; a second run has nothing left to do.
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("matrix-")]
    assert "0 scenarios to run" in run_matrix(*common).stdout
    assert len(results.read_text().splitlines()) == 4

    md, png = tmp_path / "matrix.md", tmp_path / "matrix.png"
    run_matrix("report", "--results", results, "--markdown", md, "--plot", png)
    text = md.read_text()
    assert "| texture | grass |" in text and "Failing cells" in text, text
    assert png.read_bytes()[1:4] == b"PNG"


def test_a_cell_without_one_velocity_has_no_quality_relation(tmp_path):
    """A cell whose frames all fail (every `vel_err` empty) gives no
    correlation and no valid frame instead of stopping the run."""
    import matrix

    per_frame = tmp_path / "per-frame.csv"
    header = ("frame,t_s,scored,status,quality,inliers,vx,vy,true_vx,true_vy,"
              "vel_err,yaw_deg,true_yaw_deg,yaw_err_deg")
    rows = [f"{i},{i / 30:.6f},1,NoConsensus,0,0,0,0,0.1,0,,0,0,0" for i in range(5)]
    per_frame.write_text("\n".join([header, *rows]) + "\n")
    relation = matrix.quality_relation(per_frame)
    assert relation == {"valid_frac": 0.0, "spearman_q_err": None,
                        "pearson_q_err": None, "vel_err_p95": None}
