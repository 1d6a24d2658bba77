"""The force terms of the step (Eq. 10: F_i + F_d + F_e + F_b), one function each.

A term reads an :class:`Inputs` (the state at step n and what follows from the
parameters) and returns a :class:`Contribution`: its force on every particle, the
dissipative part of it, its elastic energy, and where it has them its virial, torques,
boundary reactions and powers, and the state it carries to the next step (spring
displacements, bond status). :func:`jaxdem.build.build` selects the terms a scene
needs into the static tuple :attr:`jaxdem.model.Model.terms`; :func:`total` sums them.
A scene without friction traces no friction code, one without boundaries no boundary
code, and the fused CPU kernels (:mod:`jaxdem.native`) are terms of their own whose
derivatives are those of the pure-JAX term beside them.

Adding a term: write ``def my_term(model, inp) -> Contribution`` and add it to the
tuple :func:`jaxdem.build.select_terms` returns (docs/architecture.md).
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

import jax
import jax.numpy as jnp

from . import coefficients as K
from . import contacts as C
from . import granular as G
from . import multibody as MB
from . import native as NV
from .bonds import break_bonds
from .boundaries import wall_forces, wall_geometry
from .motion import table_motion, tables_motion
from .potential import strain_of_stretch
from .derive import CONTACT_TABLE, pytree_dataclass


@pytree_dataclass
class Springs:
    """Spring displacements [m] of the granular terms (:mod:`jaxdem.granular`): the
    tangential and rolling springs of each contact-list slot (capacity, 3) and of each
    particle at each boundary (B, N, 3); None where the scene has no such spring."""

    contact_tangential: Any = None
    contact_rolling: Any = None
    wall_tangential: Any = None
    wall_rolling: Any = None


@dataclass
class Inputs:
    """What the terms read at step n: positions x0 + u, v = v_{n-1/2}, time, the bond
    status, the contact list, the spins omega = w_{n-1/2} and the springs of the last
    step (zero where absent), the bond of each list slot (-1: none), and whether the
    virial is wanted (``stress``) and the bond kernel makes the fracture test."""

    params: Any
    d: Any
    x0: Any
    u: Any
    v: Any
    t: Any
    intact: Any
    nbrs: Any
    omega: Any = None
    springs: Springs = dataclasses.field(default_factory=Springs)
    slot_bond: Any = None
    stress: bool = False
    fracture_test: bool = False


jax.tree_util.register_dataclass(
    Inputs, data_fields=["params", "d", "x0", "u", "v", "t", "intact", "nbrs", "omega", "springs",
                         "slot_bond"], meta_fields=["stress", "fracture_test"])


class Contribution(NamedTuple):
    """What one term adds to the step (None: nothing of that kind)."""

    force: Any                      # (N, 3) [N]
    dissipative: Any = None         # (N, 3): the non-conservative part of ``force``
    elastic: Any = None             # [J]
    virial: Any = None              # (N, 3, 3) [N m], Eq. 9
    torque: Any = None              # (N, 3) [N m]
    reactions: Any = None           # (B, 3) [N] boundary reactions
    boundary_power: Any = None      # sum f . V_b [W]
    boundary_dissipation: Any = None   # sum f_d . V_b [W]
    spring_energy: Any = None       # stored in the granular springs [J]
    springs: Springs | None = None  # the springs after this step
    intact: Any = None              # bond status after the fracture test
    n_broken: Any = None            # bonds the test broke
    multibody_force: Any = None     # (n_b, 3) pair forces of the multibody term
    multibody_energy: Any = None


class Totals(NamedTuple):
    """The sum of a step's contributions (:func:`total`)."""

    force: Any
    dissipative: Any
    elastic: Any            # all stored energy, the springs' included [J]
    spring_energy: Any
    reaction: Any           # (B, 3)
    boundary_power: Any
    boundary_dissipation: Any
    torque: Any = None
    virial: Any = None
    springs: Springs = Springs()
    intact: Any = None
    n_broken: Any = None
    multibody_force: Any = None
    multibody_energy: Any = None


