"""The site map drawn from a SUMO network (`net_map`) against the map the site's generator writes
from its own geometry (`sumo_site.site_map`): the same carriageways, lanes and stretches."""

import json
import subprocess

import numpy as np
import pytest

from deeptrack_train import net_map, sumo_site
from deeptrack_train.sumo_scenes import sumo_binary

CHAINS = {"eastbound": ["e_up", "e_acc", "e_mid", "e_dec", "e_out"], "westbound": ["w_a", "w_b"]}


def assert_same_map(got: dict, want: dict, tol_m: float) -> None:
    assert [f["properties"]["carriageway"] for f in got["features"]] == ["eastbound", "westbound"]
    for g, w in zip(got["features"], want["features"], strict=True):
        gl, wl = g["properties"]["lanes"], w["properties"]["lanes"]
        assert [ln["width_m"] for ln in gl] == [ln["width_m"] for ln in wl]
        for a, b in zip(gl, wl, strict=True):
            sa, sb = a.get("stretches", []), b.get("stretches", [])
            assert [s["kind"] for s in sa] == [s["kind"] for s in sb]
            for x, y in zip(sa, sb, strict=True):
                off = max(abs(x["from_s"] - y["from_s"]), abs(x["to_s"] - y["to_s"]))
                print(f"{g['properties']['carriageway']}: stretch {x['kind']} off by {off:.3f} m")
                assert abs(x["from_s"] - y["from_s"]) < 0.5 and abs(x["to_s"] - y["to_s"]) < 0.5, (x, y)
        line, pts = np.array(w["geometry"]["coordinates"]), np.array(g["geometry"]["coordinates"])
        worst = max(net_map.foot(line, p)[1] for p in pts)
        print(f"{g['properties']['carriageway']}: reference line at most {worst:.3f} m off")
        assert worst < tol_m, f"{g['properties']['carriageway']}: {worst:.3f} m off the site's left edge"
        heading = np.degrees(np.arctan2(*np.diff(pts, axis=0).T[::-1]))
        turns = np.abs((np.diff(heading) + 180.0) % 360.0 - 180.0)
        assert turns.max() < 10.0, f"a {turns.max():.0f} degree kink"


def test_the_map_of_the_network_is_the_site_map(tmp_path):
    net = sumo_site.build_net(tmp_path, straight=False)
    got = net_map.site_map(net_map.read_net(net), CHAINS)
    assert_same_map(got, sumo_site.site_map(False, sumo_site.lane_shapes(net)), 0.3)


def test_the_network_through_opendrive_gives_the_same_map(tmp_path):
    """The site exported as OpenDRIVE by netconvert and read back through `read_xodr`: its roads
    are numbered, so each chain's edge is found where the original edge starts."""
    net = sumo_site.build_net(tmp_path, straight=False)
    xodr = tmp_path / "site.xodr"
    subprocess.run([sumo_binary("netconvert"), "-s", str(net), "--opendrive-output", str(xodr)],
                   check=True, capture_output=True)  # fmt: skip
    orig, back = net_map.read_net(net), net_map.read_xodr(xodr)
    assert len(back.edges) == len(orig.edges)

    def road_of(edge: str) -> str:
        start = orig.edges[edge][-1].shape[0]
        return min(back.edges, key=lambda k: float(np.hypot(*(back.edges[k][-1].shape[0] - start))))

    chains = {name: [road_of(e) for e in chain] for name, chain in CHAINS.items()}
    assert all(e.startswith("-") for c in chains.values() for e in c), chains
    got = net_map.site_map(back, chains)
    assert_same_map(got, sumo_site.site_map(False, sumo_site.lane_shapes(net)), 0.3)


def test_a_missing_edge_is_named(tmp_path):
    net = net_map.read_net(sumo_site.build_net(tmp_path, straight=False))
    with pytest.raises(ValueError, match="no edge e_nowhere"):
        net_map.site_map(net, {"eastbound": ["e_up", "e_nowhere"]})


def test_the_command_writes_geojson(tmp_path):
    net = sumo_site.build_net(tmp_path, straight=False)
    out = tmp_path / "map.geojson"
    net_map.main([str(net), "--carriageway", "westbound=w_a,w_b", "--out", str(out)])
    fc = json.loads(out.read_text())
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == 1
    assert fc["features"][0]["geometry"]["type"] == "LineString"
