"""Incident runs for the alerts: the conflicts SUMO's SSM device records, in the CSV's ids and times."""

import numpy as np
import tomllib

from deeptrack_train.ngsim import read_ngsim_raw
from deeptrack_train.sumo_incidents import Incident, generate_one, read_ssm, zone_config
from deeptrack_train.sumo_scenes import TRAIN_CF

SSM = """<SSMLogs>
  <conflict begin="1.0" end="3.0" ego="a" foe="b">
    <minTTC time="2.0" position="1250.0,-5.0" type="2" value="1.20" speed="10"/>
  </conflict>
  <conflict begin="1.0" end="3.0" ego="b" foe="a">
    <minTTC time="2.0" position="1250.0,-5.0" type="2" value="1.20" speed="10"/>
  </conflict>
  <conflict begin="4.0" end="5.0" ego="a" foe="c">
    <minTTC time="4.5" position="2500.0,-5.0" type="2" value="0.90" speed="10"/>
  </conflict>
  <conflict begin="4.0" end="5.0" ego="b" foe="c">
    <minTTC time="NA" position="NA" type="NA" value="NA" speed="NA"/>
  </conflict>
  <conflict begin="6.0" end="7.0" ego="a" foe="outside">
    <minTTC time="6.5" position="1300.0,-5.0" type="2" value="0.50" speed="10"/>
  </conflict>
</SSMLogs>
"""


def test_ssm_conflicts_are_read_once_inside_the_study_area(tmp_path):
    p = tmp_path / "ssm.xml"
    p.write_text(SSM)
    ids = {"a": 7, "b": 3, "c": 9}
    # both sides of a-b are one conflict (lower id first); a-c lies past the study area's end,
    # b-c has no TTC, and "outside" never entered the study area
    assert read_ssm(p, ids, 1200.0, 1800.0) == [(2.0, 3, 7, 1.2)]


def test_the_workzone_config_puts_its_zone_on_the_right_lane():
    cfg = tomllib.loads(zone_config("workzone", 3.5, 3))
    (z,) = cfg["alerts"]["zones"]
    xs = sorted({p[0] for p in z["polygon"]})
    assert xs == [7.0, 10.5]
    assert tomllib.loads(zone_config("stopped", 3.5, 3))["alerts"]["zones"] == []


def test_a_stopped_vehicle_stands_in_the_study_area_and_its_conflicts_name_csv_vehicles(tmp_path):
    csv = generate_one(Incident("stopped_t", "stopped", 301, TRAIN_CF, duration_s=150.0), tmp_path)
    sc = read_ngsim_raw(csv)
    # the breakdown: one vehicle stands 420 m into the study area (front bumper) for over 30 s
    stood = []
    for vid in np.unique(sc.vid):
        m = sc.vid == vid
        ys = sc.y[m]
        still = np.abs(np.diff(ys)) < 1e-3
        if still.sum() > 300:
            stood.append(float(np.median(ys[1:][still])))
    assert len(stood) == 1 and abs(stood[0] - 420.0) < 15.0, stood
    rows = (tmp_path / "stopped_t.conflicts.csv").read_text().splitlines()
    assert rows[0] == "t,ego,foe,min_ttc_s" and len(rows) > 1
    vids = set(np.unique(sc.vid).tolist())
    for line in rows[1:]:
        t, a, b, ttc = line.split(",")
        assert int(a) < int(b) and {int(a), int(b)} <= vids
        assert 0.0 <= float(ttc) <= 3.0 and 0.0 < float(t) <= sc.t.max()
        # at the conflict's time both vehicles are in the recording (its times start at its first row)
        for v in (int(a), int(b)):
            ts = sc.t[sc.vid == v]
            assert ts.min() - 0.05 <= float(t) <= ts.max() + 0.05
