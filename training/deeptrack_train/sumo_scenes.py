"""Freeway scenes from Eclipse SUMO, written in NGSIM's 18-column format.

The network resembles NGSIM US-101 / I-80 (see `build_network`): 2.5 km of 5-lane upstream road, an
on-ramp feeding an auxiliary lane through a 640 m study section, an off-ramp at its end, and a lane drop
600 m downstream as bottleneck, so congestion forms there and spills back through the section.

Each run draws its own vehicle types (car and truck parameters), demand level and lane-change duration
from a seeded RNG. Demand rises from free flow to above the bottleneck's capacity and falls again, so a
run holds free-flow, transition and stop-and-go traffic. SUMO writes FCD at 0.1 s for the study section
only; we convert it to NGSIM columns in feet (Lane_ID 1 = leftmost, 6 = auxiliary lane).

    python -m deeptrack_train.sumo_scenes --runs 4 --out data/sumo
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .ngsim import FT_PER_M, NGSIM_COLUMNS

LANE_W = 3.66  # m, NGSIM US-101 lane width
SECTION_LEN = 640.0  # m
UPSTREAM_LEN = 2500.0  # m
DOWNSTREAM_LEN = 600.0  # m, section end -> lane drop
DROP_LEN = 800.0  # m of 4-lane road after the drop
SECTION_EDGE = "section"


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
class RunConfig:
    seed: int
    duration_s: float = 1500.0
    demand_scale: float = 1.0  # multiplies the peak main-line demand
    lc_duration_s: float = 4.0
    step_s: float = 0.1


def _write(path: Path, text: str) -> None:
    path.write_text(text)


def build_network(work: Path) -> Path:
    """Writes nodes/edges/connections and runs netconvert; returns the .net.xml path."""
    x1 = UPSTREAM_LEN
    x2 = x1 + SECTION_LEN
    x3 = x2 + DOWNSTREAM_LEN
    x4 = x3 + DROP_LEN
    _write(
        work / "net.nod.xml",
        f"""<nodes>
  <node id="n0" x="0" y="0"/>
  <node id="n1" x="{x1}" y="0"/>
  <node id="n2" x="{x2}" y="0"/>
  <node id="n3" x="{x3}" y="0"/>
  <node id="n4" x="{x4}" y="0"/>
  <node id="r0" x="{x1 - 400}" y="-60"/>
  <node id="f1" x="{x2 + 350}" y="-70"/>
</nodes>
""",
    )
    # spreadType="right": the edge line is the left road edge, lanes lie to its right, so the left edge
    # of every main-line edge is y = 0 and NGSIM Local_X = -y.
    _write(
        work / "net.edg.xml",
        f"""<edges>
  <edge id="up" from="n0" to="n1" numLanes="5" speed="29.0" width="{LANE_W}" spreadType="right"/>
  <edge id="{SECTION_EDGE}" from="n1" to="n2" numLanes="6" speed="29.0" width="{LANE_W}"
        spreadType="right"/>
  <edge id="down" from="n2" to="n3" numLanes="5" speed="29.0" width="{LANE_W}" spreadType="right"/>
  <edge id="drop" from="n3" to="n4" numLanes="3" speed="22.0" width="{LANE_W}" spreadType="right"/>
  <edge id="onramp" from="r0" to="n1" numLanes="1" speed="20.0" width="{LANE_W}"/>
  <edge id="offramp" from="n2" to="f1" numLanes="1" speed="20.0" width="{LANE_W}"/>
