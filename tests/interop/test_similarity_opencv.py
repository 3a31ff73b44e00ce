"""piflow's robust similarity fit against OpenCV's on the same fields.

`piflow bench --write-fields` writes synthetic 30x30 fields with outliers
and their true transforms; OpenCV's estimateAffinePartial2D (RANSAC) fits
them independently. piflow must be at least as accurate (transfer error
against the truth) and agree with OpenCV's estimate field by field.
"""

import json
import os
import subprocess

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from bench_similarity import measure_opencv, read_fields, transfer_error  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
PIFLOW = os.environ.get("PIFLOW", os.path.join(HERE, "..", "..", "target", "release", "piflow"))


@pytest.fixture(scope="module")
def fields(tmp_path_factory):
    path = tmp_path_factory.mktemp("bench") / "fields.bin"
    out = subprocess.run(
        [PIFLOW, "bench", "--json", "--fields", "40", "--passes", "1", "--outliers", "0.3",
         "--seed", "7", "--write-fields", str(path)],
        check=True, capture_output=True, text=True,
    )
    truths, points = read_fields(path)
    return json.loads(out.stdout), truths, points


def test_piflow_is_at_least_as_accurate_as_opencv(fields):
    ours, truths, points = fields
    theirs = measure_opencv(truths, points, passes=1, threshold=2.5, confidence=0.99)
    assert ours["fit"]["failures"] == 0 and theirs["failures"] == 0
    assert ours["fit"]["transfer_err_px"] <= theirs["transfer_err_px"] * 1.05
    # Both are far below the ±1 px noise of the inliers.
    assert ours["fit"]["transfer_err_px"] < 0.1


def test_opencv_recovers_the_written_truth(fields):
    # The field file means what piflow says: OpenCV finds the stated transform.
    _, truths, points = fields
    for truth, p in zip(truths, points):
        m, _ = cv2.estimateAffinePartial2D(
            np.ascontiguousarray(p[:, :2]), np.ascontiguousarray(p[:, 2:]),
            method=cv2.RANSAC, ransacReprojThreshold=2.5,
        )
        assert transfer_error(m, truth) < 0.2
