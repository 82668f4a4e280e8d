import json

import numpy as np
import onnx
import torch

from deeptrack_train.export import (
    export_onnx,
    export_parts,
    metadata,
    random_inputs,
    run_ort,
    run_parts_ort,
    run_torch,
)
from deeptrack_train.model import DeepTrackConfig, build_deeptrack


def test_export_parity_on_a_small_model(tmp_path):
    cfg = DeepTrackConfig(features=(8, 8, 16), decoder_hidden=16, ego_dense=8, soc_conv=(4, 4))
    m = build_deeptrack(cfg).eval()
    for mod in m.modules():  # non-trivial BatchNorm statistics
        if isinstance(mod, torch.nn.BatchNorm1d):
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 2.0)
    path = tmp_path / "tiny.onnx"
    export_onnx(m, path, metadata("tiny", {"x": 1}))
    for B in (1, 3, 7):
        ego, nbr, mask = random_inputs(B, seed=B)
        d = np.abs(run_ort(path, ego, nbr, mask) - run_torch(m, ego, nbr, mask)).max()
        assert d <= 1e-5, (B, d)
    # the split graphs (occupied slots only) compute the same function
    export_parts(m, path, metadata("tiny", {"x": 1}))
    ego, nbr, mask = random_inputs(9, seed=11)
    assert np.abs(run_parts_ort(path, ego, nbr, mask) - run_ort(path, ego, nbr, mask)).max() <= 1e-5
    md = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert md["dt_s"] == "0.2" and md["hist_len"] == "16" and md["cell_m"] == "4.572"
    assert md["inputs"] == "ego_hist,nbr_hist,nbr_mask" and len(md["training_data_sha256"]) == 64
    assert json.loads(md["training_data"]) == {"x": 1}


def test_shipped_models_are_small_and_described(root):
    for path, frame in ((root / "models" / "deeptrack.onnx", "own"),
                        (root / "models" / "faithful" / "deeptrack.onnx", "ego")):  # fmt: skip
        assert path.stat().st_size <= 1_000_000
        md = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
        assert md["interface_version"] == "deeptrack-interface/1"
        assert md["units"] == "m"
        assert md["graph_form"] == "fast" and md["nbr_frame"] == frame
        assert json.loads(md["model_config"])["nbr_frame"] == frame
        # the residual formulation and its calibration travel with the file
        assert md["kinematic_prior"] == "cv_last_two_points"
        scale = json.loads(md["sigma_calibration"])
        assert len(scale) == 25 and all(0.01 < x < 20 for x in scale)
        floor = json.loads(md["sigma_floor_m"])  # grows with the horizon: k * t
        assert len(floor) == 25 and 0.0 < floor[0] < floor[-1] < 5 and floor == sorted(floor)
        for part in ("ego_encoder", "nbr_encoder", "head"):
            pm = {p.key: p.value for p in onnx.load(str(path.with_suffix(f".{part}.onnx"))).metadata_props}
            assert pm["part"] == part and pm["nbr_frame"] == frame
            assert pm["model_version"] == md["model_version"]
