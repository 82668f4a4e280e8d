"""Freeway scenarios from Eclipse SUMO, written in NGSIM's 18-column format.

A scenario is (layout family x lane count x lane width x car-following models x demand x seed). The
families (`FAMILIES`) are the freeway elements a roadside unit watches:

  * `basic`     N lanes, a speed-reduced bottleneck (sag/curve) downstream;
  * `merge`     an on-ramp feeding an acceleration lane that ends inside the study area;
  * `diverge`   a deceleration lane opening to an off-ramp;
  * `weave`     an on-ramp joined to an off-ramp by an auxiliary lane (NGSIM US-101's section);
  * `lanedrop`  the rightmost lane ends;
  * `workzone`  one lane closed over 250-400 m at a reduced speed limit;
  * `interchange` a diverge followed by a merge (cloverleaf-like): **never used in training**, it is
    the unseen-layout test family (`PLANS["test"]`).

Every vehicle type of a run (16 of them: 13 cars, 3 trucks) draws its car-following model from the
run's set and its parameters (and LC2013 lane-change parameters) from ranges. Training runs use
Krauss, IDM, W99 and ACC; the test family uses EIDM and CACC, which training never sees.

The study area is the straight stretch between the `s*` edges; its left road edge is y = 0 (edges
built with spreadType="right"), so NGSIM Local_X = -y and Lane_ID = lanes_of_edge - SUMO lane index
(1 = leftmost on every edge). SUMO writes FCD at 0.1 s for the study edges only.

    python -m deeptrack_train.sumo_scenes --plan train --out training/data/sumo/train
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .ngsim import FT_PER_M, NGSIM_COLUMNS

GTIME_ORIGIN_S = 1118846980.0  # Global_Time (s) of simulation time 0 (a US-101 morning)
UPSTREAM_LEN = 1200.0  # m of main line before the study area (traffic settles, jams can spill back)
FAMILIES = ("basic", "merge", "diverge", "weave", "lanedrop", "workzone", "interchange")
TRAIN_FAMILIES = FAMILIES[:6]
TRAIN_CF = ("Krauss", "IDM", "W99", "ACC")
TEST_CF = ("EIDM", "CACC")


def sumo_binary(name: str) -> str:
    """Path of a SUMO binary shipped by the `eclipse-sumo` wheel (falls back to PATH)."""
    try:
        import sumo  # the eclipse-sumo package

        cand = Path(sumo.SUMO_HOME) / "bin" / name
        if cand.exists():
            return str(cand)
    except ImportError:
        pass
    return name


@dataclass
class Scenario:
    """Everything that makes one run; drawn from a seed by `draw_scenario`, stored beside its CSV."""

    name: str
    family: str
    seed: int
    lanes: int
    lane_w: float
    speed: float  # m/s main-line limit
    cf_models: list[str]
    demand_per_lane: float  # veh/h/lane at the peak
    ramp_flow: float  # veh/h at the peak on an on-ramp
    exit_share: float  # of the main-line flow, to an off-ramp
    lc_duration_s: float
    duration_s: float = 900.0
    step_s: float = 0.1
    closed_lane: str = "right"  # workzone only
    zone_speed: float = 18.0  # workzone / bottleneck speed limit, m/s
    # "peak": free flow -> peak above capacity -> free flow; "jam": demand above capacity for most of
    # the run at a stronger bottleneck, so wide moving jams run upstream through the study area
    profile: str = "peak"


@dataclass
class Edge:
    """A main-line edge: `onramp` feeds its rightmost lane from a ramp at its start, `offramp` lists
    the lanes (SUMO index, 0 = rightmost) that lead to an off-ramp at its end."""

    id: str
    lanes: int
    length: float
    speed: float
    closed: int | None = None  # SUMO index of a lane closed to all traffic
    onramp: bool = False
    offramp: list[int] = field(default_factory=list)


def main_line(sc: Scenario) -> list[Edge]:
    """The main-line edges of a family; `s*` edges form the study area."""
    n, v = sc.lanes, sc.speed
    up = Edge("up", n, UPSTREAM_LEN, v)
    slow = Edge("bn", n, 500.0, sc.zone_speed)  # downstream bottleneck (sag, curve, speed limit)
    fam = sc.family
    if fam == "basic":
        mid = [Edge("s1", n, 600.0, v), Edge("down", n, 300.0, v), slow]
    elif fam == "merge":
        mid = [Edge("s1", n + 1, 250.0, v, onramp=True), Edge("s2", n, 400.0, v), Edge("down", n, 400.0, v), slow]
    elif fam == "diverge":
        mid = [Edge("s1", n, 350.0, v), Edge("s2", n + 1, 200.0, v, offramp=[0]), Edge("s3", n, 200.0, v),
               Edge("down", n, 300.0, v), slow]  # fmt: skip
    elif fam == "weave":
        mid = [Edge("s1", n + 1, 550.0, v, onramp=True, offramp=[0, 1]), Edge("s2", n, 150.0, v),
               Edge("down", n, 300.0, v), slow]  # fmt: skip
    elif fam == "lanedrop":
        mid = [Edge("s1", n, 300.0, v), Edge("s2", n - 1, 400.0, v), Edge("down", n - 1, 500.0, v)]
    elif fam == "workzone":
        k = 0 if sc.closed_lane == "right" else n - 1
        mid = [Edge("s1", n, 300.0, v), Edge("s2", n, 300.0, sc.zone_speed, closed=k), Edge("s3", n, 250.0, v),
               Edge("down", n, 400.0, v)]  # fmt: skip
    elif fam == "interchange":
        mid = [Edge("s1", n, 250.0, v), Edge("s2", n + 1, 150.0, v, offramp=[0]), Edge("s3", n, 200.0, v),
               Edge("s4", n + 1, 200.0, v, onramp=True), Edge("s5", n, 250.0, v), Edge("down", n, 300.0, v),
               slow]  # fmt: skip
    else:
        raise ValueError(f"unknown family {fam!r}")
    return [up, *mid, Edge("out", mid[-1].lanes, 300.0, v)]


def _pairs(a: Edge, b: Edge) -> list[tuple[int, int]]:
    """Lane connections a -> b, aligned from the left edge (SUMO index i <-> n-1-i from the left): a
    lane of a without a counterpart ends (a forced merge); a counterpart-less lane of b on the right is
    fed by a's rightmost lane unless an on-ramp feeds it; nothing enters or leaves a closed lane."""
    out = []
    for pa in range(a.lanes):  # position from the left
        ia, ib = a.lanes - 1 - pa, b.lanes - 1 - pa
        if ib < 0 or ia == a.closed or ib == b.closed:
            continue
        out.append((ia, ib))
    fed = {ib for _, ib in out}
    for ib in range(b.lanes):
        if ib in fed or ib == b.closed or (b.onramp and ib == 0):
            continue
        if b.lanes > a.lanes and ib < b.lanes - a.lanes:
            out.append((0 if a.closed != 0 else 1, ib))
    return out


