"""Coefficients and mixing rules: the one home of every pair coefficient.

The force terms (:mod:`jaxdem.terms`), the fused kernels' tables, the stable-step
estimate (:mod:`jaxdem.timestep`) and the impact limits (:mod:`jaxdem.extremes`) all
take their stiffnesses, areas and dashpots from here, so that a rule changed here
changes all of them. Every function works on NumPy arrays (host side, float64) and on
JAX arrays or tracers (the compiled step) alike.

MODEL.md's rules:

* bar cross-section A0_ij = pi (d_i + d_j)^2 / 8 (text after Eq. 4); a bond's area is
  w a (r_e / 2 rbar)^p A0 (docs/calibration.md; w the surface completion of
  :func:`jaxdem.bonds.bond_completion`, 1 in the bulk), a contact's a_c A0;
* E' of a pair of two materials: the series value 2 E1 E2 / (E1 + E2); a boundary and a
  particle likewise with the boundary's E;
* the bar stiffness k = A E' / r_e with r_e the bond's rest length, 2 rbar for a contact
  (touching), R for a particle at a boundary (the mirror image);
* the dashpot of Eq. 10 and Eq. 5's viscosity: c = 2 ratio sqrt(m_eff k);
* the pair value of every other material parameter: :data:`MATERIAL_PARAMS`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import jax
import jax.numpy as jnp


def _xp(*args):
    """jax.numpy where any argument is a JAX array or tracer, else NumPy."""
    return jnp if any(isinstance(a, jax.Array) for a in args) else np


def series_modulus(e1, e2):
    """Modulus of a pair of two materials: the series value 2 E1 E2 / (E1 + E2)."""
    return 2.0 * e1 * e2 / (e1 + e2)


def mean(a, b):
    return 0.5 * (a + b)


def smallest(a, b):
    return _xp(a, b).minimum(a, b)


def largest(a, b):
    return _xp(a, b).maximum(a, b)


#: the pair value of a per-material parameter, by rule name
MIXING_RULES = {"series": series_modulus, "mean": mean, "min": smallest, "max": largest}


@dataclass(frozen=True)
class MaterialParam:
    """One per-material parameter: ``name`` is the :class:`jaxdem.scene.Material`
    attribute it is read from and the :class:`jaxdem.state.Params` field it becomes;
    ``scene`` the key a scene file and a sweep name it by; ``mix`` the rule of its pair
    value (:data:`MIXING_RULES`; None: not mixed)."""

    name: str
    mix: str | None
    scene: str = ""

    @property
    def key(self) -> str:
        return self.scene or self.name


#: every per-material parameter of a run, declared once: the source of
#: :class:`jaxdem.state.Params`, the copy list of :func:`jaxdem.build.build` and the
#: sweepable material keys of :mod:`jaxdem.sweep`
MATERIAL_PARAMS = (
    MaterialParam("density", None),
    MaterialParam("young", None),
    MaterialParam("e_prime", "series", scene="bar_modulus"),
    MaterialParam("area_factor", "min"),
    MaterialParam("area_exponent", "mean"),
    MaterialParam("multibody_shear", None),
    MaterialParam("damage_band", "max"),
    MaterialParam("contact_area_factor", "mean"),
    MaterialParam("tensile_strength", None),
    MaterialParam("damping_ratio", "mean"),
    MaterialParam("friction", "min"),
    MaterialParam("friction_viscosity_ratio", "mean"),
    MaterialParam("penetration_fraction", "mean"),
    MaterialParam("tangential_stiffness", "mean"),
    MaterialParam("rolling_friction", "min"),
    MaterialParam("rolling_stiffness", "mean"),
)
_RULE = {p.name: p.mix for p in MATERIAL_PARAMS}


def mixed(name: str, a, b):
    """The pair value of material parameter ``name`` for the materials' values a, b."""
    return MIXING_RULES[_RULE[name]](a, b)


def pair_table(name: str, values):
    """[M, M] table of the pair values of ``name`` over the M materials' ``values``."""
    return mixed(name, values[:, None], values[None, :])


def critical_strain(tensile_strength, young):
    """eps_c = f_t / E of a bond (MODEL.md, "Fracture"); a pair takes the smaller."""
    return tensile_strength / young


def reference_area(d_i, d_j):
    """Reference bar cross-section A0_ij = pi (d_i + d_j)^2 / 8 (text after Eq. 4)."""
    return math.pi * (d_i + d_j) ** 2 / 8.0


def contact_ae(area_factor, e_pair, R_i, R_j):
    """A E' of an unbonded contact: a_c A0 E'."""
    return area_factor * reference_area(2 * R_i, 2 * R_j) * e_pair


