"""Incident scenarios from SUMO with what actually happened, to score the daemon's alerts.

Each run is the `basic` freeway family of `sumo_scenes` (3 lanes, a 600 m study area) with one kind
of incident, and SUMO's SSM device recording every conflict (time to collision below 3 s, DRAC,
PET) between vehicles:

  * `stopped`  a vehicle breaks down in a lane of the study area and stands for 120 s: the traffic
               behind it brakes and changes lanes around it;
  * `braking`  in dense traffic, vehicles brake hard (7.5 m/s²) to a 3 s stop, one every 20 s, in
               turn in each lane: sudden braking and the braking waves behind it;
  * `workzone` a zone on an open lane (a crew on the right lane the drivers were not told about):
               the vehicles that drive into it are the truth of the zone alerts;
  * `freeflow` light traffic and no incident: every alert is a false alarm there.

Writes, per run, `<name>.csv` (NGSIM's columns, as `sumo_scenes`), `<name>.conflicts.csv`
(`t,ego,foe,min_ttc_s`: each SSM conflict inside the study area at its minimum TTC, in the CSV's
vehicle ids and times from its first row, as recordings are read) and `<name>.toml` (a daemon
config with the run's zone, for the daemon and `deeptrack replay --zones-config`). The `dev` plan
is for choosing thresholds, the `holdout` plan (other seeds, car-following models never trained
on) for the figures.

    python -m deeptrack_train.sumo_incidents --plan holdout --out training/data/incidents/holdout
"""

from __future__ import annotations

import argparse
import json
import sys
import xml.etree.ElementTree as ET
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

from .ngsim import read_ngsim_raw
from .sumo_scenes import GTIME_ORIGIN_S, TEST_CF, TRAIN_CF, draw_scenario, fcd_to_ngsim, run_sumo

KINDS = ("stopped", "braking", "workzone", "freeflow")
SSM_ARGS = (
    "--device.ssm.probability", "1", "--device.ssm.measures", "TTC DRAC PET",
    "--device.ssm.thresholds", "3.0 3.0 2.0", "--device.ssm.range", "60",
    "--device.ssm.trajectories", "false",
)  # fmt: skip
STUDY_START = 0.0  # the study area begins at Local_Y = 0 (sumo_scenes)
ZONE_Y = (380.0, 520.0)  # the workzone's stretch along the study area, m


@dataclass
class Incident:
    name: str
    kind: str
    seed: int
    cf: tuple[str, ...]
    duration_s: float = 300.0


def _incident_vtype(decel: float) -> str:
    return (f'  <vType id="incident" length="4.50" minGap="2.0" accel="2.0" decel="{decel:.1f}" '
            f'emergencyDecel="{decel + 1.5:.1f}" carFollowModel="Krauss" sigma="0" speedFactor="1.0"/>')  # fmt: skip


def incident_routes(kind: str, lanes: int, duration_s: float) -> str | None:
    """The incident vehicles (their own routes file), or None."""
    if kind == "stopped":
        # stands 120 s in the middle lane, 420 m into the 600 m study edge
        vs = [f'  <vehicle id="incident_0" type="incident" route="r0_0" depart="40" departLane="{lanes // 2}" '
              f'departSpeed="max"><stop lane="s1_{lanes // 2}" endPos="420" duration="120"/></vehicle>']  # fmt: skip
        return "<routes>\n" + _incident_vtype(4.5) + "\n" + "\n".join(vs) + "\n</routes>\n"
    if kind == "braking":
        vs = []
        for k, t in enumerate(range(30, int(duration_s) - 60, 20)):
            lane = k % lanes
            vs.append(f'  <vehicle id="incident_{k}" type="incident" route="r0_0" depart="{t}" '
                      f'departLane="{lane}" departSpeed="max"><stop lane="s1_{lane}" endPos="{300 + 40 * (k % 4)}" '
                      f'duration="3"/></vehicle>')  # fmt: skip
        return "<routes>\n" + _incident_vtype(7.5) + "\n" + "\n".join(vs) + "\n</routes>\n"
    return None


