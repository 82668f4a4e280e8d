"""The tracker noise model: correlated drift of the stated size, the t0 point always observed,
interpolation over dropped samples, and histories that stay re-referenced to the noisy origin."""

import numpy as np

from deeptrack_train.data import NoiseModel, build_samples, smooth_drift
from helpers import scene


def test_smooth_drift_has_unit_variance_and_is_correlated_in_time():
    d = smooth_drift(40_000, 16, 1.5, np.random.default_rng(0))
    np.testing.assert_allclose(d.std(axis=0), 1.0, atol=0.03)
    lag1 = np.corrcoef(d[:, 7, 1], d[:, 8, 1])[0, 1]
    white_like = np.corrcoef(np.diff(d[:, :, 1], n=2, axis=1)[:, 5], np.diff(d[:, :, 1], n=2, axis=1)[:, 6])[0, 1]
    assert lag1 > 0.95  # a drift, not jitter
    assert white_like < 0.9


def test_noise_model_keeps_the_origin_and_the_truth():
    s = build_samples(scene({1: (5.0, 0.0, 20.0, 2), 2: (8.0, 10.0, 18.0, 3)}, t1=12.0))
    ego, nbr, fut, seen = NoiseModel().apply(s, np.random.default_rng(1))
    assert np.abs(ego[:, -1]).max() == 0.0  # re-referenced to the noisy position at t0
    # the future moves with the origin only: same shape as the truth up to one offset per sample
    off = fut - s.fut
    np.testing.assert_allclose(off, np.repeat(off[:, :1], off.shape[1], 1), atol=1e-5)
    # errors of the stated size, dominated by the drift
    err = ego - s.ego + off[:, :1]
    assert 0.1 < err[..., 1].std() < 0.6 and err[..., 0].std() < 0.3
    assert nbr.shape == s.nbr.shape and seen.shape == (len(s.nbr),)


def test_dropped_points_are_interpolated_and_t0_is_kept():
    nm = NoiseModel(sigma_x=0, sigma_y=0, drift_x=0, drift_y=0, p_drop=0.2, p_gap=1.0, max_gap=4)
    t = np.arange(-15, 1) * 0.2
    h = np.stack([np.zeros_like(t), 20.0 * t + 0.1 * t * t], 1)[None].repeat(200, 0).astype(np.float32)
    out = nm.perturb(h, np.random.default_rng(2))
    np.testing.assert_array_equal(out[:, -1], h[:, -1])
    # a gently curved track: linear interpolation errs by centimetres, never metres
    assert np.abs(out - h).max() < 0.6
    assert (np.abs(out - h) > 1e-6).any()


def test_missed_neighbours_leave_the_batch():
    from deeptrack_train.data import to_batch

    s = build_samples(scene({k: (1.83 + 3.66 * (k % 3), 8.0 * k, 20.0, 1 + k % 3) for k in range(12)}, t1=12.0))
    assert len(s.nbr) > 100
    b = to_batch(s, NoiseModel(p_miss=0.5, p_miss_all=0.0), np.random.default_rng(0))
    assert 0.35 < len(b["nbr"]) / len(s.nbr) < 0.65 and len(b["nbr_index"]) == len(b["nbr"])
    b = to_batch(s, NoiseModel(p_miss=0.0, p_miss_all=1.0), np.random.default_rng(0))
    assert len(b["nbr"]) == 0
