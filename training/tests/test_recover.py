"""The trained model recovered from the shipped graphs (recover.py) is the model that wrote them."""

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper

from deeptrack_train.export import export_parts, metadata, random_inputs, run_parts_ort, run_torch
from deeptrack_train.model import DeepTrackConfig, build_deeptrack
from deeptrack_train.recover import recover, recovered_matches, save, toeplitz_taps
from deeptrack_train.train import load_ckpt


@pytest.mark.parametrize("stem", ["models/deeptrack.onnx", "models/faithful/deeptrack.onnx"])
def test_the_recovered_model_computes_the_shipped_function(root, stem, tmp_path):
    model, mc = recover(root / stem)
    diff = recovered_matches(model, root / stem)
    assert diff["cases"] == 8
    # the original model's float64 outputs, within what the shipped export itself is off by
    assert diff["test_vectors"] <= diff["tolerance"], diff
    assert diff["dense_graph"] <= diff["tolerance"], diff
    # exported again through fast.py, the split graphs carry the same weights as the shipped ones
    out = tmp_path / "deeptrack.onnx"
    export_parts(model, out, metadata("recovered", {"x": 1}))
    def weights(path):
        return {t.name: numpy_helper.to_array(t) for t in onnx.load(str(path)).graph.initializer}

    for part in ("ego_encoder", "nbr_encoder", "head"):
        shipped = weights(root / stem.replace(".onnx", f".{part}.onnx"))
        again = weights(tmp_path / f"deeptrack.{part}.onnx")
        assert shipped.keys() == again.keys(), part
        for name, w in shipped.items():
            scale = max(1.0, float(np.abs(w).max()))
            assert np.abs(again[name] - w).max() <= 1e-5 * scale, (part, name)
    ego, nbr, mask = random_inputs(16, seed=5)
    save(model, mc, root / stem, tmp_path / "recovered.pt")  # the checkpoint train.load_ckpt reads
    loaded, ck = load_ckpt(tmp_path / "recovered.pt")
    assert ck["recovered_from"]["model_version"].startswith("deeptrack-sumo-")
    assert np.array_equal(run_torch(loaded, ego, nbr, mask), run_torch(model, ego, nbr, mask))
    a, b = run_parts_ort(out, ego, nbr, mask), run_parts_ort(root / stem, ego, nbr, mask)
    # random histories drive sigma far out (tens of metres through the exponential): relative error
    assert (np.abs(a - b) <= 1e-4 * np.maximum(1.0, np.abs(b))).all(), np.abs(a - b).max()


def test_toeplitz_taps_inverts_the_first_layer_and_refuses_what_is_not_one():
    from deeptrack_train.fast import ToeplitzConv, _velocity_map

    torch.manual_seed(0)
    w = torch.randn(8, 4, 5, dtype=torch.float64)
    conv = ToeplitzConv(w, torch.zeros(8, dtype=torch.float64), 2, 16, pre=_velocity_map(16))
    assert torch.allclose(toeplitz_taps(conv.m, 4, 8, 5, 2, _velocity_map(16)), w, atol=1e-9)
    with pytest.raises(ValueError, match="not a causal convolution"):
        toeplitz_taps(conv.m + 0.01 * torch.randn_like(conv.m), 4, 8, 5, 2, _velocity_map(16))


def test_recovery_of_a_fresh_model_with_real_batchnorm_statistics(tmp_path):
    """Folded BatchNorm comes back as convolution + identity BatchNorm: the same function."""
    from deeptrack_train.recover import load_encoder, load_head

    cfg = DeepTrackConfig(features=(8, 8, 16), decoder_hidden=16, ego_dense=8, soc_conv=(4, 4),
                          nbr_frame="own", kinematic_prior=True, velocity_inputs=True)  # fmt: skip
    m = build_deeptrack(cfg).eval()
    torch.manual_seed(1)
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm1d):
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
    with torch.no_grad():
        m.nbr_offset.lin.weight.normal_(0, 0.1)
        m.sigma_scale.uniform_(0.8, 1.5)
        m.sigma_floor.uniform_(0.0, 0.5)
    path = tmp_path / "small.onnx"
    export_parts(m, path, metadata("small", {"x": 1}))
    r = build_deeptrack(cfg).eval()

    def inits(part):
        return {t.name: torch.from_numpy(numpy_helper.to_array(t).copy())
                for t in onnx.load(str(tmp_path / f"small.{part}.onnx")).graph.initializer}  # fmt: skip

    load_encoder(r.ego_enc, inits("ego_encoder"))
    load_encoder(r.nbr_enc, inits("nbr_encoder"))
    load_head(r, inits("head"))
    ego, nbr, mask = random_inputs(9, seed=2)
    assert np.abs(run_torch(r, ego, nbr, mask) - run_torch(m, ego, nbr, mask)).max() <= 1e-4


def test_reexport_keeps_the_function_and_the_metadata_and_refuses_what_is_not_it(tmp_path):
    """reexport.py writes a model's graphs again in the current serving forms, in place."""
    import json

    from deeptrack_train.export import export_onnx, test_vectors
    from deeptrack_train.reexport import reexport

    cfg = DeepTrackConfig(features=(8, 8, 16), decoder_hidden=16, ego_dense=8, soc_conv=(4, 4),
                          nbr_frame="own", kinematic_prior=True, velocity_inputs=True)  # fmt: skip
    torch.manual_seed(3)
    m = build_deeptrack(cfg).eval()
    with torch.no_grad():
        m.nbr_offset.lin.weight.normal_(0, 0.1)
        m.nbr_offset.lin.bias.normal_(0, 0.1)
    md = metadata("small", {"x": 1}, {"model_config": json.dumps(m.config), "graph_form": "fast", "nbr_frame": "own"})
    path = tmp_path / "small.onnx"
    export_onnx(m, path, md)
    export_parts(m, path, md)
    tv = test_vectors(m, path, None)
    # outputs reach 150 m, where float32's step is 1.5e-5 m: the recovery is given 1e-4 m here
    tv["max_abs_diff_ort_torch64"] = max(tv["max_abs_diff_ort_torch64"], 5e-5)
    (tmp_path / "test_vectors.json").write_text(json.dumps(tv))
    before = {p.name: p.read_bytes() for p in tmp_path.glob("small*.onnx")}
    checks = reexport(path)
    assert checks["split_vs_test_vectors"] <= checks["tolerance"], checks
    assert checks["dense_vs_old_relative"] <= 1e-4, checks
    head = onnx.load(str(tmp_path / "small.head.onnx"))
    assert {p.key: p.value for p in head.metadata_props}["model_version"] == "small"
    # test vectors that the model does not compute: nothing is written
    tv = json.loads((tmp_path / "test_vectors.json").read_text())
    tv["cases"][0]["pred"][0][0] += 0.5
    (tmp_path / "test_vectors.json").write_text(json.dumps(tv))
    after = {p.name: p.read_bytes() for p in tmp_path.glob("small*.onnx")}
    with pytest.raises(SystemExit, match="does not compute the shipped function"):
        reexport(path)
    assert {p.name: p.read_bytes() for p in tmp_path.glob("small*.onnx")} == after
    assert after.keys() == before.keys()
