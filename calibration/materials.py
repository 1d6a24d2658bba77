"""The calibrated materials of the paper's two examples, as TOML the scenes
load ([materials.<name>] fields) with the achieved values beside them:

- concrete: E = 30 GPa, nu = 0.18, f_t = 2.7 MPa, rho = 2300, cubic, r_infl = 4 R (2d);
- steel (the hammer): E = 200 GPa, rho = 8000, cubic, r_infl = 4 R, p = 0 (no nu target:
  steel's 0.3 is outside the cubic range, see README);
- soil: E = 2.76 MPa, rho = 855, cubic grains, r_infl = 2 R: no bonds; the contact
  area factor that gives the cubic packing E in compression along an axis.

    .venv/bin/python calibration/materials.py      (about 3 minutes on 2 CPU cores)
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import tomli_w

import jax

from jaxdem.calibration import calibrate, elastic_tensor, lattice_cell, periodic_bonds, write_toml

HERE = Path(__file__).parent


def soil():
    """Grains touching on a cubic lattice: a contact in compression is the bar of
    Eq. 4 with r_e = d, so the packing's compressive modulus along an axis is that of
    the nearest-neighbour lattice, E = C11 (C12 = 0, and C44 = 0: no shear stiffness
    without friction). contact_area_factor = E / C11(a = 1, E' = E)."""
    E = 2.76e6
    C = np.asarray(elastic_tensor(periodic_bonds(lattice_cell("cubic"), 2.0), 1.0, 0.0, E))
    a_c = E / (1.0 / np.linalg.inv(C[:3, :3])[2, 2])
    return {"name": "soil",
            "material": {"density": 855.0, "young": E, "contact_area_factor": float(a_c), "r_infl": 2.0,
                         "tensile_strength": 0.0},
            "calibration": {"lattice": "cubic", "r_infl": 2.0, "target": {"young": E},
                            "note": "compressive modulus along a cube axis of touching grains; "
                                    "C44 = 0 (shear is carried by friction only)",
                            "periodic": {"young": float(E), "C11_at_a1": float(C[0, 0]), "C12": float(C[0, 1])}}}


def main():
    with jax.enable_x64(True):
        conc = calibrate("cubic", 4.0, 30e9, 0.18, 2.7e6, name="concrete", density=2300.0, n=10)
        steel = calibrate("cubic", 4.0, 200e9, None, None, name="steel", density=8000.0, n=10)
    recs = [conc, steel, soil()]
    for r in recs:
        write_toml([r], HERE / f"{r['name']}.toml")
    (HERE / "materials.json").write_text(json.dumps(recs, indent=1))
    for r in recs:
        print(r["name"], json.dumps(r["material"]), json.dumps(r["calibration"].get("specimen", {})))


if __name__ == "__main__":
    main()
