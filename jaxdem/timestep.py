"""Stable time step of the explicit leapfrog (Eq. 11).

The paper bounds the step by dt = alpha * sqrt(m / K) over the stiffest particle.
jaxdem bounds the largest eigenvalue of M^-1 K of the linearised scene with the
Gershgorin theorem applied to the symmetrised M^-1/2 K M^-1/2, row i:

    lambda_i = sum_bonds k_ij (1/m_i + 1/sqrt(m_i m_j))              (bonds)
             + z_i k_c,i * 2 / m_i                                    (contacts)
             + sum_walls k_w,i / m_i     (the three stiffest walls)   (boundaries)
             + sum_p 2 c_p |h_pi| sum_l |h_pl| / sqrt(m_i m_l)          (multibody)

with k = A E' / r_e. Unbonded contacts are not known in advance: each particle is
assumed to carry z_i = max(0, z - b_i) of them (z = run.contact_coordination, b_i its
bonds at touching distance, which broken bonds turn into contacts), each of the
stiffest kind it can form. The undamped limit 2 / sqrt(max lambda_i) is reduced by
the dashpot, dt_c = (2 / omega)(sqrt(1 + zeta^2) - zeta) with zeta the largest damping
ratio, and bounded by the viscous terms (Eq. 5's eta and global damping) that need
dt < 2 / max_i(sum eta / m_i). The barrier stiffens a pair only at large
co-penetration and is not part of the estimate. The multibody term of
:mod:`jaxdem.multibody` enters by block Gershgorin on its linearisation (see
:func:`multibody_lambda`).
"""
from __future__ import annotations

import numpy as np

from . import coefficients as K


#: steps per contact that hold the restitution of one collision within 1 % of the
#: model's (:func:`jaxdem.coefficients.restitution`) for every onset phase, float32 and
#: float64: ELASTIC_STEPS + DAMPED_STEPS * zeta (measured by calibration/contact_steps.py,
#: docs/speed-accuracy.md "Steps per contact"): undamped, the error comes from the onset
#: and end falling between steps (0.9 % at 6 steps, 0.2 % at 10); with a dashpot the
#: force jumps by c v0 at the onset, an O(zeta / N) error of either sign (about 3.2 zeta / N)
ELASTIC_STEPS = 8
DAMPED_STEPS = 400


def contact_steps_needed(ratio):
    """Steps per contact the default (``run.contact_steps = "auto"``) resolves a contact
    of damping ratio ``ratio`` with: ELASTIC_STEPS + DAMPED_STEPS * ratio."""
    return ELASTIC_STEPS + DAMPED_STEPS * np.asarray(ratio, np.float64)


def bond_stiffness(radius, material, pairs, r_e, mat_table, completion=None):
    """k = A E' / r_e of every bond, the stiffness of the bond term
    (:func:`jaxdem.coefficients.bond_ae`, with the bonds' surface ``completion``)."""
    R, mat = radius, material
    i, j = pairs[:, 0], pairs[:, 1]
    mix = lambda name: K.mixed(name, mat_table[name][mat[i]], mat_table[name][mat[j]])
    ae = K.bond_ae(mix("area_factor"), mix("area_exponent"), r_e, R[i], R[j], mix("e_prime"), completion)
    return K.stiffness(ae, r_e)


def contact_stiffness(radius, material, mat_table):
    """[N, M]: k = a_c A0 E' / 2R of a contact of each particle with a partner of its own
    radius and of material b, with the pair's mixed a_c and E' (the contact term's
    :func:`jaxdem.coefficients.contact_ae`); the estimate takes the stiffest."""
    R, mat = radius, material
    tab = lambda name: K.pair_table(name, mat_table[name])[mat]    # [N, M]
    ae = K.contact_ae(tab("contact_area_factor"), tab("e_prime"), R[:, None], R[:, None])
    return K.stiffness(ae, 2 * R[:, None])