</edges>
""",
    )
    conns = ['  <connection from="onramp" to="section" fromLane="0" toLane="0"/>']
    conns += [f'  <connection from="up" to="section" fromLane="{i}" toLane="{i + 1}"/>' for i in range(5)]
    conns += ['  <connection from="section" to="offramp" fromLane="0" toLane="0"/>']
    conns += ['  <connection from="section" to="offramp" fromLane="1" toLane="0"/>']
    conns += [f'  <connection from="section" to="down" fromLane="{i + 1}" toLane="{i}"/>' for i in range(5)]
    # lane drop 5 -> 3: the two outer lanes on each side merge
    drop = {0: 0, 1: 0, 2: 1, 3: 2, 4: 2}
    conns += [f'  <connection from="down" to="drop" fromLane="{a}" toLane="{b}"/>' for a, b in drop.items()]
    _write(work / "net.con.xml", "<connections>\n" + "\n".join(conns) + "\n</connections>\n")
    net = work / "freeway.net.xml"
    subprocess.run(
        [
            sumo_binary("netconvert"),
            "-n", str(work / "net.nod.xml"),
            "-e", str(work / "net.edg.xml"),
            "-x", str(work / "net.con.xml"),
            "-o", str(net),
            "--no-turnarounds", "true",
            "--offset.disable-normalization", "true",
            "--no-warnings", "true",
        ],
        check=True,
        capture_output=True,
    )
    return net


def _vtypes(rng: np.random.Generator, lc_duration: float) -> str:
    """A distribution of heterogeneous cars and trucks, parameters drawn per type."""
    lines = ['  <vTypeDistribution id="mix">']
    n_car, n_truck = 8, 3
    for i in range(n_car + n_truck):
        truck = i >= n_car
        if truck:
            length = rng.uniform(9.0, 16.0)
            accel, decel = rng.uniform(0.8, 1.4), rng.uniform(3.0, 4.0)
            tau, sigma = rng.uniform(1.4, 2.0), rng.uniform(0.2, 0.5)
            sf, maxspeed = rng.uniform(0.82, 0.95), 27.0
            prob = 0.08 / n_truck
            vclass, shape = "truck", "truck"
        else:
            length = rng.uniform(4.0, 5.6)
            accel, decel = rng.uniform(2.0, 3.2), rng.uniform(4.0, 5.5)
            tau, sigma = rng.uniform(0.8, 1.5), rng.uniform(0.2, 0.6)
            sf, maxspeed = rng.uniform(0.92, 1.18), 40.0
            prob = 0.92 / n_car
            vclass, shape = "passenger", "passenger"
        lines.append(
            f'    <vType id="t{i}" vClass="{vclass}" guiShape="{shape}" length="{length:.2f}" '
            f'minGap="{rng.uniform(1.5, 3.0):.2f}" accel="{accel:.2f}" decel="{decel:.2f}" '
            f'emergencyDecel="{decel + 3:.2f}" tau="{tau:.2f}" sigma="{sigma:.2f}" '
            f'speedFactor="{sf:.3f}" speedDev="0.08" maxSpeed="{maxspeed}" '
            f'lcStrategic="{rng.uniform(0.5, 2.0):.2f}" lcCooperative="{rng.uniform(0.5, 1.0):.2f}" '
            f'lcSpeedGain="{rng.uniform(0.5, 2.5):.2f}" lcKeepRight="{rng.uniform(0.2, 1.5):.2f}" '
            f'lcAssertive="{rng.uniform(1.0, 2.0):.2f}" lcImpatience="{rng.uniform(0.0, 0.6):.2f}" '
            f'lcMaxSpeedLatStanding="0" '
            f'maneuverDuration="{lc_duration:.1f}" probability="{prob:.4f}"/>'
        )
    lines.append("  </vTypeDistribution>")
    return "\n".join(lines)


def _demand(cfg: RunConfig, rng: np.random.Generator) -> str:
    """Flows whose rate rises from free flow past the bottleneck capacity and falls again."""
    routes = [
        '  <route id="main" edges="up section down drop"/>',
        '  <route id="main_exit" edges="up section offramp"/>',
        '  <route id="ramp" edges="onramp section down drop"/>',
        '  <route id="ramp_exit" edges="onramp section offramp"/>',
    ]
    n_int = 10
    dt = cfg.duration_s / n_int
    peak = 7000.0 * cfg.demand_scale  # veh/h on the main line at the peak (3-lane drop ~ 5500)
    out = []
    for k in range(n_int):
        phase = (k + 0.5) / n_int
        shape = 0.35 + 0.65 * np.sin(np.pi * phase) ** 1.5  # free flow -> peak -> free flow
        main = peak * shape * rng.uniform(0.93, 1.07)
        ramp = 700.0 * shape * rng.uniform(0.8, 1.2)
        b, e = k * dt, (k + 1) * dt
        for rid, rate in (
            ("main", main * 0.9),
            ("main_exit", main * 0.1),
            ("ramp", ramp * 0.75),
            ("ramp_exit", ramp * 0.25),
        ):
            out.append(
                f'  <flow id="{rid}_{k}" route="{rid}" type="mix" begin="{b:.1f}" end="{e:.1f}" '
                f'vehsPerHour="{rate:.1f}" departLane="best" departSpeed="max" departPos="base"/>'
            )
    return "<routes>\n" + _vtypes(rng, cfg.lc_duration_s) + "\n" + "\n".join(routes + out) + "\n</routes>\n"


def run_sumo(cfg: RunConfig, work: Path, net: Path) -> Path:
    rng = np.random.default_rng(cfg.seed)
    rou = work / f"run{cfg.seed}.rou.xml"
    _write(rou, _demand(cfg, rng))
    _write(work / "section.edges", f"edge:{SECTION_EDGE}\n")
    fcd = work / f"run{cfg.seed}.fcd.xml"
    cmd = [
        sumo_binary("sumo"),
        "-n", str(net),
        "-r", str(rou),
        "--step-length", f"{cfg.step_s}",
        "--begin", "0",
        "--end", f"{cfg.duration_s}",
        "--seed", str(cfg.seed),
        "--lanechange.duration", f"{cfg.lc_duration_s}",
        "--fcd-output", str(fcd),
        "--fcd-output.filter-edges.input-file", str(work / "section.edges"),
        "--fcd-output.attributes", "x,y,speed,lane,odometer",
        "--no-step-log", "true",
        "--no-warnings", "true",
        "--time-to-teleport", "600",
        "--collision.action", "warn",
        "--default.action-step-length", "0.1",
    ]
    subprocess.run(cmd, check=True, capture_output=True)
    return fcd


def _vehicle_lengths(rou: Path) -> dict[str, tuple[float, int]]:
    """vType id -> (length m, NGSIM v_Class: 2 auto, 3 truck)."""
    out = {}
    for vt in ET.parse(rou).getroot().iter("vType"):
        out[vt.get("id")] = (float(vt.get("length")), 3 if vt.get("vClass") == "truck" else 2)
    return out


def fcd_to_ngsim(fcd: Path, rou: Path, out_csv: Path, section_x0: float = UPSTREAM_LEN) -> int:
    """Converts SUMO FCD (section edge only) to NGSIM's 18 columns in feet; returns the row count.

    Local_Y = x - section start (along travel), Local_X = -y (lateral from the left edge, since the
    network is built with spreadType=right and the left edge at y = 0). Lane_ID from SUMO's lane index:
    6 lanes on the section, index 0 = rightmost = auxiliary lane = Lane_ID 6.
    """
    types = _vehicle_lengths(rou)
    ids: dict[str, int] = {}
    rows = []
    t_prev = None
    for _ev, el in ET.iterparse(fcd, events=("end",)):
        if el.tag != "timestep":
            continue
        t = float(el.get("time"))
        t_prev = t
        frame = int(round(t * 10))
        for v in el.iter("vehicle"):
            vid = v.get("id")
            num = ids.setdefault(vid, len(ids) + 1)
            lane = v.get("lane", "")
            if not lane.startswith(SECTION_EDGE + "_"):
                continue
            lane_idx = int(lane.rsplit("_", 1)[1])
            vtype = v.get("type")
            length, vclass = types.get(vtype, (4.5, 2))
            rows.append(
                (
                    num,
                    frame,
                    float(v.get("x")) - section_x0,
                    -float(v.get("y")),
                    float(v.get("speed")),
                    6 - lane_idx,
                    length,
                    vclass,
                    t,
                )
            )
        el.clear()
    del t_prev
    if not rows:
        raise RuntimeError(f"no vehicles on the study section in {fcd}")
    a = np.array(rows, dtype=np.float64)
    return write_ngsim(a, out_csv)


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
    gtime = (1118846980000 + np.round(t * 1000)).astype(np.int64)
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


def generate(n_runs: int, out: Path, duration_s: float, first_seed: int = 1) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    work = out / "sumo_work"
    work.mkdir(exist_ok=True)
    net = build_network(work)
    paths = []
    for k in range(n_runs):
        seed = first_seed + k
        rng = np.random.default_rng(10_000 + seed)
        cfg = RunConfig(
            seed=seed,
            duration_s=duration_s,
            demand_scale=float(rng.uniform(0.95, 1.2)),
            lc_duration_s=float(rng.uniform(3.0, 6.0)),
        )
        csv = out / f"sumo_run{seed:03d}.csv"
        print(f"[sumo] run {seed}: {asdict(cfg)}", flush=True)
        fcd = run_sumo(cfg, work, net)
        n = fcd_to_ngsim(fcd, work / f"run{seed}.rou.xml", csv)
        (out / f"sumo_run{seed:03d}.json").write_text(json.dumps(asdict(cfg), indent=1))
        os.remove(fcd)
        print(f"[sumo] run {seed}: {n} rows -> {csv}", flush=True)
        paths.append(csv)
    return paths


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=4)
    p.add_argument("--out", type=Path, default=Path("training/data/sumo"))
    p.add_argument("--duration-s", type=float, default=1500.0)
    p.add_argument("--first-seed", type=int, default=1)
    a = p.parse_args(argv)
    generate(a.runs, a.out, a.duration_s, a.first_seed)


if __name__ == "__main__":
    sys.exit(main())
