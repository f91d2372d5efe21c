"""The plant's own record of a run: what the robot really did, per control period, for `amber-hil plot`.

The controller side records what it estimates (telemetry: GRFs from the drives' torques, COM from
the estimated q). The paper's figures need the truth beside it: the floor's force on each foot, the
ZMP those forces make, which feet carry load (the SS/DS domains) and the robot's COM. `PlantTrace`
keeps one row of these per cycle in blocks of `BLOCK_ROWS` preallocated rows (a new block once per
65 s of simulated time at 1 kHz, never per row) and writes them as one .npz when the plant stops.

Columns (one row per control period, after the period's physics):
  t        s      plant time
  grf      N, N*m (Fx, Fz, tau_y) of the floor on the left foot, then the right; tau_y about the sole point
  sole_x   m      world x of each sole point (left, right)
  loaded   1      the foot carries load (the plant's touchdown / lift-off hysteresis)
  com      m      the robot's centre of mass (x, z), world
The ZMP is `zmp_from_forces(grf, sole_x)`: the centre of pressure of both feet together.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

BLOCK_ROWS = 1 << 16
COLUMNS = {"t": (), "grf": (6,), "sole_x": (2,), "loaded": (2,), "com": (2,)}
MIN_LOAD_N = 1.0  # below this total normal force there is no ZMP (the robot is in the air or fallen off)


def zmp_from_forces(grf: np.ndarray, sole_x: np.ndarray) -> np.ndarray:
    """World x of the centre of pressure of both feet, per row; nan where they carry less than MIN_LOAD_N.

    For foot i with normal force Fz_i and moment tau_i about its sole point at x_i, its own centre of
    pressure is x_i - tau_i / Fz_i (the moment of Fz_i about the sole point is -(p - x_i) Fz_i); the
    ZMP is the Fz-weighted mean of the two (paper eq. 3 with the feet's forces summed).
    """
    grf = np.atleast_2d(grf)
    sole_x = np.atleast_2d(sole_x)
    fz = grf[:, [1, 4]]
    tau = grf[:, [2, 5]]
    total = fz.sum(axis=1)
    moment = (fz * sole_x - tau).sum(axis=1)
    out = np.full(len(total), np.nan)
    ok = total > MIN_LOAD_N
    out[ok] = moment[ok] / total[ok]
    return out


class PlantTrace:
    """Per-cycle truth of a `MujocoPlant`; `record(plant)` after each period, `save(path)` at the end."""

    def __init__(self) -> None:
        self._blocks: list[dict[str, np.ndarray]] = []
        self._row = BLOCK_ROWS  # no block yet: the first record() allocates one
        self.rows = 0

    def _new_block(self) -> None:
        self._blocks.append({name: np.zeros((BLOCK_ROWS, *shape)) for name, shape in COLUMNS.items()})
        self._row = 0

    def record(self, plant: Any) -> None:
        """One row from a `sim_plant.physics.MujocoPlant` (its forces, sole sites, load flags, COM)."""
        if self._row == BLOCK_ROWS:
            self._new_block()
        b, i = self._blocks[-1], self._row
        b["t"][i] = plant.t
        b["grf"][i] = plant.contact_force
        d = plant.data
        for k, site in enumerate(plant.sole_sites):
            b["sole_x"][i, k] = d.site_xpos[site][0]
        b["loaded"][i] = plant.contact
        com = d.subtree_com[0]  # the world body's subtree: the whole robot (the world itself has no mass)
        b["com"][i, 0], b["com"][i, 1] = com[0], com[2]
        self._row += 1
        self.rows += 1

    def arrays(self) -> dict[str, np.ndarray]:
        """The rows recorded so far, one array per column."""
        if not self._blocks:
            return {name: np.zeros((0, *shape)) for name, shape in COLUMNS.items()}
        out = {}
        for name in COLUMNS:
            parts = [b[name] for b in self._blocks[:-1]] + [self._blocks[-1][name][: self._row]]
            out[name] = np.concatenate(parts)
        out["loaded"] = out["loaded"].astype(bool)
        return out

    def save(self, path: Path | str) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **self.arrays())
        return path


def load_trace(path: Path | str) -> dict[str, np.ndarray]:
    """A saved trace, with the ZMP of its forces added as `zmp`."""
    with np.load(Path(path)) as f:
        out = {name: f[name] for name in f.files}
    missing = [c for c in COLUMNS if c not in out]
    if missing:
        raise ValueError(f"{path}: not a plant trace (no column(s) {', '.join(missing)}); it has {', '.join(out)}")
    out["zmp"] = zmp_from_forces(out["grf"], out["sole_x"])
    return out
