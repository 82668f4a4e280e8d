"""Hand-made scenes for the tests."""

import numpy as np

from deeptrack_train.ngsim import Scene


def scene(tracks: dict[int, tuple], t0: float = 0.0, t1: float = 8.0, dt: float = 0.1) -> Scene:
    """tracks: vid -> (x, y0, v, lane) or a function t -> (x, y, lane), sampled at dt on [t0, t1]."""
    vid, ts, xs, ys, ls = [], [], [], [], []
    n = int(round((t1 - t0) / dt)) + 1
    for k, spec in tracks.items():
        for i in range(n):
            t = t0 + i * dt
            if callable(spec):
                out = spec(t)
                if out is None:
                    continue
                x, y, lane = out
            else:
                x, y0, v, lane = spec
                y = y0 + v * t
            vid.append(k)
            ts.append(t)
            xs.append(x)
            ys.append(y)
            ls.append(lane)
    return Scene(np.array(vid), np.array(ts), np.array(xs), np.array(ys), np.array(ls))
