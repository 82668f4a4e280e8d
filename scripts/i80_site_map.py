#!/usr/bin/env python3
"""Writes tests/fixtures/i80-site.geojson: a site map of NGSIM's I-80 section in its own
state-plane grid (Global_X/Global_Y, feet, written in metres as the site's local frame).

The map is drawn the way a site engineer would draw it from a survey: the carriageway's left edge
(NGSIM's Local_X = 0) and its lanes. NGSIM gives each sample in both frames, so the left edge is the
least-squares map from (Local_X, Local_Y) to (Global_X, Global_Y), quadratic along the road, over the
I-80 first minute in ../shared (CC BY-SA, see its README), evaluated at Local_X = 0 every 10 m of
Local_Y from 0 to 330 m. Lanes: the daemon's default eight lanes of 3.66 m (config::ngsim_lane_edges).

It prints how well the columns agree: in this file Local_X/Local_Y were smoothed by its author
and Global_X/Global_Y were not, so they differ by white noise, not by a map error.

Run with the training venv: training/.venv/bin/python scripts/i80_site_map.py
"""

import json
import sys
from pathlib import Path

import numpy as np

FT = 0.3048
SRC = "../shared/data/ngsim-real/i80-1600-first-minute/" \
    "smoothed_trajectories-0400-0415_deli_downsampled_by_4_0-1mins_no_overlap.csv"


def design(lx, ly):
    along = np.stack([ly**k for k in range(3)], axis=1)
    return np.concatenate([along, lx[:, None] * along], axis=1)


def fit_report(d, rx, ry):
    """How Global_X/Y relate to Local_X/Y in the file: the fit's residual (rms, and its lag-1
    autocorrelation along each vehicle: ~0 is white noise, not a map error), and which columns sit
    on NGSIM's raw 0.001 ft grid (the raw ones) and which do not (the ones its author smoothed)."""
    ids, t = d[:, 0], d[:, 3]
    r = np.stack([rx, ry], axis=1)
    lag = []
    for v in np.unique(ids):
        e = r[ids == v][np.argsort(t[ids == v])]
        if len(e) > 3:
            lag.append((e[1:] * e[:-1]).sum(1).mean() / (e * e).sum(1).mean())
    on_grid = {name: float(np.mean(np.abs(d[:, k] * 1000 - np.round(d[:, k] * 1000)) < 1e-3))
               for name, k in (("Local_X", 4), ("Local_Y", 5), ("Global_X", 6), ("Global_Y", 7))}
    print(f"fit residual {np.sqrt(np.mean(rx**2 + ry**2)):.3f} m rms over {len(d)} samples, "
          f"lag-1 autocorrelation {np.mean(lag):+.2f}; share on the raw 0.001 ft grid: "
          + ", ".join(f"{k} {v:.2f}" for k, v in on_grid.items()))


def main(src, out):
    d = np.loadtxt(src, delimiter=",")
    lx, ly, gx, gy = (d[:, k] * FT for k in (4, 5, 6, 7))
    a = design(lx, ly)
    cx = np.linalg.lstsq(a, gx, rcond=None)[0]
    cy = np.linalg.lstsq(a, gy, rcond=None)[0]
    fit_report(d, gx - a @ cx, gy - a @ cy)
    ys = np.arange(0.0, 330.0 + 1e-9, 10.0)
    edge = design(np.zeros_like(ys), ys)
    coords = [[round(float(x), 4), round(float(y), 4)] for x, y in zip(edge @ cx, edge @ cy)]
    fc = {
        "type": "FeatureCollection",
        "features": [{
            "type": "Feature",
            "properties": {
                "carriageway": "i80-eastbound",
                "lanes": [{"width_m": 3.66} for _ in range(8)],
            },
            "geometry": {"type": "LineString", "coordinates": coords},
        }],
    }
    Path(out).write_text(json.dumps(fc) + "\n")


if __name__ == "__main__":
    main(SRC, sys.argv[1] if len(sys.argv) > 1 else "tests/fixtures/i80-site.geojson")
