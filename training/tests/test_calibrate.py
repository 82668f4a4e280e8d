import numpy as np

from deeptrack_train.calibrate import STEP_S, apply, fit_calibration
from deeptrack_train.evaluate import CHI2_95, mahalanobis2


def gaussian_set(rng, n, pred_sigma, true_sigma):
    """pred [n,25,5] with zero means and the given sigma (both axes, rho 0); truths drawn with true_sigma."""
    pred = np.zeros((n, 25, 5))
    pred[..., 2:4] = pred_sigma[..., None]
    fut = rng.normal(size=(n, 25, 2)) * true_sigma[..., None]
    return pred, fut


def inside(pred, fut, fit):
    return (mahalanobis2(apply(pred, fit.scale, fit.floor_m), fut) <= CHI2_95).mean(0)


def test_every_stratum_gets_its_95_percent():
    rng = np.random.default_rng(0)
    ones = np.ones((20000, 25))
    calibrated = gaussian_set(rng, 20000, ones, ones)
    overconfident = gaussian_set(rng, 20000, 0.5 * ones, ones)  # like the dense-grid samples
    fit = fit_calibration([calibrated, overconfident], ks=[0.0])
    assert np.allclose(fit.scale, 2.0, atol=0.08)  # the overconfident stratum sets the factor
    assert (inside(*overconfident, fit) >= 0.95 - 1e-9).all()
    assert (inside(*calibrated, fit) > 0.99).all()  # and the other one is wider than it needs


def test_floor_is_found_from_the_nll():
    rng = np.random.default_rng(1)
    n = 30000
    sig = np.exp(rng.normal(-1.0, 0.8, size=(n, 1))) * STEP_S[None, :]  # the network's sigma, widely spread
    true = np.sqrt(sig**2 + (0.3 * STEP_S[None, :]) ** 2)  # plus an error it does not see: 0.3 m/s x t
    fit = fit_calibration([gaussian_set(rng, n, sig, true)])
    assert abs(fit.floor_k - 0.3) <= 0.06, fit.floor_k
    assert np.allclose(fit.scale, 1.0, atol=0.15)
    no_floor = fit_calibration([gaussian_set(rng, n, sig, true)], ks=[0.0])
    assert fit.nll < no_floor.nll
