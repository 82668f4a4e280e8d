"""The model interface: the one place that fixes sampling, grid geometry and tensor layout.

`export.py` writes these values into the ONNX `metadata_props`; the daemon reads them from there and
never hard-codes them. `docs/model-interface.md` describes them for people.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

INTERFACE_VERSION = "deeptrack-interface/1"


@dataclass(frozen=True)
class Interface:
    dt_s: float = 0.2  # sampling period of history and future
    hist_len: int = 16  # 3 s of history, t0-3.0 .. t0 inclusive
    fut_len: int = 25  # 5 s of future, t0+0.2 .. t0+5.0
    grid_lanes: int = 3  # left, same, right lane (Lane_ID - 1, Lane_ID, Lane_ID + 1)
    grid_cells: int = 13  # longitudinal cells per lane
    cell_m: float = 4.572  # 15 ft
    half_range_m: float = 27.432  # 90 ft: a neighbour counts when |dy| < half_range_m
    time_eps_s: float = 1e-6  # tolerance when deciding whether a track covers a time

    @property
    def n_slots(self) -> int:
        return self.grid_lanes * self.grid_cells

    @property
    def ego_slot(self) -> int:
        return (self.grid_lanes // 2) * self.grid_cells + self.grid_cells // 2

    def metadata(self) -> dict[str, str]:
        d = {k: str(v) for k, v in asdict(self).items()}
        d["n_slots"] = str(self.n_slots)
        d["ego_slot"] = str(self.ego_slot)
        d["interface_version"] = INTERFACE_VERSION
        return d


IFACE = Interface()