def wall_stiffness(radius, material, mat_table, young):
    """k = a_c A0 E' / R of every particle at a boundary of modulus ``young`` (the mirror
    pair of :func:`jaxdem.coefficients.wall_coefficients`)."""
    mat = material
    ae = K.contact_ae(mat_table["contact_area_factor"][mat], K.series_modulus(mat_table["e_prime"][mat], young),
                      radius, radius)
    return K.stiffness(ae, radius)


def multibody_lambda(mass, pairs, dX, vg):
    """Gershgorin rows of the multibody term. Linearised at rest, W_p = c_p |dev sym
    sum_l u_l (x) h_pl|^2 with h_pq = -K_p^-1 (X_p - X_q) for each bond (p, q) and
    h_pp = -sum_q h_pq; its Hessian blocks have norm <= 2 c_p |h_pk| |h_pl| (|dev sym| <= 1),
    so row k of M^-1/2 H M^-1/2 is at most sum_p 2 c_p |h_pk| sum_l |h_pl| / sqrt(m_k m_l).
    ``vg`` = c_p = V_p G_p [J]."""
    m = np.asarray(mass, np.float64)
    n = len(m)
    i, j = pairs[:, 0], pairs[:, 1]
    dX = np.asarray(dX, np.float64)
    K = np.zeros((n, 3, 3))
    o = dX[:, :, None] * dX[:, None, :]
    np.add.at(K, i, o)
    np.add.at(K, j, o)
    ok = np.linalg.det(K) > 1e-6 * (np.trace(K, axis1=1, axis2=2) / 3) ** 3
    Kinv = np.where(ok[:, None, None], np.linalg.pinv(K), 0.0)
    g_i = np.einsum("bkl,bl->bk", Kinv[i], dX)        # h_ij = -g_i, seen from i
    g_j = np.einsum("bkl,bl->bk", Kinv[j], -dX)       # h_ji = -g_j, seen from j
    h_self = np.zeros((n, 3))
    np.add.at(h_self, i, g_i)
    np.add.at(h_self, j, g_j)
    a_self = np.linalg.norm(h_self, axis=1)
    ni, nj = np.linalg.norm(g_i, axis=1), np.linalg.norm(g_j, axis=1)
    rs = 1.0 / np.sqrt(m)
    S = a_self * rs                                   # sum_l |h_pl| / sqrt(m_l)
    np.add.at(S, i, ni * rs[j])
    np.add.at(S, j, nj * rs[i])
    c = np.where(ok, np.asarray(vg, np.float64), 0.0)
    lam = 2 * c * a_self * S * rs                     # p = k
    np.add.at(lam, j, 2 * c[i] * ni * S[i] * rs[j])   # p = i, k = j
    np.add.at(lam, i, 2 * c[j] * nj * S[j] * rs[i])
    return lam


def stable_dt(mass, radius, material, pairs, r_e, mat_table, walls, *,
              contact_coordination: int, global_damping: float, contacts: bool,
              extra_lambda=None, contact_factor=(1.0, 1.0), completion=None) -> dict:
    """Critical time step [s] of a scene and what limits it.

    ``mat_table`` holds per-material arrays (e_prime, area_factor,
    contact_area_factor, damping_ratio, friction, friction_viscosity_ratio); ``walls`` is a
    list of dicts with young, damping_ratio, viscosity_ratio, friction (None: the
    material's value); ``extra_lambda`` adds rows of further terms
    (:func:`multibody_lambda`); ``contact_factor`` (elastic, viscous) scales the
    contact and wall rows for the granular terms (jaxdem.build.contact_factor);
    ``completion`` the bonds' surface completion (:func:`jaxdem.bonds.bond_completion`).
    """
    m = np.asarray(mass, np.float64)
    R = np.asarray(radius, np.float64)
    mat = np.asarray(material)
    n = len(m)
    lam = np.zeros(n) if extra_lambda is None else np.asarray(extra_lambda, np.float64).copy()
    zeta = float(np.max(mat_table["damping_ratio"]))
    visc = np.zeros(n)
    nb = _add_bond_rows(lam, m, R, mat, pairs, r_e, mat_table, completion)
    zt_m = mat_table["friction_viscosity_ratio"][mat]
    if contacts and n > 1:
        _add_contact_rows(lam, visc, m, R, mat, mat_table, np.maximum(contact_coordination - nb, 0),
                          zt_m, contact_factor)
    zeta = _add_wall_rows(lam, visc, m, R, mat, mat_table, walls, zt_m, contact_factor, zeta)
    return _limits(lam, visc, zeta, global_damping)