def netconvert(work: Path, stem: str, net: Path) -> Path:
    """Runs netconvert on `stem`.nod/.edg/.con.xml in `work` (coordinates kept as written)."""
    subprocess.run(
        [sumo_binary("netconvert"), "-n", str(work / f"{stem}.nod.xml"), "-e", str(work / f"{stem}.edg.xml"),
         "-x", str(work / f"{stem}.con.xml"), "-o", str(net), "--no-turnarounds", "true",
         "--offset.disable-normalization", "true", "--no-warnings", "true"],
        check=True, capture_output=True,
    )  # fmt: skip
    return net


def build_network(sc: Scenario, work: Path) -> tuple[Path, list[Edge], dict[str, float]]:
    """Writes nodes/edges/connections and runs netconvert; returns (net, main line, edge start x)."""
    edges = main_line(sc)
    w = sc.lane_w
    nodes = ['  <node id="n0" x="0" y="0"/>']
    x, starts = 0.0, {}
    for k, e in enumerate(edges):
        starts[e.id] = x
        x += e.length
        nodes.append(f'  <node id="n{k + 1}" x="{x:.1f}" y="0"/>')
    exml, conns, ramps = [], [], []
    for k, e in enumerate(edges):
        lanes = "".join(
            f'<lane index="{e.closed}" disallow="all"/>' if e.closed is not None else ""
        )
        exml.append(f'  <edge id="{e.id}" from="n{k}" to="n{k + 1}" numLanes="{e.lanes}" speed="{e.speed:.2f}" '
                    f'width="{w:.2f}" spreadType="right">{lanes}</edge>')  # fmt: skip
        if e.onramp:
            rid = f"on_{e.id}"
            yb = -(e.lanes * w) - 50.0
            nodes.append(f'  <node id="r_{e.id}" x="{starts[e.id] - 400:.1f}" y="{yb:.1f}"/>')
            exml.append(f'  <edge id="{rid}" from="r_{e.id}" to="n{k}" numLanes="1" speed="20.0" width="{w:.2f}"/>')
            conns.append(f'  <connection from="{rid}" to="{e.id}" fromLane="0" toLane="0"/>')
            ramps.append(("on", rid, k))
        if e.offramp:
            rid = f"off_{e.id}"
            yb = -(e.lanes * w) - 60.0
            nodes.append(f'  <node id="f_{e.id}" x="{starts[e.id] + e.length + 350:.1f}" y="{yb:.1f}"/>')
            exml.append(f'  <edge id="{rid}" from="n{k + 1}" to="f_{e.id}" numLanes="1" speed="20.0" '
                        f'width="{w:.2f}"/>')  # fmt: skip
            conns += [f'  <connection from="{e.id}" to="{rid}" fromLane="{i}" toLane="0"/>' for i in e.offramp]
            ramps.append(("off", rid, k))
        if k + 1 < len(edges):
            conns += [f'  <connection from="{e.id}" to="{edges[k + 1].id}" fromLane="{a}" toLane="{b}"/>'
                      for a, b in _pairs(e, edges[k + 1])]  # fmt: skip
    (work / "net.nod.xml").write_text("<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n")
    (work / "net.edg.xml").write_text("<edges>\n" + "\n".join(exml) + "\n</edges>\n")
    (work / "net.con.xml").write_text("<connections>\n" + "\n".join(conns) + "\n</connections>\n")
    net = netconvert(work, "net", work / "freeway.net.xml")
    work.joinpath("ramps.json").write_text(json.dumps(ramps))
    return net, edges, starts


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _cf_attrs(model: str, rng: np.random.Generator, truck: bool) -> str:
    """Car-following model and its parameters, drawn per vehicle type."""
    tau = _u(rng, 1.2, 2.0) if truck else _u(rng, 0.8, 1.6)
    if model == "Krauss":
        return f'carFollowModel="Krauss" tau="{tau:.2f}" sigma="{_u(rng, 0.1, 0.6):.2f}"'
    if model in ("IDM", "EIDM"):
        return f'carFollowModel="{model}" tau="{tau:.2f}" delta="{_u(rng, 3.0, 5.0):.1f}"'
    if model == "W99":
        return (f'carFollowModel="W99" cc1="{_u(rng, 0.8, 1.6):.2f}" cc2="{_u(rng, 2.0, 6.0):.2f}" '
                f'cc8="{_u(rng, 2.5, 4.0):.2f}"')  # fmt: skip
    if model in ("ACC", "CACC"):
        return f'carFollowModel="{model}" tau="{tau:.2f}"'
    raise ValueError(f"unknown car-following model {model!r}")


