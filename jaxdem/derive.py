"""What the step reads that follows from (parameters, topology): masses, the pair
coefficient tables, the per-bond constants and the external forces.

:func:`derive` is evaluated once per compiled run (not per step); its result is a
:class:`Derived` pytree with named fields. The coefficients come from
:mod:`jaxdem.coefficients`, their one home.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from . import coefficients as K
from . import multibody as MB
from .contacts import dot3, relative_position


def pytree_dataclass(cls):
    """A dataclass registered as a pytree whose fields are all data (None: absent)."""
    return jax.tree_util.register_dataclass(dataclass(cls))


@pytree_dataclass
class Topology:
    """The scene's arrays that the step reads and never changes: material index, radius
    [m] and volume [m^3] of every particle; with loads the body of each particle and of
    each load; with bonds the bond pairs (n_b, 2), their material pair m_i M + m_j, their
    host-side rest lengths, the initial positions they were found at and their ends'
    surface completion (n_b, 2) (:func:`jaxdem.bonds.bond_completion`); with group
    loads each group's share of its force on every particle [G, N]; with constraints
    each particle's constrained group (their count: none) and the components it holds
    (:func:`jaxdem.build.groups`)."""

    material: Any
    radius: Any
    volume: Any
    body: Any = None
    load_body: Any = None
    pairs: Any = None
    bond_type: Any = None
    r_e: Any = None
    position: Any = None
    completion: Any = None
    group_share: Any = None
    constraint_group: Any = None
    constraint_mask: Any = None


def topology_of(a: dict, features, dtype) -> Topology:
    """The :class:`Topology` of a model's host arrays ``a`` (:attr:`jaxdem.model.Model.a`)
    as JAX arrays, with the fields its ``features`` need (floats in ``dtype``)."""
    t = Topology(material=jnp.asarray(a["material"]), radius=jnp.asarray(a["radius"], dtype),
                 volume=jnp.asarray(a["volume"], dtype))
    if features.loads:
        t = dataclasses.replace(t, body=jnp.asarray(a["body"]), load_body=jnp.asarray(a["load_body"]))
    if features.group_loads:
        t = dataclasses.replace(t, group_share=jnp.asarray(a["group_share"], dtype))
    if features.constraints:
        t = dataclasses.replace(t, constraint_group=jnp.asarray(a["constraint_group"]),
                                constraint_mask=jnp.asarray(a["constraint_mask"]))
    if features.bonds:
        t = dataclasses.replace(t, pairs=jnp.asarray(a["pairs"]), r_e=jnp.asarray(a["r_e"], dtype),
                                position=jnp.asarray(a["position"], dtype),
                                bond_type=jnp.asarray(a["bond_type"]),
                                completion=jnp.asarray(a["completion"], dtype))
    return t


@pytree_dataclass
class PairCoefficients:
    """[M, M] tables of the pair values of the material parameters (the mixing rules
    of :data:`jaxdem.coefficients.MATERIAL_PARAMS`): E' (series), contact area factor,
    co-penetration fraction alpha, damping ratio lambda_d, Eq. 5's viscosity ratio
    zeta_t and friction mu_d; with the granular terms the tangential and rolling
    stiffness ratios and the rolling friction (None where the scene has no such term)."""

    e_prime: Any
    contact_area_factor: Any
    penetration_fraction: Any
    damping_ratio: Any
    friction_viscosity_ratio: Any
    friction: Any
    tangential_stiffness: Any = None
    rolling_stiffness: Any = None
    rolling_friction: Any = None


#: the rows of the contact kernel's coefficient table (jaxdem.native.contacts), in order
CONTACT_TABLE = ("e_prime", "contact_area_factor", "penetration_fraction", "damping_ratio",
                 "friction_viscosity_ratio", "friction")


@pytree_dataclass
class BondData:
    """Per-bond constants: the pairs (n_b, 2) and their ends i, j, the rest length r_e
    (in the working precision, from the step's own x_i - x_j), the mean radius rbar,
    A E' (``ae``), alpha, the dashpot scale 2 lambda_d sqrt(m_eff) (``c``), the critical
    strain eps_c, the damage band; ``kd`` the fused kernel's dashpot coefficient
    c sqrt(ae / r_e) and ``d0`` its x0_i - x0_j (3, n_b) where x0 is the reference
    configuration (:meth:`jaxdem.model.Model.run_constants`), both None off the kernel;
    ``dX`` (n_b, 3) the reference bond vectors X_i - X_j, r_e = |dX| (the strain's
    reference, :func:`jaxdem.contacts.bond_geometry`)."""

    pairs: Any
    i: Any
    j: Any
    r_e: Any
    rbar: Any
    ae: Any
    alpha: Any
    c: Any
    eps_c: Any
    band: Any
    kd: Any = None
    d0: Any = None
    dX: Any = None


@pytree_dataclass
class Derived:
    """Per-particle quantities (mass, 1/m, radius, material index, volume), the pair
    coefficient tables, the load share f_load and the whole external force f_ext
    (loads and gravity, Eq. 10's F_e) [N]; with rotations 1/I; with bonds their
    constants; with the multibody term its constants (:func:`jaxdem.multibody.setup`);
    with constraints each particle's constrained group and held components
    (:class:`Topology`)."""

    mass: Any
    inv_mass: Any
    radius: Any
    material: Any
    volume: Any
    pair: PairCoefficients
    f_load: Any
    f_ext: Any
    inv_inertia: Any = None
    bond: BondData | None = None
    multibody: MB.Constants | None = None
    constraint_group: Any = None
    constraint_mask: Any = None


def pair_coefficients(params, features) -> PairCoefficients:
    """The [M, M] tables of :class:`PairCoefficients` for the terms of ``features``."""
    table = lambda name: K.pair_table(name, getattr(params, name))
    opt = lambda on, name: table(name) if on else None
    return PairCoefficients(**{name: table(name) for name in CONTACT_TABLE},
                            tangential_stiffness=opt(features.history, "tangential_stiffness"),
                            rolling_stiffness=opt(features.rolling, "rolling_stiffness"),
                            rolling_friction=opt(features.rolling, "rolling_friction"))


def external_force(params, topo: Topology, features, mass, n, dtype):
    """(f_load, f_ext): each load spread over its body in proportion to mass, each
    group's force shared equally among its particles, and f_ext = f_load + m g."""
    f_load = jnp.zeros((n, 3), dtype)
    if features.loads:
        member = topo.body[None, :] == topo.load_body[:, None]  # [L, N]
        share = jnp.where(member, mass[None, :], 0.0)
        share = share / jnp.sum(share, axis=1, keepdims=True)
        f_load = jnp.einsum("ln,lk->nk", share, params.load_force)
    if features.group_loads:
        f_load = f_load + jnp.einsum("gn,gk->nk", topo.group_share, params.group_force)
    f_ext = f_load + mass[:, None] * params.gravity if features.gravity else f_load
    return f_load, f_ext


def bond_data(params, topo: Topology, pair: PairCoefficients, R, mass, dx0, native: bool) -> BondData:
    """The per-bond constants (Eqs. 3-4, 10 and the fracture criterion) from one row
    gather per bond end and one row of a material-pair table (XLA's CPU gathers cost
    ~3 ns an element: 22 scalar gathers made this 72 ns a bond). ``dx0``: the bond
    vectors x0_i - x0_j of the initial configuration."""
    p = topo.pairs
    i, j = p[:, 0], p[:, 1]
    rows = jnp.stack([R, mass], axis=1)
    ri, rj = rows[i], rows[j]
    Ri, Rj, m_i, m_j = ri[:, 0], rj[:, 0], ri[:, 1], rj[:, 1]
    M = len(params.density)
    eps_c = K.critical_strain(params.tensile_strength, params.young)
    table = jnp.stack([K.pair_table("area_factor", params.area_factor),
                       K.pair_table("area_exponent", params.area_exponent),
                       K.smallest(eps_c[:, None], eps_c[None, :]),
                       pair.e_prime, pair.penetration_fraction, pair.damping_ratio,
                       K.pair_table("damage_band", params.damage_band)]).reshape(7, M * M)
    tb = [col[topo.bond_type] for col in table]   # 1-D gathers: 2x faster than one of rows
    r_e = jnp.sqrt(dot3(dx0, dx0))
    ae = K.bond_ae(tb[0], tb[1], topo.r_e, Ri, Rj, tb[3], topo.completion)
    c = K.dashpot_scale(tb[5], K.reduced_mass(m_i, m_j))
    return BondData(pairs=p, i=i, j=j, r_e=r_e, rbar=0.5 * (Ri + Rj), ae=ae, alpha=tb[4], c=c,
                    eps_c=tb[2], band=tb[6], kd=K.damper(c, K.stiffness(ae, r_e)) if native else None,
                    dX=dx0)


def derive(params, topo: Topology, features, n: int, n_materials: int, dtype, native: bool) -> Derived:
    """:class:`Derived` of ``params`` and the topology ``topo``."""
    mat, R, vol = topo.material, topo.radius, topo.volume
    mass = params.density[mat] * vol
    pair = pair_coefficients(params, features)
    f_load, f_ext = external_force(params, topo, features, mass, n, dtype)
    d = Derived(mass=mass, inv_mass=1.0 / mass, radius=R, material=mat, volume=vol, pair=pair,
                f_load=f_load, f_ext=f_ext, constraint_group=topo.constraint_group,
                constraint_mask=topo.constraint_mask)
    if features.rotations:   # a solid sphere of the particle's mass: I = 2/5 m R^2
        d = dataclasses.replace(d, inv_inertia=1.0 / (0.4 * mass * R * R))
    if features.bonds:
        # r_e in the working precision, from the same arithmetic as the step's x_i - x_j:
        # a bond of the initial configuration carries exactly no force
        x0, p = topo.position, topo.pairs
        dX = relative_position(x0, jnp.zeros_like(x0), p[:, 0], p[:, 1])
        b = bond_data(params, topo, pair, R, mass, dX, native)
        d = dataclasses.replace(d, bond=b)
        if features.multibody:
            sphere = 4.0 / 3.0 * jnp.pi * R ** 3   # the sphere's volume, whatever the mass model
            shear = params.multibody_shear[mat] * params.e_prime[mat]
            d = dataclasses.replace(d, multibody=MB.setup(dX, b.i, b.j, n, sphere, shear, R, mat,
                                                           n_materials, topo.completion))
    return d
