"""The committed parity fixture still matches the Python builder and the shipped model."""

import json

import numpy as np

from deeptrack_train.data import build_samples, to_dense
from deeptrack_train.export import run_ort
from deeptrack_train.fixture import build_idm_fixture, participants
from deeptrack_train.ngsim import read_ngsim_raw


def test_fixture_reproduces(root):
    fx = json.loads((root / "tests/fixtures/parity.json").read_text())
    sc = read_ngsim_raw(root / "tests/fixtures" / fx["scene_csv"])
    s = build_samples(sc)
    assert len(s) == fx["n_samples_in_scene"]
    assert participants(sc) == fx["participants"]
    key = {(int(v), round(float(t), 6)): i for i, (v, t) in enumerate(zip(s.vid, s.t0, strict=True))}
    idx = [key[(int(p["id"]), round(p["t0"], 6))] for p in fx["pairs"]]
    sub = s.take(np.array(idx))
    ego, nbr, mask = to_dense(sub)
    for k, p in enumerate(fx["pairs"]):
        np.testing.assert_allclose(ego[k], p["ego_hist"], atol=1e-4)
        assert sorted(int(x) for x in p["nbr"]) == list(np.flatnonzero(mask[k]))
        for sl, h in p["nbr"].items():
            np.testing.assert_allclose(nbr[k, int(sl)], h, atol=1e-4)
    pred = run_ort(root / "models/deeptrack.onnx", ego, nbr, mask)
    np.testing.assert_allclose(pred, [p["pred"] for p in fx["pairs"]], atol=1e-4)


def test_idm_fixture_reproduces(root, tmp_path):
    fx = json.loads((root / "tests/fixtures/idm.json").read_text())
    again = build_idm_fixture(root / "tests/fixtures" / fx["scene_csv"], tmp_path / "idm.json")
    assert [(p["id"], p["tick"], p["leader"]) for p in again["pairs"]] == [
        (p["id"], p["tick"], p["leader"]) for p in fx["pairs"]
    ]
    np.testing.assert_allclose([p["idm"] for p in again["pairs"]], [p["idm"] for p in fx["pairs"]], atol=1e-5)
    # most pairs follow a leader, and IDM then departs from constant velocity
    assert sum(p["leader"] for p in fx["pairs"]) >= 50