def total(model, terms, inp: Inputs) -> Totals:
    """Evaluate ``terms`` in order and sum them. A term that makes the fracture test
    (the fused bond kernel) passes the new bond status to the terms after it."""
    x = inp.x0
    zero = jnp.zeros((), x.dtype)
    add = lambda a, b: b if a is None else (a if b is None else a + b)
    F = Fd = W = T = E = S = Pb = Pd = None
    reaction, springs, extra = jnp.zeros((0, 3), x.dtype), {}, {}
    for term in terms:
        c = term(model, inp)
        F, Fd, E, W, T = add(F, c.force), add(Fd, c.dissipative), add(E, c.elastic), add(W, c.virial), add(T, c.torque)
        S, Pb, Pd = add(S, c.spring_energy), add(Pb, c.boundary_power), add(Pd, c.boundary_dissipation)
        if c.reactions is not None:
            reaction = c.reactions
        if c.springs is not None:
            springs.update({k: v for k, v in vars(c.springs).items() if v is not None})
        if c.intact is not None:
            inp = dataclasses.replace(inp, intact=c.intact)
        extra.update({k: getattr(c, k) for k in ("n_broken", "multibody_force", "multibody_energy")
                      if getattr(c, k) is not None})
    S = zero if S is None else S
    E = S if E is None else E + S
    Fd = jnp.zeros_like(x) if Fd is None else Fd
    if model.features.rotations and T is None:
        T = jnp.zeros_like(x)
    if inp.stress and W is None:   # no term with a virial: zero stress
        W = jnp.zeros(x.shape + (3,), x.dtype)
    return Totals(force=F, dissipative=Fd, elastic=E, spring_energy=S, reaction=reaction,
                  boundary_power=zero if Pb is None else Pb,
                  boundary_dissipation=zero if Pd is None else Pd, torque=T, virial=W,
                  springs=Springs(**springs), intact=inp.intact, **extra)


def with_derivatives_of(reference):
    """Decorate a kernel term: its value is the kernel's, its jvp (and so its gradient)
    the jvp of the pure-JAX ``reference`` (the very function the JAX path sums), whose
    values serve as the primal of a differentiated evaluation, so that derivatives of
    any order go through JAX (the kernel itself has none). Fields the kernel gives and
    the reference leaves out (a dissipative part that is zero) are zeros there."""
    def wrap(kernel):
        @functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
        def term(model, inp):
            return kernel(model, inp)

        @term.defjvp
        def _jvp(model, primals, tangents):
            (inp,), (dinp,) = primals, tangents
            shape = jax.eval_shape(functools.partial(kernel, model), inp)
            ref, dref = jax.jvp(functools.partial(reference, model), (inp,), (dinp,))
            zero = lambda s: jnp.zeros(s.shape, s.dtype)
            # the springs (a pytree) are the reference's, of the same structure
            tree = lambda s: isinstance(s, Springs)
            out = [None if s is None else r if tree(s) else (zero(s) if r is None else r)
                   for s, r in zip(shape, ref)]
            dout = [None if s is None else d if tree(s) else np.zeros(s.shape, jax.dtypes.float0)
                    if not jnp.issubdtype(s.dtype, jnp.inexact) else (zero(s) if d is None else d)
                    for s, d in zip(shape, dref)]
            return Contribution(*out), Contribution(*dout)

        functools.update_wrapper(term, kernel)
        return term
    return wrap


def _scatter(n, i, j, f):
    """Pair forces f on i and -f on j, summed per particle (rows of index n dropped)."""
    return jnp.zeros((n, 3), f.dtype).at[i].add(f, mode="drop").at[j].add(-f, mode="drop")


def _virial(n, i, j, f, dx):
    """-sum_j f_ij (x) r_ij / 2 per particle (Eq. 9's virial, :mod:`jaxdem.stress`)."""
    w = -0.5 * f[:, :, None] * dx[:, None, :]
    return jnp.zeros((n, 3, 3), f.dtype).at[i].add(w, mode="drop").at[j].add(w, mode="drop")


# ----------------------------------------------------------------- external
def external(model, inp: Inputs) -> Contribution:
    """Eq. 10's F_e: gravity and the prescribed loads (constant: :mod:`jaxdem.derive`)."""
    return Contribution(force=inp.d.f_ext)


def global_damping(model, inp: Inputs) -> Contribution:
    """Mass-proportional global damping -c m v (run.global_damping = c [1/s])."""
    with jax.named_scope("global_damping"):
        f = -inp.params.global_damping * inp.d.mass[:, None] * inp.v
        return Contribution(force=f, dissipative=f)


