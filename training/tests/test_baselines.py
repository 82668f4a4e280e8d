import numpy as np

from deeptrack_train.data import build_samples
from deeptrack_train.evaluate import constant_acceleration, constant_velocity, metrics
from helpers import scene


def test_cv_is_exact_on_a_constant_speed_scene():
    s = build_samples(scene({1: (5.0, 0.0, 23.0, 2), 2: (8.0, 30.0, 17.5, 3)}, t1=12.0))
    pred = constant_velocity(s.ego)
    np.testing.assert_allclose(pred, s.fut, atol=1e-3)
    m = metrics(pred, s.fut)
    assert max(m["rmse_m"]) < 1e-3 and m["fde_m"] < 1e-3


def test_ca_is_exact_on_constant_acceleration_and_cv_is_not():
    s = build_samples(scene({1: lambda t: (5.0, 10 * t + 0.5 * 1.5 * t * t, 2)}, t1=12.0))
    np.testing.assert_allclose(constant_acceleration(s.ego), s.fut, atol=1e-2)
    err = np.abs(constant_velocity(s.ego) - s.fut)[:, -1, 1]
    np.testing.assert_allclose(err, 0.5 * 1.5 * 25 + 1.5 * 5 * 0.5 * 1.0, rtol=0.05)  # lag of a 1 s fit


def test_metrics_horizons():
    fut = np.zeros((2, 25, 2))
    mu = np.zeros((2, 25, 2))
    mu[:, :, 0] = np.arange(1, 26)  # error grows 1 m per step
    m = metrics(mu, fut)
    assert m["rmse_m"] == [5.0, 10.0, 15.0, 20.0, 25.0]
    assert m["fde_m"] == 25.0
