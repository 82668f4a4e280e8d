"""Physics baselines on the model's own inputs (histories relative to the ego at t0, metres).

  * `constant_velocity`: the straight line through the last second of history (least squares);
  * `constant_velocity_2pt`: velocity from the last two 5 Hz points (what most papers call CV);
  * `constant_acceleration`: the quadratic through the last 2 s;
  * `idm`: the Intelligent Driver Model (Treiber, Hennecke & Helbing 2000) following the ego's current
    leader (the nearest neighbour ahead in its lane, assumed to keep its speed), with the time gap,
    maximum acceleration and desired speed chosen per ego from a small grid by how well they explain
    the ego's accelerations over its last 2 s of history; lateral motion as in
    `constant_velocity_2pt`; free-flow constant velocity (the same) when there is no leader. The
    physics baseline ITS engineers try first.
"""

from __future__ import annotations

import numpy as np

from .interface import IFACE

DT = IFACE.dt_s
LEADER_SLOTS = np.arange(IFACE.ego_slot + 1, 2 * IFACE.grid_cells)  # same lane, ahead of the ego
VEH_LEN_M = 4.5  # front bumpers are tracked: the gap to a leader of unknown length
IDM_B, IDM_S0, IDM_DELTA = 2.0, 2.0, 4.0
IDM_T = np.array([0.8, 1.2, 1.6, 2.2])
IDM_A = np.array([0.6, 1.2, 2.4])
IDM_V_EXTRA = np.array([1.0, 4.0])  # desired speed = highest speed in the history + this


def _fit_poly(ego: np.ndarray, n_pts: int, deg: int) -> np.ndarray:
    """Least-squares polynomial in time through the last n_pts history points, extrapolated."""
    th = np.arange(-(n_pts - 1), 1) * DT
    tf = np.arange(1, IFACE.fut_len + 1) * DT
    V = np.vander(th, deg + 1)
    coef = np.linalg.lstsq(V, ego[:, -n_pts:, :].transpose(1, 0, 2).reshape(n_pts, -1), rcond=None)[0]
    out = np.vander(tf, deg + 1) @ coef
    return out.reshape(IFACE.fut_len, len(ego), 2).transpose(1, 0, 2)


def constant_velocity(ego: np.ndarray, n_pts: int = 6) -> np.ndarray:
    """CV: straight line through the last second of history (least squares), extrapolated 5 s."""
    return _fit_poly(ego, n_pts, 1)


def constant_velocity_2pt(ego: np.ndarray) -> np.ndarray:
    """CV from the last two history points."""
    v = (ego[:, -1, :] - ego[:, -2, :]) / DT
    tf = np.arange(1, IFACE.fut_len + 1) * DT
    return ego[:, -1:, :] + v[:, None, :] * tf[None, :, None]


def constant_acceleration(ego: np.ndarray, n_pts: int = 11) -> np.ndarray:
    """CA: quadratic through the last 2 s of history (least squares), extrapolated 5 s."""
    return _fit_poly(ego, n_pts, 2)


def leaders(n: int, owner: np.ndarray, slot: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """Per sample (n of them), the row in `nbr` of its leader (the nearest occupied same-lane slot
    ahead), or -1; `owner[r]` and `slot[r]` say whose neighbour row r is and where."""
    out = np.full(n, -1, np.int64)
    rows = np.flatnonzero(np.isin(slot, LEADER_SLOTS))
    own = owner[rows]
    order = np.lexsort((nbr[rows, -1, 1], own))  # per owner, nearest first
    rows, own = rows[order], own[order]
    first = np.ones(len(own), bool)
    first[1:] = own[1:] != own[:-1]
    out[own[first]] = rows[first]
    return out


def _idm_acc(v, gap, dv, T, a, v0):
    s_star = IDM_S0 + np.maximum(0.0, v * T + v * dv / (2 * np.sqrt(a * IDM_B)))
    return a * (1 - (np.maximum(v, 0) / v0) ** IDM_DELTA - (s_star / np.maximum(gap, 0.5)) ** 2)


def idm(ego: np.ndarray, lead: np.ndarray | None, substeps: int = 2) -> np.ndarray:
    """IDM rollouts [N, 25, 2]. `lead` [N, 16, 2]: the leader's history in the ego's frame (NaN rows:
    no leader -> constant velocity)."""
    N = len(ego)
    cv = constant_velocity_2pt(ego)
    if lead is None or N == 0:
        return cv
    has = ~np.isnan(lead[:, 0, 0])
    if not has.any():
        return cv
    e, L = ego[has, :, 1].astype(np.float64), lead[has, :, 1].astype(np.float64)
    # history speeds and accelerations (central differences), gaps and closing speeds
    v_h = (e[:, 2:] - e[:, :-2]) / (2 * DT)
    a_h = (e[:, 2:] - 2 * e[:, 1:-1] + e[:, :-2]) / DT**2
    vl_h = (L[:, 2:] - L[:, :-2]) / (2 * DT)
    gap_h = L[:, 1:-1] - e[:, 1:-1] - VEH_LEN_M
    k = slice(-10, None)  # the last 2 s
    v_now = (e[:, -1] - e[:, -2]) / DT
    vl_now = (L[:, -1] - L[:, -2]) / DT
    vmax = np.maximum(v_h.max(1), v_now)
    best, best_err = None, np.full(len(e), np.inf)
    for T in IDM_T:
        for a in IDM_A:
            for ve in IDM_V_EXTRA:
                v0 = vmax + ve
                pred = _idm_acc(v_h[:, k], gap_h[:, k], v_h[:, k] - vl_h[:, k], T, a, v0[:, None])
                err = ((pred - a_h[:, k]) ** 2).mean(1)
                upd = err < best_err
                best_err = np.where(upd, err, best_err)
                p = np.stack([np.full(len(e), T), np.full(len(e), a), v0], 1)
                best = p if best is None else np.where(upd[:, None], p, best)
    T, a, v0 = best[:, 0], best[:, 1], best[:, 2]
    y, v = np.zeros(len(e)), np.maximum(v_now, 0.0)
    yl = L[:, -1]
    h = DT / substeps
    out = np.empty((len(e), IFACE.fut_len))
    for step in range(IFACE.fut_len):
        for _ in range(substeps):
            acc = _idm_acc(v, yl - y - VEH_LEN_M, v - vl_now, T, a, v0)
            acc = np.maximum(acc, -9.0)
            v_new = np.maximum(v + acc * h, 0.0)
            y = y + 0.5 * (v + v_new) * h
            v = v_new
            yl = yl + vl_now * h
        out[:, step] = y
    res = cv.copy()
    res[has, :, 1] = out
    return res


def leader_histories(n: int, owner: np.ndarray, slot: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """[n, 16, 2] leader histories (NaN where a sample has no leader)."""
    rows = leaders(n, owner, slot, nbr)
    out = np.full((n, IFACE.hist_len, 2), np.nan, np.float32)
    out[rows >= 0] = nbr[rows[rows >= 0]]
    return out