# -------------------------------------------------------------------- bonds
def bonds(model, inp: Inputs) -> Contribution:
    """Bonds (Eqs. 3-4 with the dashpot of Eq. 10), in pure JAX; the fracture test was
    made by the step (:func:`jaxdem.bonds.break_bonds`). With the damage surrogate
    (``damage_band``) the smooth softening of :func:`jaxdem.potential.soft_bond_force`."""
    ft, b, n = model.features, inp.d.bond, model.n
    with jax.named_scope("bond_forces"):
        w = inp.intact.astype(inp.x0.dtype)[:, None]
        d0, du, dv = C.bond_vectors(inp.x0, inp.u, inp.v, b.i, b.j)
        soft = (b.eps_c, b.band) if ft.damage_band else None
        f, e, fd = C.bond_pairs(d0, du, dv, b.r_e, b.rbar, b.ae, b.alpha, b.c, jnp.ones(b.i.shape, bool),
                                damping=ft.pair_damping, soft=soft, ref=b.dX)
        dx = d0 + du
        return Contribution(force=_scatter(n, b.i, b.j, f * w),
                            dissipative=_scatter(n, b.i, b.j, fd * w) if ft.pair_damping else None,
                            elastic=jnp.sum(e * w[:, 0]),
                            virial=_virial(n, b.i, b.j, f * w, dx) if inp.stress else None)


def fracture_test(bond, x0, u, v, intact):
    """Status after the sharp fracture test at x0 + u: a bond intact before stays intact
    while its strain (from its reference vector and displacement difference,
    :func:`jaxdem.contacts.bond_geometry`) is below eps_c (:func:`jaxdem.bonds.break_bonds`)."""
    d0, du, _ = C.bond_vectors(x0, u, v, bond.i, bond.j)   # the bond term's own gather
    stretch = C.bond_geometry(d0, du, bond.dX, bond.r_e)[2]
    return break_bonds(intact, strain_of_stretch(stretch), bond.eps_c)


def bonds_tested(model, inp: Inputs) -> Contribution:
    """The JAX path of :func:`bonds_kernel`: the fracture test (when ``inp.fracture_test``)
    then :func:`bonds` on the bonds left intact."""
    if not inp.fracture_test:
        return bonds(model, inp)._replace(intact=inp.intact)
    on = fracture_test(inp.d.bond, inp.x0, inp.u, inp.v, inp.intact)
    return bonds(model, dataclasses.replace(inp, intact=on))._replace(
        intact=on, n_broken=jnp.sum(inp.intact & ~on, dtype=jnp.int32))


@with_derivatives_of(bonds_tested)
def bonds_kernel(model, inp: Inputs) -> Contribution:
    """:func:`bonds` by the fused kernel (:func:`jaxdem.native.bonds`), which also makes
    the sharp fracture test when ``inp.fracture_test`` (the status after it is passed on
    to the later terms: an intact bond masks its pair's contact)."""
    ft, b = model.features, inp.d.bond
    with jax.named_scope("bond_forces"):
        flags = NV.DAMPING * ft.pair_damping + NV.FRACTURE * inp.fracture_test
        # d0 given (a run's constant): x0 is the reference and the kernel gathers no x0;
        # else it gathers x0 and takes dX as the reference (bonds' bond_geometry)
        gather = b.d0 is None
        if gather:
            ref = b.dX if b.dX is not None else C.relative_position(inp.x0, jnp.zeros_like(inp.u), b.i, b.j)
            d0 = jnp.transpose(ref)
        else:
            d0 = b.d0
        with NV.scopes(pair_damping=ft.pair_damping):
            F, Fd, e, on, broken = NV.bonds(flags, inp.x0, inp.u, inp.v, b.i, b.j, b.r_e, b.rbar, b.ae,
                                            b.alpha, b.c, inp.intact, b.eps_c, b.kd, d0, gather)
        if not inp.fracture_test:
            on, broken = inp.intact, None
        return Contribution(force=F, dissipative=Fd, elastic=e, intact=on, n_broken=broken)


def multibody(model, inp: Inputs) -> Contribution:
    """The optional non-central term of the bonded particles (:mod:`jaxdem.multibody`)."""
    b = inp.d.bond
    with jax.named_scope("multibody"):
        d0, du, _ = C.bond_vectors(inp.x0, inp.u, inp.v, b.i, b.j)
        dx = d0 + du
        fm, wm = MB.terms(dx, b.i, b.j, inp.intact.astype(dx.dtype), inp.d.multibody, model.n,
                          du=(d0 - inp.d.multibody.dX) + du)
        return Contribution(force=_scatter(model.n, b.i, b.j, fm), elastic=jnp.sum(wm),
                            virial=_virial(model.n, b.i, b.j, fm, dx) if inp.stress else None,
                            multibody_force=fm, multibody_energy=jnp.sum(wm))