def read_ssm(path: Path, ids: dict[str, int], x0: float, x1: float) -> list[tuple[float, int, int, float]]:
    """(t, ego, foe, min TTC) of each SSM conflict whose minimum TTC lies in the study area (ego the
    lower Vehicle_ID)."""
    out = []
    for c in ET.parse(path).getroot().iter("conflict"):
        m = c.find("minTTC")
        if m is None or m.get("value") in (None, "NA"):
            continue
        x = float(m.get("position").split(",")[0])
        ego, foe = c.get("ego"), c.get("foe")
        if not (x0 <= x <= x1) or ego not in ids or foe not in ids:
            continue
        a, b = sorted((ids[ego], ids[foe]))
        out.append((float(m.get("time")), a, b, float(m.get("value"))))
    return sorted(set(out))  # SSM records a conflict once from each side


def zone_config(kind: str, lane_w: float, lanes: int) -> str:
    """The daemon config of a run: the workzone's zone on the rightmost lane, else none."""
    if kind != "workzone":
        return "[alerts]\nzones = []\n"
    x0, x1 = (lanes - 1) * lane_w, lanes * lane_w
    poly = [[x0, ZONE_Y[0]], [x1, ZONE_Y[0]], [x1, ZONE_Y[1]], [x0, ZONE_Y[1]]]
    return ("[[alerts.zones]]\nname = \"right lane crew\"\nkind = \"work_zone\"\n"
            f"polygon = {json.dumps([[round(a, 3), b] for a, b in poly])}\n")  # fmt: skip


def generate_one(inc: Incident, out: Path) -> Path:
    sc = draw_scenario("basic", inc.seed, inc.cf, inc.duration_s)
    sc.name, sc.lanes, sc.profile = inc.name, 3, "peak"
    sc.demand_per_lane = {"freeflow": 700.0, "braking": 1700.0}.get(inc.kind, 1300.0)
    work = out / "sumo_work" / inc.name
    work.mkdir(parents=True, exist_ok=True)
    ssm = work / "ssm.xml"
    extra = incident_routes(inc.kind, sc.lanes, sc.duration_s)
    fcd, rou, lanes, x0 = run_sumo(sc, work, extra, (*SSM_ARGS, "--device.ssm.file", str(ssm)))
    ids: dict[str, int] = {}
    csv = out / f"{inc.name}.csv"
    n = fcd_to_ngsim(fcd, rou, csv, lanes, x0, sc.lane_w, ids)
    conflicts = read_ssm(ssm, ids, x0, x0 + 600.0)
    t_first = read_ngsim_raw(csv).t0_ms / 1000.0 - GTIME_ORIGIN_S  # recordings start at their first row
    with open(out / f"{inc.name}.conflicts.csv", "w") as f:
        f.write("t,ego,foe,min_ttc_s\n")
        f.writelines(f"{t - t_first:.1f},{a},{b},{ttc:.3f}\n" for t, a, b, ttc in conflicts)
    (out / f"{inc.name}.toml").write_text(zone_config(inc.kind, sc.lane_w, sc.lanes))
    (out / f"{inc.name}.json").write_text(json.dumps({"incident": asdict(inc), "scenario": asdict(sc)}, indent=1))
    fcd.unlink()
    print(f"[incident] {inc.name}: {n} rows, {len(conflicts)} conflicts", flush=True)
    return csv


PLANS = {"dev": (range(301, 303), TRAIN_CF), "holdout": (range(311, 314), TEST_CF)}


def plan(name: str) -> list[Incident]:
    seeds, cf = PLANS[name]
    return [Incident(f"{k}_s{s}", k, s, cf) for k in KINDS for s in seeds]


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--plan", choices=sorted(PLANS), default="holdout")
    p.add_argument("--out", type=Path, default=None, help="default training/data/incidents/<plan>")
    p.add_argument("--jobs", type=int, default=2)
    a = p.parse_args(argv)
    out = a.out or Path("training/data/incidents") / a.plan
    out.mkdir(parents=True, exist_ok=True)
    incs = plan(a.plan)
    with ProcessPoolExecutor(a.jobs) as ex:
        list(ex.map(generate_one, incs, [out] * len(incs)))


if __name__ == "__main__":
    sys.exit(main())
