#!/usr/bin/env python3
"""Writes deploy/site/map.geojson: the example site of the README's "set up a new site".

A two-direction freeway in the site's local frame (metres; origin and rotation in
deploy/site/config.toml): 400 m straight east, a 60 degree left-hand curve of radius 500 m, 400 m
straight. Eastbound has three lanes and a fourth, auxiliary lane on two stretches: an on-ramp's
acceleration lane (s 150-450 m) and an off-ramp's deceleration lane (s 1100-1350 m); westbound
has three lanes. Each carriageway's reference line is
its left edge in its direction of travel; the two left edges face each other across a 4 m median.
Vertices every 25 m on the straights and every degree on the curve.
"""

import json
import math
import sys
from pathlib import Path

RADIUS_M = 500.0
CURVE_DEG = 60.0
STRAIGHT_M = 400.0
MEDIAN_M = 4.0
LANE_M = 3.66


def centre_line():
    """Points and unit directions of the eastbound left edge."""
    pts = [(x, 0.0) for x in range(0, int(STRAIGHT_M), 25)]
    dirs = [(1.0, 0.0)] * len(pts)
    cx, cy = STRAIGHT_M, RADIUS_M  # centre of the left-hand curve
    for k in range(int(CURVE_DEG) + 1):
        a = math.radians(k)
        pts.append((cx + RADIUS_M * math.sin(a), cy - RADIUS_M * math.cos(a)))
        dirs.append((math.cos(a), math.sin(a)))
    a = math.radians(CURVE_DEG)
    ex, ey = pts[-1]
    for s in range(25, int(STRAIGHT_M) + 1, 25):
        pts.append((ex + s * math.cos(a), ey + s * math.sin(a)))
        dirs.append((math.cos(a), math.sin(a)))
    return pts, dirs


def feature(name, pts, lanes):
    return {
        "type": "Feature",
        "properties": {"carriageway": name, "lanes": lanes},
        "geometry": {
            "type": "LineString",
            "coordinates": [[round(x, 3), round(y, 3)] for x, y in pts],
        },
    }


def main(out):
    pts, dirs = centre_line()
    # westbound's left edge: the median's other side (to the left of eastbound), reversed
    west = [(x - MEDIAN_M * dy, y + MEDIAN_M * dx) for (x, y), (dx, dy) in zip(pts, dirs)][::-1]
    main_lanes = [{"width_m": LANE_M} for _ in range(3)]
    ramps = [
        {"from_s": 150, "to_s": 450, "kind": "on_ramp"},
        {"from_s": 1100, "to_s": 1350, "kind": "off_ramp"},
    ]
    east_lanes = main_lanes + [{"width_m": LANE_M, "stretches": ramps}]
    fc = {
        "type": "FeatureCollection",
        "features": [
            feature("eastbound", pts, east_lanes),
            feature("westbound", west, main_lanes),
        ],
    }
    Path(out).write_text(json.dumps(fc, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "deploy/site/map.geojson")