# ----------------------------------------------------------------- contacts
def _contact_mask(model, inp: Inputs):
    """The list's pairs (i, j), valid slots and their indices with invalid ones at 0:
    an empty slot (index N) is out, and so is the pair of an intact bond, whose bond
    replaces the contact (``exclusive``)."""
    i, j = inp.nbrs.idx[0], inp.nbrs.idx[1]
    mask = i < model.n
    if model.features.exclusive:
        sb = inp.slot_bond
        mask = mask & ~((sb >= 0) & inp.intact[jnp.maximum(sb, 0)])
    return i, j, mask, jnp.where(mask, i, 0), jnp.where(mask, j, 0)


class PairLaw(NamedTuple):
    """The contact law's per-pair coefficients: mean radius, radii, A E', alpha, the
    dashpot and Eq. 5 scales 2 ratio sqrt(m_eff), mu_d, m_eff, lambda_d and the granular
    tables' rows (None where unused)."""

    rbar: Any
    R_i: Any
    R_j: Any
    ae: Any
    alpha: Any
    c: Any
    eta: Any
    mu: Any
    m_eff: Any
    lam: Any
    kt: Any = None
    kr: Any = None
    mur: Any = None


def pair_law(model, d, i, j) -> PairLaw:
    """Contact coefficients of the pairs (i, j). A scene whose particles share one
    material and one size (``model.uniform``, known at build time) uses scalars and
    gathers nothing; otherwise (R, m) is gathered packed and the mixed coefficients by
    pair type (material_i M + material_j)."""
    P = d.pair
    names = [k for k in vars(P) if getattr(P, k) is not None]
    if model.uniform is not None:
        m0 = model.uniform
        R, mass = d.radius[0], d.mass[0]
        R_i = R_j = R
        m_eff = 0.5 * mass
        c = {k: getattr(P, k)[m0, m0] for k in names}
    else:
        pm = jnp.stack([d.radius, d.mass], axis=1)
        pi, pj = pm[i], pm[j]
        R_i, R_j = pi[:, 0], pj[:, 0]
        m_eff = K.reduced_mass(pi[:, 1], pj[:, 1])
        nm = P.e_prime.shape[0]
        tab = jnp.stack([getattr(P, k).reshape(-1) for k in names], axis=1)[d.material[i] * nm + d.material[j]]
        c = {k: tab[:, n] for n, k in enumerate(names)}
    sm = jnp.sqrt(m_eff)
    return PairLaw(rbar=0.5 * (R_i + R_j), R_i=R_i, R_j=R_j,
                   ae=K.contact_ae(c["contact_area_factor"], c["e_prime"], R_i, R_j),
                   alpha=c["penetration_fraction"], c=2 * c["damping_ratio"] * sm,
                   eta=2 * c["friction_viscosity_ratio"] * sm, mu=c["friction"], m_eff=m_eff,
                   lam=c["damping_ratio"],
                   kt=c.get("tangential_stiffness"), kr=c.get("rolling_stiffness"),
                   mur=c.get("rolling_friction"))


def contacts(model, inp: Inputs) -> Contribution:
    """Granular contacts over the contact list (compression only, with the dashpot and
    Eq. 5's tangential force), in pure JAX."""
    ft, n = model.features, model.n
    with jax.named_scope("contact_forces"):
        i, j, mask, ic, jc = _contact_mask(model, inp)
        dx, dv = C.pair_vectors(inp.x0, inp.u, inp.v, ic, jc)
        law = pair_law(model, inp.d, ic, jc)
        f, e, fd = C.contact_pairs(dx, dv, law.rbar, law.ae, law.alpha, law.c, law.eta, law.mu, mask,
                                   damping=ft.pair_damping, friction=ft.pair_friction)
        iw, jw = jnp.where(mask, i, n), jnp.where(mask, j, n)
        dissipative = ft.pair_damping or ft.pair_friction
        return Contribution(force=_scatter(n, iw, jw, f),
                            dissipative=_scatter(n, iw, jw, fd) if dissipative else None,
                            elastic=jnp.sum(e),
                            virial=_virial(n, iw, jw, f, C.relative_position(inp.x0, inp.u, ic, jc))
                            if inp.stress else None)