def _add_bond_rows(lam, m, R, mat, pairs, r_e, mat_table, completion):
    """Add each bond's rows k (1/m_i + 1/sqrt(m_i m_j)) to ``lam`` (in place); return
    the number of bonds between touching spheres of every particle (those take the
    place of contacts)."""
    n = len(m)
    if not len(pairs):
        return np.zeros(n, int)
    i, j = pairs[:, 0], pairs[:, 1]
    k = bond_stiffness(R, mat, pairs, r_e, mat_table, completion)
    g = 1.0 / np.sqrt(m[i] * m[j])
    np.add.at(lam, i, k * (1 / m[i] + g))
    np.add.at(lam, j, k * (1 / m[j] + g))
    touching = r_e <= (R[i] + R[j]) * (1 + 1e-6)
    return np.bincount(np.concatenate([i[touching], j[touching]]), minlength=n)


def _add_contact_rows(lam, visc, m, R, mat, mat_table, z, zt_m, contact_factor):
    """Add the rows of ``z`` contacts per particle, each of the stiffest pair's
    stiffness, to ``lam``, and their friction dashpots to ``visc`` (in place)."""
    kc = np.max(contact_stiffness(R, mat, mat_table), axis=1)
    lam += z * kc * 2 / m * contact_factor[0]
    fric = mat_table["friction"][mat] > 0
    eta = K.dashpot(zt_m, 0.5 * m, kc)
    visc += np.where(fric, z * eta * 2 / m * contact_factor[1], 0.0)


def _add_wall_rows(lam, visc, m, R, mat, mat_table, walls, zt_m, contact_factor, zeta) -> float:
    """Add the rows of the three stiffest walls (a sphere touches at most three mutually
    orthogonal walls at once) to ``lam`` and their friction dashpots to ``visc`` (in
    place); return the largest damping ratio, ``zeta`` or a wall's."""
    wall_lam, wall_visc = [], []
    for w in walls:
        kw = wall_stiffness(R, mat, mat_table, w["young"])
        wall_lam.append(kw / m * contact_factor[0])
        if w["damping_ratio"] is not None:
            zeta = max(zeta, w["damping_ratio"])
        zt = zt_m if w["viscosity_ratio"] is None else w["viscosity_ratio"]
        wall_visc.append(K.dashpot(zt, m, kw) / m * contact_factor[1] if w["friction"] > 0 else np.zeros(len(m)))
    if walls:
        lam += np.sort(np.stack(wall_lam), axis=0)[-3:].sum(axis=0)
        visc += np.sort(np.stack(wall_visc), axis=0)[-3:].sum(axis=0)
    return zeta


def _limits(lam, visc, zeta: float, global_damping: float) -> dict:
    """The step limits of the largest eigenvalue bound ``lam`` (elastic, with damping
    ratio ``zeta``), of the friction dashpots ``visc`` and of the global damping; the
    smallest of them, what sets it and the particle of the largest bound."""
    out = {"elastic": np.inf, "viscous": np.inf, "global_damping": np.inf}
    if np.max(lam) > 0:
        out["elastic"] = 2.0 / np.sqrt(np.max(lam)) * (np.sqrt(1 + zeta**2) - zeta)
    if np.max(visc) > 0:
        out["viscous"] = 2.0 / np.max(visc)
    if global_damping > 0:
        out["global_damping"] = 2.0 / global_damping
    limit = min(out.values())
    out["limit"] = limit
    out["limited_by"] = min((v, k) for k, v in out.items() if k != "limit")[1]
    out["particle"] = int(np.argmax(lam)) if np.max(lam) > 0 else 0
    return out


