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
    # the files' metres are feet x 0.3084: read back onto NGSIM's 0.001 ft grid in true metres
    ft = np.concatenate([sc.x, sc.y]) / 0.3048 * 1000
    np.testing.assert_allclose(ft, np.round(ft), atol=1e-3)


def test_metric_files_in_true_metres_are_kept(tmp_path):
    rows = "\n".join(f"7,{k},3,{1000 + 100 * k},{5.0 + 0.01 * k:.4f},{10.0 + k:.4f},0,0,0,0,0,0" for k in range(3))
    (tmp_path / "7.csv").write_text("Vehicle_ID,a,b,Global_Time,x,y,v,acc,h,ha,s,t\n" + rows + "\n")
    sc = read_metric_dir(tmp_path)
    np.testing.assert_allclose(sc.y, [10.0, 11.0, 12.0])


def test_i80_2hz_minute(shared):
    path = next((shared / "i80-1600-first-minute").glob("*.csv"))
    sc = read_ngsim_raw(path)
    assert len(np.unique(sc.vid)) == 77 and len(sc) == 4259
    assert sc.t.max() <= 60.0
    # metres from feet, Lane_ID kept
    assert 0 < sc.x.max() < 30 and set(np.unique(sc.lane)) <= set(range(1, 8))
    s = build_samples(sc)
    assert len(s) > 0


def test_lanes_match_the_daemons_rule_for_every_x():
    """tests/fixtures/lanes.json holds the daemon's lanes (src/ingest lane_from_x) on a 1 cm grid
    from -5 to 35 m plus every edge and its neighbouring floats; the Rust side checks the same file."""
    import json
    from pathlib import Path

    from deeptrack_train.ngsim import lane_from_x

    fx = json.loads((Path(__file__).parents[2] / "tests/fixtures/lanes.json").read_text())
    x = np.array(fx["x_m"])
    assert len(x) > 4000 and x.min() < 0 and x.max() > 8 * 3.66
    np.testing.assert_array_equal(lane_from_x(x), np.array(fx["lane"]))
