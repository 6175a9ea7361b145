"""PC2 point caches: round trip, file size, bad files."""

import numpy as np
import pytest

from fite_core.errors import FiteError
from fite_core.geometry.pointcache import read_pc2, write_pc2


def test_pc2_round_trip_and_errors(tmp_path):
    frames = np.random.default_rng(0).normal(size=(5, 7, 3)).astype(np.float32)
    write_pc2(tmp_path / "a.pc2", frames, start=1.0, sample_rate=1.0)
    assert np.array_equal(read_pc2(tmp_path / "a.pc2"), frames)
    assert (tmp_path / "a.pc2").stat().st_size == 32 + frames.nbytes
    (tmp_path / "bad.pc2").write_bytes(b"POINTCACHE3\0" + bytes(20))
    with pytest.raises(FiteError, match="not a PC2"):
        read_pc2(tmp_path / "bad.pc2")
    with pytest.raises(FiteError, match="non-finite"):
        write_pc2(tmp_path / "n.pc2", np.full((1, 2, 3), np.nan))