def _extremes(R, m):
    """The distinct (R, m) of a set of particles, or, where there are many, the
    particles of the smallest and largest R and m: the collision duration of a pair is
    shortest at one of them (k / m_eff = a_c pi (R_i + R_j) E' / 2 (1/m_i + 1/m_j) is
    convex in each particle's R and m)."""
    rows = np.unique(np.stack([R, m], axis=1), axis=0)
    if len(rows) > 8:
        rows = rows[np.unique([np.argmin(rows[:, 0]), np.argmax(rows[:, 0]),
                               np.argmin(rows[:, 1]), np.argmax(rows[:, 1])])]
    return rows


def contact_kinds(scene, a: dict, mass, mat_table) -> list[dict]:
    """The unbonded contact kinds a scene can form, each with its shortest binary
    collision (:func:`jaxdem.coefficients.collision_duration` of the clipped linear
    spring-dashpot with the touching stiffness k and the reduced mass of the terms):

    * grain-grain of each material pair of particles that can meet: of two bodies, or of
      one body that is not bonded throughout (inside a body whose every particle holds a
      bond, contacts arise only where bonds broke: the bonded regime of the stability
      rule). k = a_c A0 E' / (R_i + R_j) with the pair's mixed a_c, E' and damping ratio.
    * grain-wall of each boundary and material: k = a_c A0 E' / R with E' in series with
      the boundary's E, m_eff = m, the boundary's damping ratio or the material's
      (:func:`jaxdem.coefficients.wall_coefficients`).

    A scene of one fully bonded body and no boundaries has none (bonded-only: the
    stability rule alone sets its dt). Returns dicts of kind (a name), duration [s] and
    damping_ratio."""
    R, mat, body = np.asarray(a["radius"], float), np.asarray(a["material"]), np.asarray(a["body"])
    m = np.asarray(mass, float)
    names = [mm.name for mm in scene.materials]
    n = len(R)
    bonded = np.zeros(n, bool)
    if len(a["pairs"]):
        bonded[a["pairs"].ravel()] = True
    # materials whose particles may touch a particle of material b: (a, b) pairs
    pairs = set()
    for b in range(len(scene.bodies)):
        sel = body == b
        if not np.any(sel):
            continue
        mb = int(mat[sel][0])
        if not np.all(bonded[sel]) and np.count_nonzero(sel) > 1:
            pairs.add((mb, mb))
        for c in range(b + 1, len(scene.bodies)):
            if np.any(body == c):
                mc = int(mat[body == c][0])
                pairs.add((min(mb, mc), max(mb, mc)))
    sets = {k: _extremes(R[mat == k], m[mat == k]) for k in set(mat.tolist())}
    tab = lambda name: K.pair_table(name, mat_table[name])
    out = []
    for i, j in sorted(pairs):
        Ri, mi = sets[i][:, 0][:, None], sets[i][:, 1][:, None]
        Rj, mj = sets[j][:, 0][None, :], sets[j][:, 1][None, :]
        k = K.stiffness(K.contact_ae(tab("contact_area_factor")[i, j], tab("e_prime")[i, j], Ri, Rj), Ri + Rj)
        zeta = float(tab("damping_ratio")[i, j])
        tc = K.collision_duration(k, K.reduced_mass(mi, mj), zeta)
        out.append(dict(kind=f"grain-grain {names[i]}/{names[j]}", duration=float(np.min(tc)),
                        damping_ratio=zeta))
    for b in scene.boundaries:
        for i in sorted(sets):
            Ri, mi = sets[i][:, 0], sets[i][:, 1]
            ae, lam, _ = K.wall_coefficients(mat_table["e_prime"][i], mat_table["contact_area_factor"][i],
                                             mat_table["damping_ratio"][i], 0.0, Ri, b.young,
                                             -1.0 if b.damping_ratio is None else b.damping_ratio, -1.0)
            zeta = float(lam)
            tc = K.collision_duration(K.stiffness(ae, Ri), mi, zeta)
            out.append(dict(kind=f"grain-wall {names[i]}/{b.name}", duration=float(np.min(tc)),
                            damping_ratio=zeta))
    return out
