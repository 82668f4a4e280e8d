"""The offline pipeline on small inputs: a short SUMO run in NGSIM format, and a tiny training run."""

import json

import numpy as np
import pytest

from deeptrack_train.compare import compare, markdown
from deeptrack_train.data import Samples, build_samples, split_vids
from deeptrack_train.ngsim import read_ngsim_raw
from deeptrack_train.sumo_scenes import (
    FAMILIES,
    TEST_CF,
    TRAIN_CF,
    TRAIN_FAMILIES,
    draw_scenario,
    generate_one,
    main_line,
    plan,
    study_extent,
)  # fmt: skip
from deeptrack_train.train import TrainConfig, load_ckpt, train
from helpers import scene


@pytest.mark.parametrize("family", FAMILIES)
def test_every_layout_family_gives_ngsim_rows(tmp_path, family):
    sc_cfg = draw_scenario(family, 42, TRAIN_CF if family != "interchange" else TEST_CF, duration_s=80.0)
    csv = generate_one(sc_cfg, tmp_path)
    header = csv.read_text().splitlines()[0].split(",")
    assert len(header) == 18 and header[13] == "Lane_ID"
    sc = read_ngsim_raw(csv)
    assert len(np.unique(sc.vid)) > 20
    n, w = sc_cfg.lanes, sc_cfg.lane_w
    # lanes 1..n (+1 auxiliary lane where the family has one), numbered from the left edge
    assert set(np.unique(sc.lane)) <= set(range(1, n + 2)) and sc.lane.min() == 1
    x0, x1 = study_extent(tmp_path / "sumo_work" / sc_cfg.name / "freeway.net.xml", main_line(sc_cfg))
    study = sum(e.length for e in main_line(sc_cfg) if e.id.startswith("s"))
    assert abs(x1 - x0 - study) < 150  # junctions move lane ends by tens of metres
    assert sc.y.max() <= x1 - x0 + 1.0 and sc.y.min() >= -1.0
    assert 0.0 < sc.x.min() and sc.x.max() < (n + 1) * w
    # lane ids agree with the lateral position except during lane changes
    agree = np.floor(sc.x / w).astype(int) + 1 == sc.lane
    assert agree.mean() > 0.9
    assert len(build_samples(sc, anchor_stride=5)) > 0
    # a closed lane carries no traffic inside the work zone
    if family == "workzone":
        s2 = next(e for e in main_line(sc_cfg) if e.id == "s2")
        x0 = next(e for e in main_line(sc_cfg) if e.id == "s1").length
        inside = (sc.y > x0 + 30) & (sc.y < x0 + s2.length - 5)
        closed_id = n - s2.closed  # Lane_ID of the closed SUMO lane index
        assert inside.sum() > 100 and (sc.lane[inside] == closed_id).mean() < 0.01


def test_scenario_plans_never_share_a_scenario():
    train, val, test = (plan(k) for k in ("train", "val", "test"))
    assert {s.family for s in train} == set(TRAIN_FAMILIES) and len(train) >= 5 * len(TRAIN_FAMILIES)
    assert {s.family for s in test} == {"interchange"} and "interchange" not in TRAIN_FAMILIES
    assert not {s.seed for s in train} & {s.seed for s in val}
    assert not {m for s in train + val for m in s.cf_models} & {m for s in test for m in s.cf_models}
    # drawn per scenario, within the documented ranges
    assert {s.lanes for s in train} >= {3, 4, 5, 6}
    assert all(3.3 <= s.lane_w <= 3.8 and 3.0 <= s.lc_duration_s <= 6.0 for s in train + val + test)


def test_tiny_training_run_learns(tmp_path):
    rng = np.random.default_rng(0)
    tracks = {k: (1.83 + 3.66 * (k % 3), 20.0 * (k // 3), float(rng.uniform(10, 25)), 1 + k % 3) for k in range(30)}
    sc = scene(tracks, t1=20.0)
    sp = split_vids(sc.vid)
    for name, ids in sp.items():
        build_samples(sc, anchor_stride=1, vids=ids).save(tmp_path / f"{name}.npz")
    cfg = TrainConfig(model="deeptrack", data=str(tmp_path), out=str(tmp_path / "run"), epochs_mse=3,
                      epochs_nll=1, batch=32, lr=3e-3, max_val=500, patience=5, bn_recal_batches=3,
                      nbr_frame="ego", residual=False, noise="white")  # fmt: skip
    r = train(cfg)
    hist = r["history"]
    assert hist[0]["phase"] == "mse" and hist[-1]["phase"] == "nll"
    mse = [h["val_rmse"] for h in hist if h["phase"] == "mse"]
    assert min(mse) < 0.8 * mse[0], mse
    m, ck = load_ckpt(tmp_path / "run" / "best.pt")
    assert ck["kind"] == "deeptrack"
    saved = ck["train_config"]
    assert json.loads(json.dumps(saved)) == saved, "the config is stored as plain JSON"
    assert (saved["model"], saved["epochs_mse"], saved["batch"]) == ("deeptrack", 3, 32)
    assert len(Samples.load(tmp_path / "val.npz")) > 0
    # the scene-level variant from the same weights (train --nbr-frame own), then both side by side
    own = TrainConfig(model="deeptrack", data=str(tmp_path), out=str(tmp_path / "own"), epochs_mse=1,
                      epochs_nll=0, batch=32, lr=1e-3, max_val=500, bn_recal_batches=3,
                      init=str(tmp_path / "run" / "best.pt"), nbr_frame="own")  # fmt: skip
    train(own)
    m2, _ = load_ckpt(tmp_path / "own" / "best.pt")
    assert m2.nbr_frame == "own" and m.nbr_frame == "ego"
    shared = {k: v for k, v in m.state_dict().items() if not k.startswith("nbr_offset")}
    assert set(m2.state_dict()) - set(shared) == {"nbr_offset.lin.weight", "nbr_offset.lin.bias"}
    res = compare({"faithful": str(tmp_path / "run" / "best.pt"), "own": str(tmp_path / "own" / "best.pt")},
                  tmp_path, None)  # fmt: skip
    assert set(res["datasets"]) == {"sumo_val_seen_layouts", "sumo_test_unseen_layout", "sumo_test_unseen_layout_clean"}
    # the clean set is the same samples without the noise draw: CV (no noise, deterministic) is lower there
    cv = {k: res["datasets"][k]["models"]["cv"]["rmse_m"][0] for k in res["datasets"]}
    assert cv["sumo_test_unseen_layout_clean"] < cv["sumo_test_unseen_layout"]
    d = res["datasets"]["sumo_test_unseen_layout"]["models"]
    assert d["own"]["rmse_m"] != d["faithful"]["rmse_m"]
    # the change column is the relative RMSE difference to the first model, horizon by horizon
    want = [100.0 * (o / f - 1.0) for o, f in zip(d["own"]["rmse_m"], d["faithful"]["rmse_m"], strict=True)]
    np.testing.assert_allclose(d["own"]["rmse_change_pct"], want, rtol=1e-12)
    assert all(0.0 < x < 50.0 for x in d["own"]["rmse_m"]), d["own"]["rmse_m"]
    assert "| sumo_test_unseen_layout | own |" in markdown(res)
    # the baselines sit beside the models on the same samples
    assert {"cv", "cv_ls", "ca", "idm"} <= set(d)
