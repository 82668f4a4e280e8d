import copy

import numpy as np
import pytest
import torch

from deeptrack_train.export import export_onnx, export_parts, metadata, random_inputs, run_ort, run_parts_ort
from deeptrack_train.fast import FastEncoder, FastModel, fold_bn
from deeptrack_train.model import DeepTrackConfig, build_deeptrack


def tiny(nbr_frame: str = "ego", seed: int = 0, **kw):
    torch.manual_seed(seed)
    cfg = DeepTrackConfig(features=(8, 8, 16), decoder_hidden=16, ego_dense=8, soc_conv=(4, 4),
                          nbr_frame=nbr_frame, **kw)  # fmt: skip
    m = build_deeptrack(cfg)
    for mod in m.modules():  # non-trivial BatchNorm statistics and affine parameters
        if isinstance(mod, torch.nn.BatchNorm1d):
            mod.running_mean.uniform_(-0.5, 0.5)
            mod.running_var.uniform_(0.3, 3.0)
            mod.weight.data.uniform_(0.5, 1.5)
            mod.bias.data.uniform_(-0.3, 0.3)
    if m.nbr_offset is not None:
        torch.nn.init.normal_(m.nbr_offset.lin.weight, std=0.5)
        torch.nn.init.normal_(m.nbr_offset.lin.bias, std=0.5)
    if m.kinematic:  # a trained residual and a calibration, not the zero start
        torch.nn.init.normal_(m.dec.op.weight, std=0.3)
        m.sigma_scale.uniform_(0.5, 2.0)
        m.sigma_floor.uniform_(0.0, 1.0)
    return m.eval()


RESIDUAL = {"kinematic_prior": True, "velocity_inputs": True}


def test_fold_bn_is_the_same_function():
    torch.manual_seed(1)
    conv, bn = torch.nn.Conv1d(3, 5, 4), torch.nn.BatchNorm1d(5).eval()
    bn.running_mean.uniform_(-1, 1)
    bn.running_var.uniform_(0.2, 2)
    w, b = fold_bn(conv, bn)
    x = torch.randn(7, 3, 16)
    assert torch.allclose(torch.nn.functional.conv1d(x, w, b), bn(conv(x)), atol=1e-5)


@pytest.mark.parametrize("frame", ["ego", "own"])
@pytest.mark.parametrize("kw", [{}, {"separable": False}, {"activation": "swish"}, {"attention": False}, RESIDUAL])
def test_serving_forms_compute_the_trained_function(frame, kw):
    """In float64 the rewritten graphs equal model.py to rounding (not just to a tolerance)."""
    m = tiny(frame, **kw)
    m64 = copy.deepcopy(m).double()
    f64 = FastModel(m64).double().eval()
    ego, nbr, mask = (torch.from_numpy(x).double() for x in random_inputs(12, seed=5))
    with torch.no_grad():
        want, got = m64(ego, nbr, mask), f64(ego, nbr, mask)
        assert (want - got).abs().max().item() < 1e-9
        enc = FastEncoder(m64.ego_enc, m64.config).double()
        assert (enc(ego) - m64.ego_enc(ego)).abs().max().item() < 1e-9


@pytest.mark.parametrize("frame", ["ego", "own"])
@pytest.mark.parametrize("kw", [{}, RESIDUAL])
def test_exported_serving_graphs_match_torch_and_each_other(tmp_path, frame, kw):
    m = tiny(frame, seed=3, **kw)
    path = tmp_path / "tiny.onnx"
    md = metadata("tiny", {"x": 1})
    export_onnx(m, path, md)
    export_parts(m, path, md)
    for B in (1, 5):
        ego, nbr, mask = random_inputs(B, seed=B)
        with torch.no_grad():
            want = m(*(torch.from_numpy(x) for x in (ego, nbr, mask))).numpy()
        assert np.abs(run_ort(path, ego, nbr, mask) - want).max() <= 1e-5
        assert np.abs(run_parts_ort(path, ego, nbr, mask) - want).max() <= 1e-5