def vtypes(sc: Scenario, rng: np.random.Generator) -> str:
    """16 vehicle types (13 cars, 3 trucks), each with its own car-following and LC2013 parameters."""
    lines = ['  <vTypeDistribution id="mix">']
    n_car, n_truck = 13, 3
    for i in range(n_car + n_truck):
        truck = i >= n_car
        cf = sc.cf_models[int(rng.integers(len(sc.cf_models)))]
        if truck:
            length, accel, decel = _u(rng, 9.0, 16.0), _u(rng, 0.6, 1.3), _u(rng, 2.5, 4.0)
            sf, maxspeed, prob, vclass = _u(rng, 0.82, 0.95), 27.0, 0.08 / n_truck, "truck"
        else:
            length, accel, decel = _u(rng, 4.0, 5.6), _u(rng, 1.5, 3.2), _u(rng, 3.5, 5.5)
            sf, maxspeed, prob, vclass = _u(rng, 0.9, 1.2), 40.0, 0.92 / n_car, "passenger"
        lines.append(
            f'    <vType id="t{i}" vClass="{vclass}" length="{length:.2f}" minGap="{_u(rng, 1.5, 3.0):.2f}" '
            f'accel="{accel:.2f}" decel="{decel:.2f}" emergencyDecel="{decel + 3:.2f}" {_cf_attrs(cf, rng, truck)} '
            f'speedFactor="{sf:.3f}" speedDev="{_u(rng, 0.04, 0.1):.3f}" maxSpeed="{maxspeed}" '
            f'lcStrategic="{_u(rng, 0.5, 2.0):.2f}" lcCooperative="{_u(rng, 0.5, 1.0):.2f}" '
            f'lcSpeedGain="{_u(rng, 0.5, 2.5):.2f}" lcKeepRight="{_u(rng, 0.2, 1.5):.2f}" '
            f'lcAssertive="{_u(rng, 1.0, 2.0):.2f}" lcImpatience="{_u(rng, 0.0, 0.6):.2f}" '
            f'lcMaxSpeedLatStanding="0" maneuverDuration="{sc.lc_duration_s:.1f}" probability="{prob:.4f}"/>'
        )
    lines.append("  </vTypeDistribution>")
    return "\n".join(lines)


