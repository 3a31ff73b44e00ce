"""The H.264 parser against libavcodec on freshly generated streams: the
streams of h264_streams.py are encoded again with libx264, decoded by PyAV
with flags2=+export_mvs, and `piflow h264 --mvs` must give every vector of
every picture the same (about 10 s)."""

import subprocess

import pytest

from conftest import PIFLOW
from h264_streams import STREAMS, generate, read_mvs, reference_vectors


@pytest.fixture(scope="module")
def streams(tmp_path_factory):
    out = tmp_path_factory.mktemp("h264")
    generate(out)
    return out


@pytest.mark.parametrize("name", list(STREAMS))
def test_every_vector_equals_libavcodecs(streams, name):
    stream = streams / f"{name}.h264"
    ours_path = streams / f"{name}.ours.mvs"
    subprocess.run([str(PIFLOW), "h264", str(stream), "--mvs", str(ours_path), "--passes", "0"],
                   check=True, capture_output=True)
    ours = read_mvs(ours_path)
    theirs = reference_vectors(stream)
    assert len(ours) == len(theirs)
    total = 0
    for i, (a, b) in enumerate(zip(ours, theirs)):
        assert [tuple(v) for v in a] == b, f"{name} picture {i}"
        total += len(b)
    assert total > 1000


def test_cabac_is_refused_naming_the_entropy_mode(streams):
    run = subprocess.run([str(PIFLOW), "h264", str(streams / "cabac.h264"), "--passes", "0"],
                         capture_output=True, text=True)
    assert run.returncode != 0
    assert "CABAC" in run.stderr