def bond_area_factor(a, p, r_e, R_i, R_j):
    """a (r_e / 2 rbar)^p: the bond-area shape (p = 0 gives a exactly)."""
    return a * (r_e / (R_i + R_j)) ** p


def bond_ae(a, p, r_e, R_i, R_j, e_pair, completion=None):
    """A E' of a bond: w a (r_e / 2 rbar)^p A0 E', with w the mean of the surface
    completion weights of its two ends (:func:`jaxdem.bonds.bond_completion`, an
    (n_b, 2) array; None: w = 1, the bulk)."""
    ae = bond_area_factor(a, p, r_e, R_i, R_j) * reference_area(2 * R_i, 2 * R_j) * e_pair
    return ae if completion is None else ae * completion_weight(completion)


def completion_weight(completion):
    """w = (w_i + w_j) / 2 of a bond from its ends' completion weights (n_b, 2): each
    end's half of the bond carries its own end's weight."""
    return 0.5 * (completion[..., 0] + completion[..., 1])


def stiffness(ae, r_ref):
    """The bar stiffness k = A E' / r_ref of Eq. 4 linearised at r_ref: the rest length
    of a bond, 2 rbar of a contact, R at a boundary."""
    return ae / r_ref


def reduced_mass(m_i, m_j):
    return m_i * m_j / (m_i + m_j)


def dashpot_scale(ratio, m_eff):
    """2 ratio sqrt(m_eff): times sqrt(k) the dashpot of Eq. 10 (ratio lambda_d) or
    Eq. 5's viscosity eta (ratio zeta_t), c = 2 ratio sqrt(m_eff k)."""
    return 2 * ratio * _xp(m_eff).sqrt(m_eff)


def dashpot(ratio, m_eff, k):
    """c = 2 ratio sqrt(m_eff k)."""
    return 2 * ratio * _xp(m_eff, k).sqrt(m_eff * k)


def damper(scale, k):
    """The dashpot (or Eq. 5 viscosity) coefficient c = scale sqrt(k) from
    :func:`dashpot_scale`."""
    return scale * _xp(scale, k).sqrt(k)


def wall_coefficients(e_prime, area_factor, lam_m, zt_m, radius, young, damping, viscosity):
    """(A E', lambda_d, zeta_t) of particles against a boundary: the series modulus of
    E' and the boundary's E, the contact area a_c pi (2 d)^2 / 8 of the mirror pair,
    and the boundary's damping and Eq. 5 viscosity ratios where set (>= 0), else the
    particle material's."""
    xp = _xp(e_prime, radius, young)
    ae = contact_ae(area_factor, series_modulus(e_prime, young), radius, radius)
    return ae, xp.where(damping < 0, lam_m, damping), xp.where(viscosity < 0, zt_m, viscosity)


def contact_frequency(k, m_eff):
    """omega_0 = sqrt(k / m_eff) [rad/s] of a contact spring k on a reduced mass m_eff."""
    return _xp(k, m_eff).sqrt(k / m_eff)


def collision_duration(k, m_eff, ratio):
    """Duration [s] of a binary collision of the clipped linear spring-dashpot (the
    contact of Eq. 10 at small overlap; docs/model.md): with omega_0 = sqrt(k / m_eff)
    and c = 2 ratio sqrt(m_eff k), the overlap x = v0 e^(-ratio omega_0 t)
    sin(omega_d t) / omega_d carries the force k x + c x' proportional to
    sin(omega_d t + 2 arcsin ratio), which reaches zero (the no-attraction clip ends the
    contact) at t_c = (pi - 2 arcsin ratio) / omega_d, omega_d = omega_0 sqrt(1 - ratio^2):
    pi / omega_0 undamped, shorter with damping."""
    xp = _xp(k, m_eff, ratio)
    wd = contact_frequency(k, m_eff) * xp.sqrt(1.0 - ratio**2)
    return (math.pi - 2.0 * xp.arcsin(ratio)) / wd


def restitution(ratio):
    """The coefficient of restitution of one collision of the clipped linear
    spring-dashpot, e = -x'(t_c) / v0 = exp(-ratio (pi - 2 arcsin ratio) / sqrt(1 - ratio^2))
    (the unclipped model's exp(-pi ratio / sqrt(1 - ratio^2)) with the contact ended at
    :func:`collision_duration`); independent of k, m_eff and the impact speed."""
    xp = _xp(ratio)
    return xp.exp(-ratio * (math.pi - 2.0 * xp.arcsin(ratio)) / xp.sqrt(1.0 - ratio**2))
