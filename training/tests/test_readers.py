import numpy as np

from deeptrack_train.data import build_samples
from deeptrack_train.ngsim import read_i80_pairs, read_metric_dir, read_ngsim_raw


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


def _pairs_csv(path, rows):
    import gzip

    head = ("pair_id,time,duration,vehicle_id,frame_id,local_x,local_y,v_length,v_width,v_class,v_vel,v_acc,"
            "lane_id,preceding,space_headway,time_headway,preceding_local_y,preceding_length,preceding_width,"
            "preceding_class,preceding_vel,preceding_acc")  # fmt: skip
    with gzip.open(path, "wt") as f:
        f.write(head + "\n")
        for vid, frame, x, y, lane, lead, ly in rows:
            f.write(f"{vid}-{lead},0,1,{vid},{frame}.0,{x},{y},4,2,2,10,0,{lane},{lead},10,1,{ly},4,2,2,10,0\n")


def test_i80_pairs_keep_a_vehicle_once_a_frame_with_its_own_x(tmp_path):
    # 5 follows 9 on frames 100-104; 9 follows 12 on frames 103-104 (then 9 has its own x)
    rows = [(5, f, 9.0, 20.0 + f, 3, 9, 40.0 + f) for f in range(100, 105)]
    rows += [(9, f, 8.5, 40.0 + f, 3, 12, 70.0 + f) for f in (103, 104)]
    _pairs_csv(tmp_path / "p.csv.gz", rows)
    ps = read_i80_pairs(tmp_path / "p.csv.gz")
    sc = ps.scene
    # 5: one track; 9: a borrowed-x leader track (100-102) and its own follower track (103-104); 12: leader
    assert len(np.unique(sc.vid)) == 4
    assert len(ps.followers) == 2
    per_frame = {(round(t * 10), y) for t, y in zip(sc.t, sc.y, strict=True)}
    assert len(per_frame) == len(sc) == 5 + 5 + 2
    x9 = {round(t * 10): x for t, x, y in zip(sc.t, sc.x, sc.y, strict=True) if abs(y - 40.0 - t * 10) < 1e-6}
    assert x9 == {100: 9.0, 101: 9.0, 102: 9.0, 103: 8.5, 104: 8.5}
    x12 = sc.x[sc.y > 170.0]  # the leader of 9 on 103-104 takes 9's x
    np.testing.assert_allclose(x12, [8.5, 8.5])
    np.testing.assert_allclose(np.diff(sc.t[sc.vid == sc.vid[0]]), 0.1)


def test_i80_pairs_file(shared):
    ps = read_i80_pairs(shared / "i80-0400-0415-car-following" / "pairs.csv.gz")
    assert len(ps.followers) >= 135
    assert set(np.unique(ps.scene.lane)) == {1, 2, 3}
    v = np.concatenate([np.diff(ps.scene.y[sl]) / 0.1 for sl in ps.scene.tracks().values()])
    assert 0.0 <= np.percentile(v, 1) and np.percentile(v, 99) < 25.0  # 2-22 m/s car following
