import numpy as np

from deeptrack_train.baselines import constant_velocity_2pt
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


def test_two_point_cv_uses_the_last_step_only():
    s = build_samples(scene({1: lambda t: (5.0, 10 * t + 0.5 * 1.5 * t * t, 2)}, t1=12.0))
    pred = constant_velocity_2pt(s.ego)
    v_last = (s.ego[:, -1, 1] - s.ego[:, -2, 1]) / 0.2
    np.testing.assert_allclose(pred[:, -1, 1], 5.0 * v_last, rtol=1e-5)
    # less lag than the 1 s least-squares line under constant acceleration
    assert np.abs(pred - s.fut).mean() < np.abs(constant_velocity(s.ego) - s.fut).mean()


def test_idm_brakes_behind_a_slow_leader_and_never_reverses():
    from deeptrack_train.baselines import idm, leader_histories, leaders

    # ego at 25 m/s closing on a leader at 10 m/s that is 25 m ahead at t0 = 3 s
    s = build_samples(scene({1: (5.0, 0.0, 25.0, 2), 2: (5.0, 70.0, 10.0, 2)}, t1=9.0), anchor_stride=15)
    i = int(np.flatnonzero((s.vid == 1) & np.isclose(s.t0, 3.0))[0])
    owner = np.repeat(np.arange(len(s)), np.diff(s.ptr))
    rows = leaders(len(s), owner, s.slot, s.nbr)
    assert rows[i] >= 0 and s.slot[rows[i]] > 19
    pred = idm(s.ego, leader_histories(len(s), owner, s.slot, s.nbr))
    y = pred[i, :, 1]
    cv_y = 25.0 * 0.2 * np.arange(1, 26)
    assert (np.diff(y) >= -1e-9).all(), "a point behind the one before"
    assert y[-1] < cv_y[-1] - 20.0  # it brakes
    leader_y = s.nbr[rows[i], -1, 1] + 10.0 * 0.2 * np.arange(1, 26)
    assert (leader_y - y > 0.5).all(), "IDM drove into its leader"
    # no leader: free-flow constant velocity
    lone = build_samples(scene({1: (5.0, 0.0, 25.0, 2)}, t1=9.0))
    none = np.zeros(0, np.int64)
    np.testing.assert_allclose(idm(lone.ego, leader_histories(len(lone), none, none, lone.nbr)),
                               constant_velocity_2pt(lone.ego), atol=1e-9)  # fmt: skip