@with_derivatives_of(contacts)
def contacts_kernel(model, inp: Inputs) -> Contribution:
    """:func:`contacts` by the fused kernel (:func:`jaxdem.native.contacts`)."""
    ft, d = model.features, inp.d
    with jax.named_scope("contact_forces"):
        flags = NV.DAMPING * ft.pair_damping + NV.FRICTION * ft.pair_friction
        tables = jnp.stack([getattr(d.pair, k).reshape(-1) for k in CONTACT_TABLE])
        if ft.exclusive:
            flags += NV.EXCLUSIVE
            slot, on = inp.slot_bond, inp.intact
        else:
            slot, on = jnp.zeros((0,), jnp.int32), jnp.zeros((0,), bool)
        with NV.scopes(pair_damping=ft.pair_damping, friction_eq5=ft.pair_friction):
            F, Fd, e, W = NV.contacts(flags, inp.x0, inp.u, inp.v, inp.nbrs.idx, d.radius, d.mass,
                                      d.material, tables, slot, on, virial=inp.stress)
        return Contribution(force=F, dissipative=Fd, elastic=e, virial=W)


def contacts_granular(model, inp: Inputs) -> Contribution:
    """:func:`contacts` with the granular terms (:mod:`jaxdem.granular`): the slip of
    the contact points with rotations, the tangential spring of the history model,
    torques and rolling resistance."""
    ft, n = model.features, model.n
    with jax.named_scope("contact_forces"):
        i, j, mask, ic, jc = _contact_mask(model, inp)
        dx, dv = C.pair_vectors(inp.x0, inp.u, inp.v, ic, jc)
        law = pair_law(model, inp.d, ic, jc)
        hist = ft.history and ft.pair_friction
        r, ok = C.safe_norm(dx, mask)
        nrm = dx / jnp.where(ok, r, 1.0)[..., None]
        if ft.rotations:   # the slip of the contact points
            wi, wj = inp.omega[ic], inp.omega[jc]
            dv = G.slip_velocity(dv, nrm, wi, wj, law.R_i, law.R_j)
        f, e, fd = C.contact_pairs(dx, dv, law.rbar, law.ae, law.alpha, law.c, law.eta, law.mu, mask,
                                   damping=ft.pair_damping, friction=ft.pair_friction and not hist)
        active = ok & (r < 2.0 * law.rbar)
        kn = K.stiffness(law.ae, 2.0 * law.rbar)
        p = C.dot3(f, nrm)      # the normal force (>= 0): the Coulomb limit's |F_n|
        springs, energy, torque = Springs(), jnp.zeros((), dx.dtype), None
        if hist:
            with jax.named_scope("tangential_history"):
                kt = law.kt * kn
                ftan, s_t, es = G.spring_slider(inp.springs.contact_tangential, nrm, G.tangential(dv, nrm),
                                                inp.params.dt, kt, K.dashpot(law.lam, law.m_eff, kt), law.mu * p, active)
                f, fd = f + ftan, fd + ftan
                springs, energy = dataclasses.replace(springs, contact_tangential=s_t), energy + jnp.sum(es)
        iw, jw = jnp.where(mask, i, n), jnp.where(mask, j, n)
        if ft.rotations:
            ti, tj = G.contact_torques(f, nrm, law.R_i, law.R_j)
            if ft.rolling:
                with jax.named_scope("rolling_resistance"):
                    reff = law.R_i * law.R_j / (law.R_i + law.R_j)
                    kr = law.kr * kn
                    vr = G._col(reff) * G.cross(wi - wj, nrm)
                    fr, s_r, er = G.spring_slider(inp.springs.contact_rolling, nrm, vr, inp.params.dt, kr,
                                                  K.dashpot(law.lam, law.m_eff, kr), law.mur * p, active)
                    couple = G._col(reff) * G.cross(nrm, fr)
                    ti, tj = ti + couple, tj - couple
                    springs, energy = dataclasses.replace(springs, contact_rolling=s_r), energy + jnp.sum(er)
            torque = jnp.zeros_like(inp.x0).at[iw].add(ti, mode="drop").at[jw].add(tj, mode="drop")
        dissipative = ft.pair_damping or ft.pair_friction
        return Contribution(force=_scatter(n, iw, jw, f),
                            dissipative=_scatter(n, iw, jw, fd) if dissipative else None,
                            elastic=jnp.sum(e), torque=torque, spring_energy=energy, springs=springs,
                            virial=_virial(n, iw, jw, f, C.relative_position(inp.x0, inp.u, ic, jc))
                            if inp.stress else None)


