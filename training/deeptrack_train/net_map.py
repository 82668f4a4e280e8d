"""A site map from a SUMO network: the daemon's GeoJSON (docs in README, "Set up a new site").

Each carriageway is a chain of edges in the direction of travel. Its reference line is the left
edge of each edge's leftmost lane (the lane's shape moved half its width to the left), joined across
the junctions; its lanes are counted from the left (SUMO counts from the right), and a lane that
only some of the edges have (an acceleration or deceleration lane) exists on `stretches`: from where
its lane shape starts to where it ends, projected on the reference line. A stretch is `on_ramp`
where an edge off the chain feeds it, `off_ramp` where it leads off the chain, `auxiliary` otherwise.
Coordinates are the network's x/y (the site frame of a replay of its FCD, `deeptrack replay`). An
OpenDRIVE `.xodr` map is read through SUMO's own importer (netconvert): its roads become edges
named `-<road id>` (lanes along the road's reference line) and `<road id>` (against it).

    python -m deeptrack_train.net_map site.net.xml \
        --carriageway eastbound=e_up,e_acc,e_mid,e_dec,e_out --carriageway westbound=w_a,w_b
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .sumo_scenes import sumo_binary


@dataclass
class Lane:
    id: str
    index: int
    width: float
    shape: np.ndarray


@dataclass
class Net:
    edges: dict[str, list[Lane]]  # by SUMO index, 0 = rightmost
    # (from edge, from lane index, to edge, to lane index) -> the junction's internal lane, if any
    connections: dict[tuple[str, int, str, int], Lane | None]


def read_net(path: Path) -> Net:
    root = ET.parse(path).getroot()
    edges, internal = {}, {}
    for e in root.iter("edge"):
        lanes = [
            Lane(ln.get("id"), int(ln.get("index")), float(ln.get("width", "3.2")), shape(ln.get("shape")))
            for ln in e.iter("lane")
        ]
        if e.get("function") == "internal":
            internal |= {ln.id: ln for ln in lanes}
        else:
            edges[e.get("id")] = sorted(lanes, key=lambda ln: ln.index)
    conns = {
        (c.get("from"), int(c.get("fromLane")), c.get("to"), int(c.get("toLane"))): internal.get(c.get("via", ""))
        for c in root.iter("connection")
        if not c.get("from", "").startswith(":")
    }
    return Net(edges, conns)


def read_xodr(path: Path) -> Net:
    """An OpenDRIVE map, imported by SUMO's netconvert (coordinates kept as written): each road's
    side becomes an edge, `-<road id>` for the lanes that travel along the road's reference line and
    `<road id>` for those against it."""
    with tempfile.TemporaryDirectory() as tmp:
        net = Path(tmp) / "imported.net.xml"
        subprocess.run(
            [sumo_binary("netconvert"), "--opendrive-files", str(path), "-o", str(net),
             "--opendrive.internal-shapes", "true", "--offset.disable-normalization", "true",
             "--no-warnings", "true"],
            check=True, capture_output=True,
        )  # fmt: skip
        return read_net(net)


def read_any(path: Path) -> Net:
    return read_xodr(path) if path.suffix == ".xodr" else read_net(path)


def shape(text: str) -> np.ndarray:
    return np.array([[float(v) for v in p.split(",")[:2]] for p in text.split()])


def offset_left(pts: np.ndarray, d: float) -> np.ndarray:
    """The polyline moved `d` to the left of its direction (mitred corners)."""
    seg = np.diff(pts, axis=0)
    unit = seg / np.hypot(seg[:, 0], seg[:, 1])[:, None]
    left = np.stack([-unit[:, 1], unit[:, 0]], axis=1)
    normals = np.vstack([left[:1], left[:-1] + left[1:], left[-1:]])
    normals[1:-1] /= np.maximum((normals[1:-1] * left[:-1]).sum(1), 0.1)[:, None]
    return pts + d * normals


def reference_line(net: Net, chain: list[str]) -> np.ndarray:
    """The carriageway's left edge along the chain, through each junction along the internal lane
    that joins the leftmost lanes (where the network has one); vertices closer than 1 cm merged."""
    out: list[np.ndarray] = []
    for k, e in enumerate(chain):
        top = net.edges[e][-1]
        pieces = [top]
        if k + 1 < len(chain):
            nxt = net.edges[chain[k + 1]][-1]
            via = net.connections.get((e, top.index, chain[k + 1], nxt.index))
            pieces += [via] if via is not None and len(via.shape) > 1 else []
        for ln in pieces:
            for p in offset_left(ln.shape, ln.width / 2):
                if not out or np.hypot(*(p - out[-1])) > 0.01:
                    out.append(p)
    return thinned(without_folds(np.array(out)))


def thinned(line: np.ndarray, min_gap_m: float = 2.0) -> np.ndarray:
    """Vertices at least `min_gap_m` apart (the ends kept): a junction's lane shapes bend within
    centimetres, and a bend that tight folds the carriageway's right edge, which the daemon refuses."""
    keep = [line[0]]
    for p in line[1:-1]:
        if np.hypot(*(p - keep[-1])) >= min_gap_m:
            keep.append(p)
    if np.hypot(*(line[-1] - keep[-1])) < min_gap_m and len(keep) > 1:
        keep.pop()
    return np.array(keep + [line[-1]])


