import numpy as np

from deeptrack_train.data import build_samples
from deeptrack_train.ngsim import read_metric_dir, read_ngsim_raw


def test_us101_metric_dir(shared):
    sc = read_metric_dir(shared / "us101-0805-0835")
    ids = np.unique(sc.vid)
    assert len(ids) == 79
    assert 0.5 < sc.x.min() and sc.x.max() < 25.0
    assert set(np.unique(sc.lane)) <= set(range(1, 9))
    # 10 Hz, contiguous per vehicle
    for _vid, sl in list(sc.tracks().items())[:5]:
        np.testing.assert_allclose(np.diff(sc.t[sl]), 0.1, atol=1e-6)
    s = build_samples(sc, anchor_stride=5)
    assert len(s) > 1000


def test_i80_2hz_minute(shared):
    path = next((shared / "i80-1600-first-minute").glob("*.csv"))
    sc = read_ngsim_raw(path)
    assert len(np.unique(sc.vid)) == 77 and len(sc) == 4259
    assert sc.t.max() <= 60.0
    # metres from feet, Lane_ID kept
    assert 0 < sc.x.max() < 30 and set(np.unique(sc.lane)) <= set(range(1, 8))
    s = build_samples(sc)
    assert len(s) > 0