#: the rows the granular kernels add to the contact kernel's table: k_t / k_n, k_r / k_n, mu_r
GRANULAR_TABLE = ("tangential_stiffness", "rolling_stiffness", "rolling_friction")


@with_derivatives_of(contacts_granular)
def contacts_granular_kernel(model, inp: Inputs) -> Contribution:
    """:func:`contacts_granular` by the fused kernel (:func:`jaxdem.native.granular_contacts`):
    the tangential springs, spins, torques and rolling springs in the contact pass."""
    ft, d = model.features, inp.d
    F = NV.GranularFlag
    hist = ft.history and ft.pair_friction
    with jax.named_scope("contact_forces"):
        flags = (F.DAMPING * ft.pair_damping | F.FRICTION * ft.pair_friction | F.HISTORY * ft.history
                 | F.ROTATIONS * ft.rotations | F.ROLLING * ft.rolling | F.EXCLUSIVE * ft.exclusive)
        zero = jnp.zeros(d.pair.e_prime.size, inp.x0.dtype)
        tables = jnp.stack([getattr(d.pair, k).reshape(-1) for k in CONTACT_TABLE]
                           + [zero if getattr(d.pair, k) is None else getattr(d.pair, k).reshape(-1)
                              for k in GRANULAR_TABLE])
        if ft.exclusive:
            slot, on = inp.slot_bond, inp.intact
        else:
            slot, on = jnp.zeros((0,), jnp.int32), jnp.zeros((0,), bool)
        with NV.scopes(pair_damping=ft.pair_damping, friction_eq5=ft.pair_friction and not hist,
                       tangential_history=hist, rolling_resistance=ft.rolling):
            f, fd, torque, e, es, s_t, s_r = NV.granular_contacts(
                flags, inp.x0, inp.u, inp.v, inp.omega if ft.rotations else None, inp.nbrs.idx, d.radius,
                d.mass, d.material, tables, slot, on, inp.springs.contact_tangential if hist else None,
                inp.springs.contact_rolling if ft.rolling else None, inp.params.dt)
        return Contribution(force=f, dissipative=fd if ft.pair_damping or ft.pair_friction else None,
                            elastic=e, torque=torque, spring_energy=es,
                            springs=Springs(contact_tangential=s_t, contact_rolling=s_r))


# -------------------------------------------------------------- boundaries
def wall_motion(params, b, t, table: bool = False):
    """(velocity, displacement) of boundary b at time t ([3] each; b a slice: [B, 3]):
    it moves with wall_velocity while wall_motion[0] <= t < wall_motion[1], or, with
    ``table`` (a scene with a motion table: every boundary's motion is one), by its
    table wall_time, wall_table (:func:`jaxdem.motion.table_motion`)."""
    if table:
        return tables_motion(params.wall_time[b], params.wall_table[b], t) if isinstance(b, slice) \
            else table_motion(params.wall_time[b], params.wall_table[b], t)
    t0, t1 = params.wall_motion[b, 0], params.wall_motion[b, 1]
    moving = (t >= t0) & (t < t1)
    vel = jnp.where(moving[..., None], params.wall_velocity[b], 0.0)
    return vel, params.wall_velocity[b] * (jnp.clip(t, t0, t1) - t0)[..., None]


class WallLaw(NamedTuple):
    """One boundary against every particle: gap h, outward normal, velocity relative to
    the boundary, A E', alpha, the dashpot and Eq. 5 scales, lambda_d, and the
    boundary's velocity."""

    h: Any
    nrm: Any
    dv: Any
    ae: Any
    alpha: Any
    c: Any
    eta: Any
    lam: Any
    vel: Any