def without_folds(line: np.ndarray, max_turn_deg: float = 45.0) -> np.ndarray:
    """Drops the vertices where the line turns sharper than `max_turn_deg`: where a lane's shape
    overlaps the next one's at a junction, the joined line steps back a few centimetres."""
    while len(line) > 2:
        seg = np.diff(line, axis=0)
        turn = np.degrees(np.abs(np.angle(np.exp(1j * np.diff(np.arctan2(seg[:, 1], seg[:, 0]))))))
        if turn.max() <= max_turn_deg:
            break
        line = np.delete(line, int(turn.argmax()) + 1, axis=0)
    return line


def foot(line: np.ndarray, p) -> tuple[float, float]:
    """Arc length along the polyline `line` of the point nearest `p`, and the distance to it: the
    one projection rule of the Python side (the daemon's is `src/site/line.rs`)."""
    p = np.asarray(p, dtype=float)
    seg = np.diff(line, axis=0)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))])
    t = np.clip(((p - line[:-1]) * seg).sum(1) / (seg**2).sum(1), 0.0, 1.0)
    dist = np.hypot(*(line[:-1] + seg * t[:, None] - p).T)
    k = int(np.argmin(dist))
    return float(cum[k] + t[k] * np.hypot(*seg[k])), float(dist[k])


def project(line: np.ndarray, p) -> float:
    """Arc length along `line` of the point nearest `p`."""
    return foot(line, p)[0]


def lanes(net: Net, chain: list[str], line: np.ndarray) -> list[dict]:
    """The carriageway's lanes, left to right; lanes not every edge has get their stretches."""
    counts = [len(net.edges[e]) for e in chain]
    out = []
    for k in range(1, max(counts) + 1):  # k = 1: the leftmost lane
        on = [len(net.edges[e]) >= k for e in chain]
        present = [net.edges[e] for e, o in zip(chain, on, strict=True) if o]
        width = float(np.median([ls[len(ls) - k].width for ls in present]))
        lane = {"width_m": round(width, 3)}
        if not all(on):
            lane["stretches"] = stretches(net, chain, line, k, on)
        out.append(lane)
    return out


def stretches(net: Net, chain: list[str], line: np.ndarray, k: int, on: list[bool]) -> list[dict]:
    runs, start = [], None
    for i, o in enumerate(on + [False]):
        if o and start is None:
            start = i
        if not o and start is not None:
            runs.append((start, i - 1))
            start = None
    out = []
    for a, b in runs:
        first = net.edges[chain[a]][len(net.edges[chain[a]]) - k]
        last = net.edges[chain[b]][len(net.edges[chain[b]]) - k]
        fed = any(t == chain[a] and tl == first.index and f not in chain for f, _, t, tl in net.connections)
        leads = any(f == chain[b] and fl == last.index and t not in chain for f, fl, t, _ in net.connections)
        kind = "on_ramp" if fed else "off_ramp" if leads else "auxiliary"
        s0, s1 = project(line, first.shape[0]), project(line, last.shape[-1])
        out.append({"from_s": round(s0, 2), "to_s": round(s1, 2), "kind": kind})
    return out


def site_map(net: Net, carriageways: dict[str, list[str]]) -> dict:
    features = []
    for name, chain in carriageways.items():
        missing = [e for e in chain if e not in net.edges]
        if missing:
            known = ", ".join(sorted(net.edges)[:40])
            raise ValueError(f"carriageway {name}: no edge {', '.join(missing)} in the network (it has {known})")
        line = reference_line(net, chain)
        features.append({
            "type": "Feature",
            "properties": {"carriageway": name, "lanes": lanes(net, chain, line)},
            "geometry": {"type": "LineString", "coordinates": [[round(x, 3), round(y, 3)] for x, y in line]},
        })  # fmt: skip
    return {"type": "FeatureCollection", "features": features}


def parse_carriageway(text: str) -> tuple[str, list[str]]:
    name, _, edges = text.partition("=")
    if not name or not edges:
        raise argparse.ArgumentTypeError(f"{text!r}: write NAME=EDGE,EDGE,...")
    return name, edges.split(",")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("net", type=Path, help="SUMO .net.xml, or OpenDRIVE .xodr (imported by netconvert)")
    ap.add_argument("--carriageway", type=parse_carriageway, action="append", required=True,
                    help="NAME=EDGE,EDGE,... in the direction of travel (once per carriageway)")  # fmt: skip
    ap.add_argument("--out", type=Path, help="GeoJSON file (default: standard output)")
    a = ap.parse_args(argv)
    text = json.dumps(site_map(read_any(a.net), dict(a.carriageway))) + "\n"
    if a.out:
        a.out.write_text(text)
    else:
        sys.stdout.write(text)


if __name__ == "__main__":
    main()