def demand(sc: Scenario, edges: list[Edge], ramps: list, rng: np.random.Generator) -> str:
    """Flows from every origin (main line, on-ramps) to every reachable destination (end, off-ramps),
    rising from free flow past the section's capacity and falling again."""
    main_ids = [e.id for e in edges]
    origins = [("up", 0)] + [(rid, k) for kind, rid, k in ramps if kind == "on"]
    dests = [(None, len(edges))] + [(rid, k) for kind, rid, k in ramps if kind == "off"]
    routes, flows = [], []
    n_int = 9
    dt = sc.duration_s / n_int
    n_off = len(dests) - 1
    for oi, (orig, ko) in enumerate(origins):
        base = sc.demand_per_lane * sc.lanes if orig == "up" else sc.ramp_flow
        for di, (dest, kd) in enumerate(dests):
            if kd < ko:
                continue
            if dest is None:
                path = ([orig] if orig != "up" else []) + main_ids[ko:]
                share = 1.0 - sc.exit_share * n_off
            else:
                path = ([orig] if orig != "up" else []) + main_ids[ko:kd + 1] + [dest]
                share = sc.exit_share
            rid = f"r{oi}_{di}"
            routes.append(f'  <route id="{rid}" edges="{" ".join(path)}"/>')
            for k in range(n_int):
                phase = (k + 0.5) / n_int
                if sc.profile == "jam":
                    shape = 0.7 + 0.3 * np.sin(np.pi * phase) ** 0.5
                else:
                    shape = 0.45 + 0.55 * np.sin(np.pi * phase) ** 1.5
                rate = base * share * shape * _u(rng, 0.9, 1.1)
                flows.append(f'  <flow id="{rid}_{k}" route="{rid}" type="mix" begin="{k * dt:.1f}" '
                             f'end="{(k + 1) * dt:.1f}" vehsPerHour="{rate:.1f}" departLane="best" '
                             f'departSpeed="max" departPos="base"/>')  # fmt: skip
    return "<routes>\n" + vtypes(sc, rng) + "\n" + "\n".join(routes + flows) + "\n</routes>\n"


def study_edges(net: Path, edges: list[Edge]) -> dict[str, int]:
    """Study lanes' edges -> lane count: the `s*` edges and the internal edges of the junctions between
    them (a vehicle crossing a junction stays on record)."""
    study = [k for k, e in enumerate(edges) if e.id.startswith("s")]
    out = {edges[k].id: edges[k].lanes for k in study}
    inner = {f":n{k}_" for k in study[1:]}
    for el in ET.parse(net).getroot().iter("edge"):
        eid = el.get("id", "")
        if el.get("function") == "internal" and any(eid.startswith(p) for p in inner):
            out[eid] = 0  # lane from the lateral position
    return out


