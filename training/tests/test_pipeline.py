"""The offline pipeline on small inputs: a short SUMO run in NGSIM format, and a tiny training run."""

import json

import numpy as np

from deeptrack_train.compare import compare, markdown
from deeptrack_train.data import NoiseModel, Samples, build_samples, split_vids
from deeptrack_train.ngsim import read_ngsim_raw
from deeptrack_train.sumo_scenes import generate
from deeptrack_train.train import TrainConfig, load_ckpt, train
from helpers import scene


def test_short_sumo_run_gives_ngsim_rows(tmp_path):
    (csv,) = generate(1, tmp_path, duration_s=90.0, first_seed=42)
    header = csv.read_text().splitlines()[0].split(",")
    assert len(header) == 18 and header[13] == "Lane_ID"
    sc = read_ngsim_raw(csv)
    assert len(np.unique(sc.vid)) > 20
    assert set(np.unique(sc.lane)) <= set(range(1, 7))
    # front bumper inside the section, lateral position inside the 6 lanes of 3.66 m
    # the section edge runs 728 m: 640 m between the ramp nodes plus the diverge area netconvert adds
    assert sc.y.min() >= -1.0 and sc.y.max() <= 730.0
    assert 0.0 < sc.x.min() and sc.x.max() < 6 * 3.66
    # lane ids agree with the lateral position except during lane changes
    agree = np.floor(sc.x / 3.66).astype(int) + 1 == sc.lane
    assert agree.mean() > 0.9
    assert len(build_samples(sc, anchor_stride=5)) > 0


def test_tiny_training_run_learns(tmp_path):
    rng = np.random.default_rng(0)
    tracks = {k: (1.83 + 3.66 * (k % 3), 20.0 * (k // 3), float(rng.uniform(10, 25)), 1 + k % 3) for k in range(30)}
    sc = scene(tracks, t1=20.0)
    sp = split_vids(sc.vid)
    for name, ids in sp.items():
        build_samples(sc, anchor_stride=1, vids=ids).save(tmp_path / f"{name}.npz")
    cfg = TrainConfig(model="deeptrack", data=str(tmp_path), out=str(tmp_path / "run"), epochs_mse=3,
                      epochs_nll=1, batch=32, lr=3e-3, max_val=500, patience=5, bn_recal_batches=3)  # fmt: skip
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
                  tmp_path, None, NoiseModel())  # fmt: skip
    d = res["datasets"]["sumo_test"]["models"]
    assert d["own"]["rmse_m"] != d["faithful"]["rmse_m"]
    # the change column is the relative RMSE difference to the first model, horizon by horizon
    want = [100.0 * (o / f - 1.0) for o, f in zip(d["own"]["rmse_m"], d["faithful"]["rmse_m"], strict=True)]
    np.testing.assert_allclose(d["own"]["rmse_change_pct"], want, rtol=1e-12)
    assert all(0.0 < x < 50.0 for x in d["own"]["rmse_m"]), d["own"]["rmse_m"]
    assert "| sumo_test | own |" in markdown(res)