def wall_law(model, inp: Inputs, b: int, kind: str) -> WallLaw:
    p, d = inp.params, inp.d
    mat, R = d.material, d.radius
    vel, shift = wall_motion(p, b, inp.t, model.features.wall_tables)
    rel = (inp.x0 - p.wall_origin[b]) + (inp.u - shift)   # centre relative to the boundary
    h, nrm = wall_geometry(kind, rel, p.wall_shape[b])
    ae, lam, zt = K.wall_coefficients(p.e_prime[mat], p.contact_area_factor[mat], p.damping_ratio[mat],
                                      p.friction_viscosity_ratio[mat], R, p.wall_young[b],
                                      p.wall_damping[b], p.wall_viscosity[b])
    sm = jnp.sqrt(d.mass)
    return WallLaw(h=h, nrm=nrm, dv=inp.v - vel, ae=ae, alpha=p.penetration_fraction[mat],
                   c=2 * lam * sm, eta=2 * zt * sm, lam=lam, vel=vel)


def _boundary(model, inp: Inputs, b: int, kind: str):
    """Boundary b against every particle: (force, energy, dissipative part, law, torque,
    tangential spring, rolling spring, the springs' energy); with the granular terms the
    slip of the contact point, the tangential history, torques and rolling resistance."""
    ft, p, d = model.features, inp.params, inp.d
    mat, R, mass = d.material, d.radius, d.mass
    w = wall_law(model, inp, b, kind)
    if not ft.granular_terms:
        f, e, fd = wall_forces(w.h, w.nrm, w.dv, R, w.ae, w.alpha, w.c, w.eta, p.wall_friction[b],
                               damping=ft.wall_damping[b], friction=ft.wall_friction[b])
        return f, e, fd, w, None, None, None, 0.0
    hist = ft.history and ft.wall_friction[b]
    dv = G.wall_slip_velocity(w.dv, w.nrm, inp.omega, R) if ft.rotations else w.dv
    f, e, fd = wall_forces(w.h, w.nrm, dv, R, w.ae, w.alpha, w.c, w.eta, p.wall_friction[b],
                           damping=ft.wall_damping[b], friction=ft.wall_friction[b] and not hist)
    active, kn, pn = w.h < R, K.stiffness(w.ae, R), C.dot3(f, w.nrm)
    s_t = s_r = t = None
    energy = 0.0
    if ft.history:
        s_t = jnp.zeros_like(inp.x0)
    if hist:
        with jax.named_scope("tangential_history"):
            kt = p.tangential_stiffness[mat] * kn
            ftan, s_t, es = G.spring_slider(inp.springs.wall_tangential[b], w.nrm, G.tangential(dv, w.nrm),
                                            p.dt, kt, K.dashpot(w.lam, mass, kt), p.wall_friction[b] * pn,
                                            active)
            f, fd, energy = f + ftan, fd + ftan, energy + jnp.sum(es)
    if ft.rotations:
        t = G.contact_torques(f, w.nrm, R, R)[0]
    if ft.rolling:
        with jax.named_scope("rolling_resistance"):
            kr = p.rolling_stiffness[mat] * kn
            vr = G._col(R) * G.cross(inp.omega, w.nrm)
            fr, s_r, er = G.spring_slider(inp.springs.wall_rolling[b], w.nrm, vr, p.dt, kr,
                                          K.dashpot(w.lam, mass, kr), p.rolling_friction[mat] * pn, active)
            t, energy = t + G._col(R) * G.cross(w.nrm, fr), energy + jnp.sum(er)
    return f, e, fd, w, t, s_t, s_r, energy


def walls(model, inp: Inputs) -> Contribution:
    """Every rigid boundary (Eq. 10's F_b) in pure JAX: a particle meets it through the
    contact law with r_e = R (:mod:`jaxdem.boundaries`). Records each boundary's
    reaction, its work rate on the particles sum f . V_b and the dissipative part of it
    (its dissipative forces dissipate on the velocity relative to it, v_i - V_b)."""
    add = lambda a, b: b if a is None else a + b
    F = Fd = W = T = None
    react, wt, wr = [], [], []
    power = pdiss = elastic = energy = 0.0
    for b, kind in enumerate(model.boundary_kinds):
        with jax.named_scope(f"boundary_{model.boundary_names[b]}"):
            f, e, fd, w, t, s_t, s_r, es = _boundary(model, inp, b, kind)
            F, Fd, T = add(F, f), add(Fd, fd), add(T, t)
            if inp.stress:
                W = add(W, -f[:, :, None] * (w.h[:, None] * w.nrm)[:, None, :])
            wt += [] if s_t is None else [s_t]
            wr += [] if s_r is None else [s_r]
            react.append(-jnp.sum(f, axis=0))
            elastic, energy = elastic + jnp.sum(e), energy + es
            power, pdiss = power + jnp.sum(f * w.vel), pdiss + jnp.sum(fd * w.vel)
    springs = Springs(wall_tangential=jnp.stack(wt) if wt else None,
                      wall_rolling=jnp.stack(wr) if wr else None)
    return Contribution(force=F, dissipative=Fd, elastic=elastic, virial=W, torque=T,
                        reactions=jnp.stack(react), boundary_power=power, boundary_dissipation=pdiss,
                        spring_energy=energy if model.features.granular_terms else None, springs=springs)