def study_extent(net: Path, edges: list[Edge]) -> tuple[float, float]:
    """x where the study area's lanes begin and end (netconvert pulls lane ends back from the nodes
    to fit the junctions, e.g. by ~80 m where a ramp joins)."""
    study = [e.id for e in edges if e.id.startswith("s")]
    xs: dict[str, list[float]] = {e: [] for e in study}
    for lane in ET.parse(net).getroot().iter("lane"):
        eid = lane.get("id", "").rpartition("_")[0]
        if eid in xs:
            xs[eid] += [float(p.split(",")[0]) for p in lane.get("shape").split()]
    return min(xs[study[0]]), max(xs[study[-1]])


def run_sumo(sc: Scenario, work: Path, extra_routes: str | None = None,
             extra_args: tuple[str, ...] = ()) -> tuple[Path, Path, dict[str, int], float]:  # fmt: skip
    """Runs a scenario; `extra_routes` (a routes file's text, e.g. incident vehicles) is loaded beside
    the demand, `extra_args` are added to SUMO's command line."""
    rng = np.random.default_rng(sc.seed)
    net, edges, _ = build_network(sc, work)
    ramps = json.loads((work / "ramps.json").read_text())
    rou = work / "run.rou.xml"
    rou.write_text(demand(sc, edges, ramps, rng))
    routes = str(rou)
    if extra_routes is not None:
        (work / "extra.rou.xml").write_text(extra_routes)
        routes += "," + str(work / "extra.rou.xml")
    lanes = study_edges(net, edges)
    (work / "study.edges").write_text("".join(f"edge:{e}\n" for e in lanes))
    fcd = work / "run.fcd.xml"
    cmd = [
        sumo_binary("sumo"), "-n", str(net), "-r", routes, "--step-length", f"{sc.step_s}",
        "--begin", "0", "--end", f"{sc.duration_s}", "--seed", str(sc.seed),
        "--lanechange.duration", f"{sc.lc_duration_s}", "--fcd-output", str(fcd),
        "--fcd-output.filter-edges.input-file", str(work / "study.edges"),
        "--fcd-output.attributes", "x,y,speed,lane", "--no-step-log", "true", "--no-warnings", "true",
        "--time-to-teleport", "300", "--collision.action", "warn", "--default.action-step-length", "0.1",
        *extra_args,
    ]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True)
    return fcd, rou, lanes, study_extent(net, edges)[0]


def _vehicle_lengths(rou: Path) -> dict[str, tuple[float, int]]:
    """vType id -> (length m, NGSIM v_Class: 2 auto, 3 truck)."""
    out = {}
    for vt in ET.parse(rou).getroot().iter("vType"):
        out[vt.get("id")] = (float(vt.get("length")), 3 if vt.get("vClass") == "truck" else 2)
    return out


