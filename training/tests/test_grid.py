"""Grid slot assignment on hand-made scenes (CS-LSTM conventions)."""

import numpy as np

from deeptrack_train.data import build_samples, grid_slots
from deeptrack_train.interface import IFACE
from helpers import scene

FT = 0.3048


def slots_at(sc, vid, t0):
    s = build_samples(sc)
    i = np.flatnonzero((s.vid == vid) & np.isclose(s.t0, t0))
    assert len(i) == 1, f"no sample for {vid} at {t0}"
    i = int(i[0])
    rows = range(s.ptr[i], s.ptr[i + 1])
    return {int(s.slot[r]): s.nbr[r] for r in rows}, s, i


def test_exactly_90_ft_is_outside_and_just_inside_is_the_edge_cell():
    ego_xy = np.array([5.0, 100.0])
    ys = np.array([100 + 90 * FT, 100 - 90 * FT, 100 + 89.9 * FT, 100 - 89.9 * FT])
    xy = np.stack([np.full(4, 5.0), ys], 1)
    got = grid_slots(ego_xy, 2, xy, np.full(4, 2), np.arange(4))
    assert got == {25: 2, 13: 3}


def test_lanes_left_same_right_and_two_lanes_away():
    ego_xy = np.array([5.0, 100.0])
    xy = np.array([[1.8, 100.0], [9.1, 100.0], [12.8, 100.0], [5.0, 100 + 15 * FT]])
    got = grid_slots(ego_xy, 2, xy, np.array([1, 3, 4, 2]), np.arange(4))
    assert got == {6: 0, 32: 1, 20: 3}  # lane 4 is two lanes away


def test_ego_cell_is_never_filled():
    got = grid_slots(np.array([5.0, 100.0]), 2, np.array([[5.0, 101.0]]), np.array([2]), np.array([9]))
    assert got == {}
    assert IFACE.ego_slot == 19


def test_two_vehicles_in_one_cell_the_nearer_to_the_centre_wins():
    centre = 100 + 30 * FT  # cell 8 of the same lane
    xy = np.array([[5.0, centre + 2.0], [5.0, centre - 0.5], [5.0, centre + 0.5]])
    got = grid_slots(np.array([5.0, 100.0]), 2, xy, np.full(3, 2), np.array([1, 2, 3]))
    assert got == {21: 1}  # tie between 2 and 3 at 0.5 m: the smaller dy wins


def test_builder_relative_coordinates_and_history_requirement():
    sc = scene({
        1: (5.0, 0.0, 20.0, 2),
        2: (5.0, 10.0, 20.0, 2),  # 10 m ahead, same lane
        3: lambda t: (1.8, 4.0 + 20 * t, 1) if t >= 1.0 - 1e-9 else None,  # appears at 1 s, dy = 4 m
    }, t1=10.0)  # fmt: skip
    nb, s, i = slots_at(sc, 1, 3.0)
    assert set(nb) == {21}, "vehicle 3 has only 2 s of history at t0 = 3 s"
    np.testing.assert_allclose(nb[21][-1], [0.0, 10.0], atol=1e-5)
    np.testing.assert_allclose(s.ego[i, 0], [0.0, -60.0], atol=1e-4)
    np.testing.assert_allclose(s.fut[i, -1], [0.0, 100.0], atol=1e-4)
    nb, _, _ = slots_at(sc, 1, 4.0)  # vehicle 3 now has 3 s: left lane, cell round((4 + 27.4) / 4.6) = 7
    assert set(nb) == {21, 7}


def test_vehicles_entering_and_leaving():
    # vehicle 2 leaves at t = 5 s: it is a neighbour until then, never after
    sc = scene({1: (5.0, 0.0, 10.0, 2), 2: lambda t: (5.0, 15.0 + 10 * t, 2) if t <= 5.0 else None}, t1=12.0)
    s = build_samples(sc)
    for i in np.flatnonzero(s.vid == 1):
        n = s.ptr[i + 1] - s.ptr[i]
        assert n == (1 if s.t0[i] <= 5.0 + 1e-9 else 0), s.t0[i]
    # no sample lacks 3 s history or 5 s future
    assert s.t0.min() >= 3.0 - 1e-9 and s.t0.max() <= 12.0 - 5.0 + 1e-9


def test_interpolation_of_a_2hz_track_with_its_own_phase():
    sc = scene({1: (5.0, 0.0, 10.0, 2)}, t0=0.13, t1=12.13, dt=0.5)
    s = build_samples(sc)
    assert len(s) > 0
    # anchors on the 0.2 s grid, positions linear in time
    assert np.allclose(s.t0 / 0.2, np.round(s.t0 / 0.2))
    np.testing.assert_allclose(s.ego[0, :, 1], np.arange(-15, 1) * 2.0, atol=1e-4)