def _wall_rows(model, inp: Inputs, extra=()):
    """The walls kernels' (wp, mp): per boundary (B, 16) its origin, shift, shape (unit
    normal or half size), velocity, E, damping and viscosity ratios and friction at
    time t; per material (5 + len(extra), nm) E', contact area factor, alpha, damping
    and viscosity ratios and the ``extra`` parameters."""
    p = inp.params
    # the motion of every boundary at once: a few ops per step whatever their number
    vel, shift = wall_motion(p, slice(None), inp.t, model.features.wall_tables)
    plane = jnp.asarray([k == "plane" for k in model.boundary_kinds])[:, None]
    shape = jnp.where(plane, p.wall_shape / jnp.linalg.norm(p.wall_shape, axis=1, keepdims=True),
                      p.wall_shape)
    wp = jnp.concatenate([p.wall_origin, shift, shape, vel, jnp.stack(
        [p.wall_young, p.wall_damping, p.wall_viscosity, p.wall_friction], 1)], 1)
    mp = jnp.stack([getattr(p, k) for k in ("e_prime", "contact_area_factor", "penetration_fraction",
                                            "damping_ratio", "friction_viscosity_ratio") + tuple(extra)])
    return wp, mp


@with_derivatives_of(walls)
def walls_kernel(model, inp: Inputs) -> Contribution:
    """:func:`walls`, every boundary in one pass of the fused kernel
    (:func:`jaxdem.native.walls`)."""
    ft, d = model.features, inp.d
    wp, mp = _wall_rows(model, inp)
    cfg = tuple((kind, bool(ft.wall_damping[b]), bool(ft.wall_friction[b]))
                for b, kind in enumerate(model.boundary_kinds))
    with NV.scopes(**{f"boundary_{name}": True for name in model.boundary_names}):
        F, Fd, react, sc, W = NV.walls(cfg, inp.x0, inp.u, inp.v, d.radius, d.mass, d.material, mp, wp,
                                       virial=inp.stress)
    return Contribution(force=F, dissipative=Fd, elastic=sc[0], reactions=react,
                        boundary_power=sc[1], boundary_dissipation=sc[2], virial=W)


@with_derivatives_of(walls)
def walls_granular_kernel(model, inp: Inputs) -> Contribution:
    """:func:`walls` with the granular terms (the tangential and rolling springs of each
    particle at each boundary, spins, torques), every boundary in one pass of the fused
    kernel (:func:`jaxdem.native.granular_walls`)."""
    ft, d, s = model.features, inp.d, inp.springs
    F = NV.GranularFlag
    wp, mp = _wall_rows(model, inp, GRANULAR_TABLE)
    common = F.HISTORY * ft.history | F.ROTATIONS * ft.rotations | F.ROLLING * ft.rolling
    wf = [int(common | F.DAMPING * bool(ft.wall_damping[b]) | F.FRICTION * bool(ft.wall_friction[b])
              | F.BOX * (kind == "box")) for b, kind in enumerate(model.boundary_kinds)]
    hist = ft.history and any(ft.wall_friction)
    with NV.scopes(**{f"boundary_{name}": True for name in model.boundary_names},
                   tangential_history=hist, rolling_resistance=ft.rolling):
        f, fd, torque, react, sc, s_t, s_r = NV.granular_walls(
            wf, inp.x0, inp.u, inp.v, inp.omega if ft.rotations else None, d.radius, d.mass, d.material,
            mp, wp, s.wall_tangential if ft.history else None, s.wall_rolling if ft.rolling else None,
            inp.params.dt)
    return Contribution(force=f, dissipative=fd, elastic=sc[0], torque=torque, reactions=react,
                        boundary_power=sc[1], boundary_dissipation=sc[2], spring_energy=sc[3],
                        springs=Springs(wall_tangential=s_t, wall_rolling=s_r))
