import torch

from deeptrack_train.interface import IFACE
from deeptrack_train.model import VARIANTS, build, count_macs, n_params, nll_loss


def inputs(B=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    ego = torch.randn(B, 16, 2, generator=g) * 5
    nbr = torch.randn(B, 39, 16, 2, generator=g) * 5
    mask = (torch.rand(B, 39, generator=g) < 0.3).float()
    return ego, nbr * mask[..., None, None], mask


def test_output_shapes_and_valid_ranges():
    for kind in ["deeptrack", "cslstm", *VARIANTS]:
        m = build(kind).eval()
        out = m(*inputs())
        assert out.shape == (5, IFACE.fut_len, 5)
        assert torch.isfinite(out).all()
        assert (out[..., 2:4] > 0).all(), kind
        assert (out[..., 4].abs() < 1).all(), kind


def test_sparse_and_dense_forms_agree():
    for kind in ["deeptrack", "cslstm", "DT6"]:
        m = build(kind).eval()
        ego, nbr, mask = inputs()
        idx = mask.flatten().nonzero().squeeze(1)
        dense = m(ego, nbr, mask)
        sparse = m.forward_sparse(ego, nbr.reshape(-1, 16, 2)[idx], idx)
        assert (dense - sparse).abs().max() < 1e-5, kind


def test_size_against_the_paper_and_cslstm():
    dt, cs = build("deeptrack"), build("cslstm")
    assert n_params(dt) <= 0.6 * n_params(cs)
    assert 50_000 < n_params(dt) < 150_000  # paper: 109,099
    assert count_macs(dt) > 1_000_000


def test_nll_is_lower_for_the_truth_than_for_a_miss():
    fut = torch.zeros(1, 25, 2)
    pred = torch.zeros(1, 25, 5)
    pred[..., 2:4] = 1.0
    miss = pred.clone()
    miss[..., 0] = 3.0
    assert nll_loss(pred, fut) < nll_loss(miss, fut)


def test_residual_model_starts_as_constant_velocity_and_carries_the_velocity():
    """The kinematic prior: an untrained residual model's means are the last-two-points CV line, and
    every encoding ends with the velocity it used (so the neighbour grid sees speeds too)."""
    from deeptrack_train.baselines import constant_velocity_2pt

    for frame in ("own", "ego"):
        m = build("deeptrack", nbr_frame=frame, kinematic_prior=True, velocity_inputs=True).eval()
        ego, nbr, mask = inputs()
        ego = ego - ego[:, -1:, :]  # relative to the ego at t0, as the interface says
        with torch.no_grad():
            out = m(ego, nbr, mask)
            enc = m.ego_enc(ego)
        want = constant_velocity_2pt(ego.double().numpy())
        assert abs(out[..., :2].double().numpy() - want).max() < 1e-4, frame
        v = (ego[:, -1] - ego[:, -2]) / IFACE.dt_s
        assert torch.allclose(enc[:, -2:] * 10.0, v, atol=1e-5)
        assert enc.shape[1] == m.ego_enc.out_dim == 66


def test_sigma_scale_scales_only_sigma():
    m = build("deeptrack", nbr_frame="own", kinematic_prior=True, velocity_inputs=True).eval()
    args = inputs()
    with torch.no_grad():
        a = m(*args)
        m.sigma_scale.copy_(torch.linspace(1.0, 3.0, IFACE.fut_len))
        b = m(*args)
    assert torch.equal(a[..., :2], b[..., :2]) and torch.equal(a[..., 4], b[..., 4])
    torch.testing.assert_close(b[..., 2:4], a[..., 2:4] * torch.linspace(1.0, 3.0, IFACE.fut_len).view(1, -1, 1))


def test_sigma_floor_adds_in_quadrature_and_only_to_sigma():
    m = build("deeptrack", nbr_frame="own", kinematic_prior=True, velocity_inputs=True).eval()
    args = inputs()
    floor = torch.linspace(0.1, 2.5, IFACE.fut_len)
    with torch.no_grad():
        a = m(*args)
        m.sigma_floor.copy_(floor)
        b = m(*args)
    assert torch.equal(a[..., :2], b[..., :2]) and torch.equal(a[..., 4], b[..., 4])
    torch.testing.assert_close(b[..., 2:4], torch.sqrt(a[..., 2:4] ** 2 + floor.view(1, -1, 1) ** 2))
    assert (b[..., 2:4] >= floor.view(1, -1, 1) - 1e-6).all()


def test_the_noise_level_reads_white_position_error_and_not_smooth_motion():
    """`noise_channels`: a parabola (constant acceleration) has no third difference; white error of
    sigma reads about log(1 + sqrt(20) sigma / 1 cm) on its axis, the other axis untouched."""
    from deeptrack_train.model import noise_channels

    t = torch.arange(16, dtype=torch.float64) * 0.2
    smooth = torch.stack([0.3 * t * t, 20.0 * t + 1.5 * t * t], 1).unsqueeze(0).repeat(400, 1, 1)
    assert noise_channels(smooth).abs().max() < 1e-4
    noisy = smooth.clone()
    noisy[..., 1] += torch.randn(400, 16, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 0.05
    n = noise_channels(noisy)
    assert n[:, 0].abs().max() < 1e-4
    want = torch.log1p(torch.tensor(20.0).sqrt() * 0.05 / 0.01)
    assert abs(float(n[:, 1].mean()) - float(want)) < 0.1


def test_the_noise_input_goes_to_the_decoder_and_starts_where_its_base_model_is():
    from deeptrack_train.finetune import with_noise_input

    base = build("deeptrack", nbr_frame="own", kinematic_prior=True, velocity_inputs=True).eval()
    m = with_noise_input(base)
    ego, nbr, mask = inputs()
    ego = ego - ego[:, -1:, :]
    with torch.no_grad():
        assert (m(ego, nbr, mask) - base(ego, nbr, mask)).abs().max() == 0.0
        enc = m.ego_enc(ego)
    assert enc.shape[1] == base.ego_enc.out_dim + 2 and m.nbr_enc.out_dim == base.nbr_enc.out_dim
    assert torch.equal(enc[:, -2:], base.ego_enc(ego)[:, -2:])  # the prior's velocity stays last
    # once its decoder weights move, the level changes the prediction
    with torch.no_grad():
        m.dec.lstm.weight_ih_l0[:, -2:] = 0.5
        assert (m(ego, nbr, mask) - base(ego, nbr, mask)).abs().max() > 1e-3
        idx = mask.flatten().nonzero().squeeze(1)
        sparse = m.forward_sparse(ego, nbr.reshape(-1, 16, 2)[idx], idx)
        assert (m(ego, nbr, mask) - sparse).abs().max() < 1e-5


def test_a_model_with_the_noise_input_is_refused_by_the_exporter(tmp_path):
    import pytest

    from deeptrack_train.export import export_onnx, export_parts
    from deeptrack_train.finetune import with_noise_input

    m = with_noise_input(build("deeptrack", nbr_frame="own", kinematic_prior=True, velocity_inputs=True))
    for export in (export_onnx, export_parts):
        with pytest.raises(ValueError, match="Python-only trial"):
            export(m, tmp_path / "m.onnx", {})
    assert not list(tmp_path.iterdir())
