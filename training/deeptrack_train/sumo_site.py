"""A curved two-direction SUMO freeway in world coordinates: the map-matching acceptance site.

Eastbound: 300 m straight, a 60 degree left-hand curve of radius 500 m, 400 m straight; an on-ramp
feeds an acceleration lane on the first 250 m of the curve, a deceleration lane leads to an off-ramp
on the last straight. Westbound runs the same path the other way, 4 m across the median. Every edge
is built with spreadType="right", so its shape is the carriageway's left edge: the site map
(`site.geojson`, metres, the site frame = SUMO's x/y) is that path, with the auxiliary lane on its
two stretches. SUMO writes FCD (x, y, angle, speed, lane, pos) at 0.1 s to `fcd.xml` (what
`deeptrack replay` reads); `fcd.csv` keeps it with
each sample's carriageway, lane (1 = leftmost) and arc length along the map (`s_sumo`: the edge's
start plus SUMO's lane position). A straight twin (`--straight`) has the same edges unbent.

    python -m deeptrack_train.sumo_site --out /tmp/site [--straight]
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import subprocess
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import net_map
from .sumo_scenes import Scenario, netconvert, sumo_binary, vtypes

RADIUS_M = 500.0
CURVE_DEG = 60.0
LANE_W = 3.6
MEDIAN_M = 4.0


@dataclass
class Piece:
    """An edge of a carriageway: its id, lanes, and the arc lengths of the path it covers."""

    id: str
    lanes: int
    s0: float
    s1: float


def path_point(s: float, straight: bool) -> tuple[float, float, float]:
    """(x, y, heading angle ccw from east) of the eastbound left edge at arc length s."""
    arc = RADIUS_M * math.radians(CURVE_DEG)
    if straight or s <= 300.0:
        return s - 300.0, 0.0, 0.0
    if s <= 300.0 + arc:
        a = (s - 300.0) / RADIUS_M
        return RADIUS_M * math.sin(a), RADIUS_M - RADIUS_M * math.cos(a), a
    a = math.radians(CURVE_DEG)
    x, y = RADIUS_M * math.sin(a), RADIUS_M - RADIUS_M * math.cos(a)
    d = s - 300.0 - arc
    return x + d * math.cos(a), y + d * math.sin(a), a


def polyline(s0: float, s1: float, straight: bool, west: bool = False) -> list[tuple[float, float]]:
    """The left edge from s0 to s1 (westbound: the median's other side, travelled backwards)."""
    n = max(2, int(math.ceil((s1 - s0) / 5.0)) + 1)
    out = []
    for s in np.linspace(s0, s1, n):
        x, y, a = path_point(float(s), straight)
        if west:
            x, y = x - MEDIAN_M * math.sin(a), y + MEDIAN_M * math.cos(a)
        out.append((x, y))
    return out[::-1] if west else out


def carriageways() -> tuple[list[Piece], list[Piece], float]:
    arc = RADIUS_M * math.radians(CURVE_DEG)
    length = 300.0 + arc + 400.0
    c = 300.0 + arc
    east = [Piece("e_up", 3, 0.0, 300.0), Piece("e_acc", 4, 300.0, 550.0), Piece("e_mid", 3, 550.0, c),
            Piece("e_dec", 4, c, c + 250.0), Piece("e_out", 3, c + 250.0, length)]  # fmt: skip
    # westbound arc lengths run from its own start (the east end)
    west = [Piece("w_a", 3, 0.0, length / 2), Piece("w_b", 3, length / 2, length)]
    return east, west, length


def build_net(work: Path, straight: bool) -> Path:
    east, west, length = carriageways()
    nodes, edges, conns = [], [], []

    def shape(pts):
        return " ".join(f"{x:.3f},{y:.3f}" for x, y in pts)

    for pre, pieces, is_west in (("e", east, False), ("w", west, True)):
        for k, p in enumerate(pieces):
            s_a, s_b = (length - p.s0, length - p.s1) if is_west else (p.s0, p.s1)
            pts = polyline(min(s_a, s_b), max(s_a, s_b), straight, is_west)
            if k == 0:
                nodes.append(f'<node id="{pre}n0" x="{pts[0][0]:.3f}" y="{pts[0][1]:.3f}"/>')
            nodes.append(f'<node id="{pre}n{k + 1}" x="{pts[-1][0]:.3f}" y="{pts[-1][1]:.3f}"/>')
            edges.append(f'<edge id="{p.id}" from="{pre}n{k}" to="{pre}n{k + 1}" numLanes="{p.lanes}" '
                         f'speed="30" width="{LANE_W}" spreadType="right" shape="{shape(pts)}"/>')  # fmt: skip
            if k + 1 < len(pieces):
                q = pieces[k + 1]
                for pos in range(min(p.lanes, q.lanes)):  # aligned from the left
                    conns.append(f'<connection from="{p.id}" to="{q.id}" fromLane="{p.lanes - 1 - pos}" '
                                 f'toLane="{q.lanes - 1 - pos}"/>')  # fmt: skip
    # ramps: the on-ramp joins e_acc's rightmost lane, the off-ramp leaves e_dec's
    x0, y0, a0 = path_point(300.0, straight)
    nodes.append(f'<node id="on0" x="{x0 - 250 * math.cos(a0) + 30 * math.sin(a0):.3f}" '
                 f'y="{y0 - 250 * math.sin(a0) - 30 * math.cos(a0) - 4 * LANE_W:.3f}"/>')  # fmt: skip
    edges.append(f'<edge id="on" from="on0" to="en1" numLanes="1" speed="22" width="{LANE_W}"/>')
    conns.append('<connection from="on" to="e_acc" fromLane="0" toLane="0"/>')
    s_end = east[3].s1
    x1, y1, a1 = path_point(s_end, straight)
    nodes.append(f'<node id="off1" x="{x1 + 250 * math.cos(a1) + 40 * math.sin(a1):.3f}" '
                 f'y="{y1 + 250 * math.sin(a1) - 40 * math.cos(a1) - 4 * LANE_W:.3f}"/>')  # fmt: skip
    edges.append(f'<edge id="off" from="en4" to="off1" numLanes="1" speed="22" width="{LANE_W}"/>')
    conns.append('<connection from="e_dec" to="off" fromLane="0" toLane="0"/>')
    (work / "n.nod.xml").write_text("<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n")
    (work / "n.edg.xml").write_text("<edges>\n" + "\n".join(edges) + "\n</edges>\n")
    (work / "n.con.xml").write_text("<connections>\n" + "\n".join(conns) + "\n</connections>\n")
    net = netconvert(work, "n", work / "site.net.xml")
    return net


def lane_shapes(net: Path) -> dict[str, list[tuple[float, float]]]:
    """Lane id -> its shape in the built network (netconvert moves lane ends: an acceleration lane
    starts well before its edge's node)."""
    return {lid: pts for lid, (pts, _) in lanes(net).items()}


def lanes(net: Path) -> dict[str, tuple[list[tuple[float, float]], float]]:
    """Lane id -> (shape, SUMO's length): SUMO's positions run along the edge's length, scaled onto
    each lane's own shape (a curve's outer lane is longer)."""
    out = {}
    for lane in ET.parse(net).getroot().iter("lane"):
        pts = [tuple(float(c) for c in p.split(",")[:2]) for p in lane.get("shape").split()]
        out[lane.get("id")] = (pts, float(lane.get("length")))
    return out


def point_on(shape: list[tuple[float, float]], length: float, pos: float) -> tuple[float, float]:
    """The point of a lane at SUMO position `pos` (scaled from SUMO's length to the shape's)."""
    pts = np.asarray(shape)
    seg = np.diff(pts, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    g = min(max(pos * cum[-1] / length, 0.0), cum[-1])
    k = min(int(np.searchsorted(cum, g, side="right")) - 1, len(seg) - 1)
    f = (g - cum[k]) / max(cum[k + 1] - cum[k], 1e-12)
    return float(pts[k, 0] + f * seg[k, 0]), float(pts[k, 1] + f * seg[k, 1])


@functools.cache
def left_edge(straight: bool, west: bool) -> np.ndarray:
    """A carriageway's left edge (its vertices)."""
    _, _, length = carriageways()
    return np.array(polyline(0.0, length, straight, west))


def arc_length(p: tuple[float, float], straight: bool, west: bool = False) -> float:
    """Arc length along a carriageway's left edge of the point nearest p."""
    return net_map.project(left_edge(straight, west), p)


def site_map(straight: bool, shapes: dict[str, list[tuple[float, float]]]) -> dict:
    east, west, length = carriageways()

    def stretch(lane: str, kind: str) -> dict:
        sh = shapes[lane]
        return {"from_s": round(arc_length(sh[0], straight), 2), "to_s": round(arc_length(sh[-1], straight), 2),
                "kind": kind}  # fmt: skip

    aux = {"width_m": LANE_W, "stretches": [stretch("e_acc_0", "on_ramp"), stretch("e_dec_0", "off_ramp")]}
    main = [{"width_m": LANE_W} for _ in range(3)]

    def feature(name, pts, lanes):
        coords = [[round(x, 3), round(y, 3)] for x, y in pts]
        return {"type": "Feature", "properties": {"carriageway": name, "lanes": lanes},
                "geometry": {"type": "LineString", "coordinates": coords}}  # fmt: skip

    return {"type": "FeatureCollection", "features": [
        feature("eastbound", polyline(0.0, length, straight), main + [aux]),
        feature("westbound", polyline(0.0, length, straight, west=True), main)]}  # fmt: skip


def demand(seed: int) -> str:
    sc = Scenario(name="site", family="site", seed=seed, lanes=3, lane_w=LANE_W, speed=30.0,
                  cf_models=["Krauss", "IDM"], demand_per_lane=500.0, ramp_flow=400.0, exit_share=0.15,
                  lc_duration_s=2.0)  # fmt: skip
    rng = np.random.default_rng(seed)
    routes = {
        "east": "e_up e_acc e_mid e_dec e_out", "ramp": "on e_acc e_mid e_dec e_out",
        "exit": "e_up e_acc e_mid e_dec off", "west": "w_a w_b",
    }  # fmt: skip
    rates = {"east": 1300.0, "ramp": 400.0, "exit": 250.0, "west": 1500.0}
    lines = [f'  <route id="{k}" edges="{v}"/>' for k, v in routes.items()]
    lines += [f'  <flow id="f_{k}" route="{k}" type="mix" begin="0" end="200" vehsPerHour="{r}" '
              f'departLane="best" departSpeed="max"/>' for k, r in rates.items()]  # fmt: skip
    return "<routes>\n" + vtypes(sc, rng) + "\n" + "\n".join(lines) + "\n</routes>\n"


def run(work: Path, straight: bool, seed: int = 1, duration_s: float = 200.0) -> Path:
    work.mkdir(parents=True, exist_ok=True)
    net = build_net(work, straight)
    rou = work / "site.rou.xml"
    rou.write_text(demand(seed))
    fcd = work / "fcd.xml"
    subprocess.run(
        [sumo_binary("sumo"), "-n", str(net), "-r", str(rou), "--step-length", "0.1", "--begin", "0",
         "--end", f"{duration_s}", "--seed", str(seed), "--lanechange.duration", "2.0",
         "--fcd-output", str(fcd), "--fcd-output.attributes", "x,y,angle,speed,lane,pos",
         "--no-step-log", "true", "--no-warnings", "true", "--default.action-step-length", "0.1"],
        check=True, capture_output=True,
    )  # fmt: skip
    shapes = lanes(net)
    (work / "site.geojson").write_text(json.dumps(site_map(straight, lane_shapes(net))) + "\n")
    write_csv(fcd, work / "fcd.csv", shapes, straight)
    return work / "fcd.csv"


def write_csv(fcd: Path, out: Path, shapes: dict, straight: bool) -> int:
    """FCD -> t,id,x,y,angle,speed,carriageway,lane,s_sumo for the main-line edges (not ramps or
    junctions): lane 1 = leftmost; s_sumo = the arc length on the map of the point SUMO's lane and
    position stand for (its lane's centre line, not the vehicle's reported x/y)."""
    east, west, _ = carriageways()
    pieces = {p.id: (0, p) for p in east} | {p.id: (1, p) for p in west}
    n = 0
    with out.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", "id", "x", "y", "angle", "speed", "carriageway", "lane", "s_sumo"])
        for _ev, el in ET.iterparse(fcd, events=("end",)):
            if el.tag != "timestep":
                continue
            t = el.get("time")
            for v in el.iter("vehicle"):
                edge, _, idx = v.get("lane", "").rpartition("_")
                if edge not in pieces:
                    continue
                cw, p = pieces[edge]
                shape, length = shapes[v.get("lane")]
                at = point_on(shape, length, float(v.get("pos")))
                s = arc_length(at, straight, cw == 1)
                w.writerow([t, v.get("id"), v.get("x"), v.get("y"), v.get("angle"), v.get("speed"), cw,
                            p.lanes - int(idx), f"{s:.3f}"])  # fmt: skip
                n += 1
            el.clear()
    return n


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--straight", action="store_true", help="the same edges, unbent")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--duration", type=float, default=200.0)
    a = ap.parse_args(argv)
    print(run(a.out, a.straight, a.seed, a.duration))


if __name__ == "__main__":
    main()
