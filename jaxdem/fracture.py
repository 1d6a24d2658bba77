"""The energy bonds take with them when they break (the fracture energy of the balance).

A bond that breaks at x_n leaves the step's sum of forces: the energy it stored, minus
the half step of its work that the leapfrog kinetic energy has not seen, is booked as
fracture energy, so that the energy balance of :meth:`jaxdem.model.Model.observe` stays
closed through fracture.
"""
from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from . import contacts as C
from . import multibody as MB
from . import native as NV
from . import potential


def released_room(n_bonds: int) -> int:
    """How many bonds breaking in one step :func:`released` books from a list of them
    (more: a pass over every bond): 1/64 of the bonds, at least 64."""
    return max(64, n_bonds // 64)


def _booked(model, params, d, st, sel, gone):
    """Phi(r_n) - Phi'(r_n) (r_n - r_{n-1}) / 2 summed over the bonds ``sel`` (None: all)
    where ``gone``: their energy (their contact slot is masked while they hold) minus
    half their work over the last step, of which the leapfrog kinetic energy has seen
    only half (the bond force is in F_{n-1}, not in F_n). The strain is the bond term's
    (:func:`jaxdem.contacts.bond_geometry`) and r_n - r_{n-1} is computed without
    cancellation too: (|dx|^2 - |dx - delta|^2) / (r_n + r_{n-1}), delta = dt (v_i - v_j)."""
    b = d.bond
    pick = (lambda a: a) if sel is None else (lambda a: a[sel])
    i, j, r_e = pick(b.i), pick(b.j), pick(b.r_e)
    d0, du, dv = C.bond_vectors(st.x0, st.u, st.v, i, j)
    ref = None if b.dX is None else pick(b.dX)
    dx, r_use, u, ok = C.bond_geometry(d0, du, ref, r_e)
    delta = params.dt * dv   # v_{n-1/2}: x_n - x_{n-1} = dt v
    ddx = dx - delta
    r_prev = jnp.sqrt(C.dot3(ddx, ddx))
    rn = jnp.where(ok, r_use, 0.0)
    span = rn + r_prev
    dr = (2.0 * C.dot3(dx, delta) - C.dot3(delta, delta)) / jnp.where(span > 0, span, 1.0)
    geo = (r_use, r_e, pick(b.rbar), pick(b.alpha), pick(b.ae))
    if model.features.damage_band:   # zero at eps >= eps_c: no half-step correction
        soft = (pick(b.eps_c), pick(b.band))
        dphi = potential.soft_bond_force(*geo, *soft, u)
        energy = potential.soft_bond_energy(*geo, *soft, u)
    else:
        dphi = potential.bond_force(*geo, u)
        energy = potential.bond_energy(*geo, u)
    energy = jnp.where(ok, energy, 0.0)
    return jnp.sum(jnp.where(gone, energy - 0.5 * dphi * dr, 0.0))


def released(model, params, d, st, intact, n_broken=None):
    """Energy bonds take with them when they break at x_n (:func:`_booked`; ``n_broken``,
    how many broke, where the bond kernel counted them). Evaluated only in the steps
    where a bond breaks; with the fused kernels over the bonds that broke
    (:func:`jaxdem.native.gone` lists them, up to :func:`released_room`; more: over
    every bond), since a pass over every bond costs 16 ns a bond in each such step,
    3.5x the bonded block's step while it fractures."""
    zero = lambda _: jnp.zeros((), st.u.dtype)
    every = lambda _: _booked(model, params, d, st, None, st.intact & ~intact)
    if n_broken is None:
        return lax.cond(jnp.any(st.intact & ~intact), every, zero, None)
    room = released_room(model.n_bonds)
    if not model.native or room >= model.n_bonds:
        return lax.cond(n_broken > 0, every, zero, None)

    def few(_):
        sel, count = NV.gone(st.intact, intact, room)
        return _booked(model, params, d, st, sel, jnp.arange(room) < count)
    branch = jnp.where(n_broken == 0, 0, jnp.where(n_broken <= room, 1, 2))
    return lax.switch(branch, (zero, few, every), None)


def released_multibody(model, params, d, st, intact, tot):
    """Energy the multibody term releases when bonds break at x_n: W_old(x_n) -
    W_new(x_n) plus (f_old - f_new) . (dx_n - dx_{n-1}) / 2, the half step of work the
    leapfrog kinetic energy did not see (the booking of :func:`released`). ``tot``: the
    step's :class:`jaxdem.terms.Totals` (the term's forces and energy with ``intact``)."""
    b = d.bond
    d0, du, _ = C.bond_vectors(st.x0, st.u, st.v, b.i, b.j)
    dx = d0 + du

    def gone(_):
        f_old, w_old = MB.terms(dx, b.i, b.j, st.intact.astype(dx.dtype), d.multibody, model.n,
                                du=(d0 - d.multibody.dX) + du)
        ddx = params.dt * (st.v[b.i] - st.v[b.j])
        return (jnp.sum(w_old) - tot.multibody_energy
                + 0.5 * jnp.sum((f_old - tot.multibody_force) * ddx))
    return lax.cond(jnp.any(st.intact & ~intact), gone, lambda _: jnp.zeros((), dx.dtype), None)