def fcd_to_ngsim(fcd: Path, rou: Path, out_csv: Path, lanes: dict[str, int], x0: float, lane_w: float,
                 ids: dict[str, int] | None = None) -> int:  # fmt: skip
    """SUMO FCD of the study edges -> NGSIM's 18 columns in feet; returns the row count. `ids`, when
    given, receives the SUMO id -> Vehicle_ID map.

    Local_Y = x - x0 (the study area's start, along travel), Local_X = -y (lateral from the left edge).
    Lane_ID = lanes of the edge - SUMO lane index (1 = leftmost); on a junction's internal lane, the
    lane under the vehicle's lateral position.
    """
    types = _vehicle_lengths(rou)
    ids = {} if ids is None else ids
    rows = []
    for _ev, el in ET.iterparse(fcd, events=("end",)):
        if el.tag != "timestep":
            continue
        t = float(el.get("time"))
        frame = int(round(t * 10))
        for v in el.iter("vehicle"):
            lane = v.get("lane", "")
            edge, _, idx = lane.rpartition("_")
            if edge not in lanes:
                continue
            lx = -float(v.get("y"))
            lane_id = lanes[edge] - int(idx) if lanes[edge] else int(lx // lane_w) + 1
            num = ids.setdefault(v.get("id"), len(ids) + 1)
            length, vclass = types.get(v.get("type"), (4.5, 2))
            rows.append((num, frame, float(v.get("x")) - x0, lx, float(v.get("speed")), lane_id, length, vclass, t))
        el.clear()
    if not rows:
        raise RuntimeError(f"no vehicles on the study area in {fcd}")
    return write_ngsim(np.array(rows, dtype=np.float64), out_csv)


def write_ngsim(a: np.ndarray, out_csv: Path) -> int:
    """a columns: id, frame, local_y m, local_x m, speed m/s, lane, length m, class, t s."""
    order = np.lexsort((a[:, 1], a[:, 0]))
    a = a[order]
    n = len(a)
    vid, frame = a[:, 0].astype(np.int64), a[:, 1].astype(np.int64)
    ly, lx, spd = a[:, 2], a[:, 3], a[:, 4]
    lane = a[:, 5].astype(np.int64)
    length, vclass, t = a[:, 6], a[:, 7].astype(np.int64), a[:, 8]
    acc = np.zeros(n)
    same = vid[1:] == vid[:-1]
    acc[1:][same] = (spd[1:][same] - spd[:-1][same]) / 0.1
    total = np.zeros(n, dtype=np.int64)
    _, start, counts = np.unique(vid, return_index=True, return_counts=True)
    for s, c in zip(start, counts, strict=True):
        total[s : s + c] = c
    # preceding / following: same frame, same lane, nearest ahead / behind
    prec = np.zeros(n, dtype=np.int64)
    foll = np.zeros(n, dtype=np.int64)
    sp_head = np.zeros(n)
    t_head = np.full(n, 9999.99)
    key = np.lexsort((ly, lane, frame))
    fk, lk = frame[key], lane[key]
    for j in range(len(key) - 1):
        a_i, b_i = key[j], key[j + 1]
        if fk[j] == fk[j + 1] and lk[j] == lk[j + 1]:
            prec[a_i] = vid[b_i]
            foll[b_i] = vid[a_i]
            sp_head[a_i] = ly[b_i] - ly[a_i]
            if spd[a_i] > 0.1:
                t_head[a_i] = sp_head[a_i] / spd[a_i]
    gtime = (round(GTIME_ORIGIN_S * 1000) + np.round(t * 1000)).astype(np.int64)
    cols = [
        vid,
        frame,
        total,
        gtime,
        lx * FT_PER_M,
        ly * FT_PER_M,
        lx * FT_PER_M,  # Global_X: the section is straight, global = local
        ly * FT_PER_M,
        length * FT_PER_M,
        np.where(vclass == 3, 8.5, 6.0),
        vclass,
        spd * FT_PER_M,
        acc * FT_PER_M,
        lane,
        prec,
        foll,
        sp_head * FT_PER_M,
        t_head,
    ]
    fmt = ["%d", "%d", "%d", "%d"] + ["%.3f"] * 6 + ["%d", "%.3f", "%.3f", "%d", "%d", "%d", "%.3f", "%.2f"]
    with open(out_csv, "w") as f:
        f.write(",".join(NGSIM_COLUMNS) + "\n")
        np.savetxt(f, np.column_stack(cols), fmt=fmt, delimiter=",")
    return n




def draw_scenario(family: str, seed: int, cf_models: tuple[str, ...], duration_s: float,
                  jam: bool = False) -> Scenario:  # fmt: skip
    """A scenario's numbers from its seed: lanes 3-6, lane width 3.3-3.8 m, limits 24-33 m/s, demand
    from below to above capacity (`jam`: well above, at a stronger bottleneck), 1-3 car-following
    models of the allowed set."""
    rng = np.random.default_rng(1_000_003 * seed + FAMILIES.index(family))
    k = int(rng.integers(1, min(3, len(cf_models)) + 1))
    models = sorted(rng.choice(list(cf_models), size=k, replace=False).tolist())
    speed = _u(rng, 24.0, 33.0)
    sc = Scenario(
        name=f"{family}_s{seed:03d}", family=family, seed=seed, lanes=int(rng.integers(3, 7)),
        lane_w=round(_u(rng, 3.3, 3.8), 2), speed=round(speed, 2), cf_models=models,
        demand_per_lane=round(_u(rng, 1600.0, 2500.0), 0), ramp_flow=round(_u(rng, 300.0, 900.0), 0),
        exit_share=round(_u(rng, 0.06, 0.18), 3), lc_duration_s=round(_u(rng, 3.0, 6.0), 2),
        duration_s=duration_s, closed_lane="right" if rng.random() < 0.6 else "left",
        zone_speed=round(speed * _u(rng, 0.45, 0.75), 2),
    )  # fmt: skip
    if jam:
        sc.profile = "jam"
        sc.demand_per_lane = round(_u(rng, 2300.0, 3000.0), 0)
        sc.ramp_flow = round(_u(rng, 600.0, 1100.0), 0)
        sc.zone_speed = round(speed * _u(rng, 0.25, 0.45), 2)
    return sc


# Scenario split: families x seeds x car-following sets. Seeds never repeat across plans; the test plan
# is a family and car-following models that the train and val plans never use.
PLANS: dict[str, dict] = {
    "train": {"families": TRAIN_FAMILIES, "seeds": range(1, 9), "jam_seeds": range(6, 9), "cf": TRAIN_CF,
              "duration_s": 900.0},
    "val": {"families": TRAIN_FAMILIES, "seeds": range(101, 104), "jam_seeds": range(103, 104), "cf": TRAIN_CF,
            "duration_s": 600.0},
    "test": {"families": ("interchange",), "seeds": range(201, 207), "jam_seeds": range(205, 207), "cf": TEST_CF,
             "duration_s": 900.0},
}  # fmt: skip


def plan(name: str, runs_per_family: int | None = None) -> list[Scenario]:
    p = PLANS[name]
    seeds = list(p["seeds"])[:runs_per_family] if runs_per_family else list(p["seeds"])
    return [draw_scenario(f, s, p["cf"], p["duration_s"], s in p["jam_seeds"]) for f in p["families"] for s in seeds]


def generate_one(sc: Scenario, out: Path) -> Path:
    work = out / "sumo_work" / sc.name
    work.mkdir(parents=True, exist_ok=True)
    csv = out / f"{sc.name}.csv"
    if csv.exists() and (out / f"{sc.name}.json").exists():
        return csv  # made by an earlier call (the .json is written last)
    fcd, rou, lanes, x0 = run_sumo(sc, work)
    n = fcd_to_ngsim(fcd, rou, csv, lanes, x0, sc.lane_w)
    (out / f"{sc.name}.json").write_text(json.dumps(asdict(sc), indent=1))
    os.remove(fcd)
    print(f"[sumo] {sc.name}: {n} rows, {asdict(sc)}", flush=True)
    return csv


def generate(scenarios: list[Scenario], out: Path, jobs: int = 1) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    with ProcessPoolExecutor(jobs) as ex:
        return list(ex.map(generate_one, scenarios, [out] * len(scenarios)))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--plan", choices=sorted(PLANS), default="train")
    p.add_argument("--out", type=Path, default=None, help="default training/data/sumo/<plan>")
    p.add_argument("--runs-per-family", type=int, default=None, help="the first k seeds of the plan")
    p.add_argument("--duration-s", type=float, default=None, help="override the plan's run length")
    p.add_argument("--family", default=None, help="only this family")
    p.add_argument("--jobs", type=int, default=1)
    a = p.parse_args(argv)
    scs = plan(a.plan, a.runs_per_family)
    if a.family:
        scs = [s for s in scs if s.family == a.family]
    if a.duration_s:
        for s in scs:
            s.duration_s = a.duration_s
    generate(scs, a.out or Path("training/data/sumo") / a.plan, a.jobs)


if __name__ == "__main__":
    sys.exit(main())
