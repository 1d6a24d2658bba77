"""Per-particle stress: the SPH / virial reading of the pair forces (Eq. 9).

Eq. 9 shows the pair force of the potential as the SPH discretisation of
div(sigma). Its per-particle counterpart is the virial stress

    sigma_i = -(1 / V_i) [ sum_j f_ij (x) r_ij / 2 + sum_walls f_iw (x) r_iw ],

f_ij the force on i from j, r_ij = x_i - x_j, r_iw = x_i minus its contact point on
the wall (each pair shares its virial between its two particles; a rigid wall takes
none), V_i the particle's volume (its lattice cell for a compact solid, the sphere for
a grain), taken in the reference configuration: the result is the Kirchhoff stress
J sigma, equal to the Cauchy stress to first order in the strain. Tension is
positive. For a homogeneously strained lattice the volume average of sigma_i is the
macroscopic stress of the assembly.
"""
from __future__ import annotations

import jax.numpy as jnp


def particle_stress(model, params, state, d=None):
    """sigma_i [Pa], shape (N, 3, 3), at the state's positions and bond status
    (forces evaluated with v_{n-1/2}, as in the step). ``d``: ``model.derived(params,
    topology)``; default the model's topology's (``Model.derived``: compiled, pass ``d``)."""
    d = model.derived(params) if d is None else d
    nbrs = model.contact_list.update(state.x, state.nbrs) if model.features.contacts else None
    _, aux = model.forces(params, d, state.x0, state.v, state.t, state.intact, nbrs, stress=True, u=state.u)
    return aux.virial / d.volume[:, None, None]


def mean_stress(model, params, state, d=None):
    """Volume-weighted mean of sigma_i over all particles: sum_i W_i / sum_i V_i [Pa]."""
    d = model.derived(params) if d is None else d
    sig = particle_stress(model, params, state, d)
    return jnp.einsum("nij,n->ij", sig, d.volume) / jnp.sum(d.volume)
