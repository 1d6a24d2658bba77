"""Calibration of the particle model by gradient descent through virtual tests
(docs/calibration.md).

- :mod:`.arrangements`: cubic, FCC and random periodic cells (units of d).
- :mod:`.elastic`: the exact small-strain tensor of a periodic arrangement and its
  engineering constants (E, nu along an axis, Zener ratio, Hill averages).
- :mod:`.specimen`: uniaxial and tension-to-failure tests on a finite specimen through
  the model's own forces and the virial stress of Eq. 9.
- :mod:`.fit`: the optax fit of (a or E', p) to E, nu; the reachable nu.
- :mod:`.calibrate`: all of it for one material, and the TOML output.

Run everything inside ``with jax.enable_x64(True):``.
"""
from .arrangements import Cell, lattice_cell, make_cell, random_packing
from .calibrate import calibrate, fit_strength, read_material, write_toml
from .elastic import elastic_tensor, moduli, periodic_bonds
from .fit import Fit, fit_elastic, gradient_check, reachable_nu
from .specimen import specimen_model, specimen_neighbors, tension_to_failure, uniaxial

__all__ = ["Cell", "lattice_cell", "make_cell", "random_packing", "calibrate", "fit_strength",
           "read_material", "write_toml", "elastic_tensor", "moduli", "periodic_bonds", "Fit",
           "fit_elastic", "gradient_check", "reachable_nu", "specimen_model", "specimen_neighbors",
           "tension_to_failure", "uniaxial"]
