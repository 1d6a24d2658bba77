"""Limits at the extremes (docs/performance.md, "Stability at the extremes").

* :func:`impact_limit`: the time step an impact needs. The elastic estimate of
  :mod:`jaxdem.timestep` leaves the no-penetration barrier out; a fast head-on impact
  drives a pair deep into it, where it is far stiffer. With the largest relative
  speed of the scene at t = 0 (2 max |v_i| between particles, max |v_i| + |V_b| at a
  boundary), the kinetic energy of a pair, KE = m_eff v^2 / 2, is absorbed by the
  barrier (the bar's share is ignored: conservative) at the gap s* with
  Phi_b(s*) = KE; the step must resolve the stiffness there,
  dt <= 2 / sqrt(Phi_b''(s*) / m_eff), and no pair may close more than half the
  barrier's reach in one step, v dt <= (r_ref - delta) / 2. Past s_m = s_b / 100 the
  barrier is linear (a constant force F_m), so it absorbs at most
  Phi_b(s_m) + F_m (s_m + r_0) before the centres meet: an impact with more energy
  than that would pass through whatever the step, and is refused.
* :func:`load_limit` / :func:`check_loads`: the same barrier against a constant
  force. A particle's share f of the external force (its load share plus m g) pushes
  it into whatever it leans on; moving from where the barrier starts (s = s_b) to
  where the centres meet (s = -r_0) the force does the work f (s_b + r_0), which the
  barrier must absorb before the centres meet: f (s_b + r_0) <= Phi_b(s_m) + F_m (s_m
  + r_0), the impact capacity above. (Statically the barrier holds at most its
  linear-tail force F_m; the work condition is the dynamic one, a load applied at
  once, and lies within 15 % of F_m.) The wall is the mirror pair again, with the
  same ratio. A share above that limit passes through whatever the step and is
  refused. It is a necessary condition only: a particle resting on several contacts
  could hold more, but a loaded body passes its load to its support through chains in
  which particles carry their neighbours' shares too; the running health checks of
  :mod:`jaxdem.health` catch what this misses.
* :func:`check_scales`: particles so small or light that their mass, volume,
  stiffness or k/m is not a normal number of the working precision with room to
  spare (near-zero radii and masses) are refused with a :class:`SceneError`.
"""
from __future__ import annotations

import math

import numpy as np

from . import coefficients as K
from .errors import SceneError
from .potential import BARRIER_LINEAR_FRACTION


def barrier_absorption(v_rel, m_eff, R, alpha, ae):
    """(gap s*, stiffness there, capacity) of a head-on pair of equal radius R closing
    at v_rel with the contact's A E' = ``ae`` (see the module docstring)."""
    rbar = R
    delta = alpha * rbar
    s_b = delta
    k_b = 0.5 * s_b * K.stiffness(ae, 2.0 * rbar)
    s_m = BARRIER_LINEAR_FRACTION * s_b
    phi_m = k_b * (s_b - s_m) ** 2 / s_m
    f_m = k_b * (s_b * s_b - s_m * s_m) / (s_m * s_m)
    r0 = 2.0 * rbar - 2.0 * delta
    capacity = phi_m + f_m * (s_m + r0)
    ke = 0.5 * m_eff * v_rel * v_rel
    if ke <= 0:
        return s_b, 0.0, capacity
    if ke < phi_m:
        b = 2.0 * k_b * s_b + ke
        s = (b - math.sqrt(max(b * b - 4.0 * k_b * k_b * s_b * s_b, 0.0))) / (2.0 * k_b)
        s = max(s, s_m)
    else:
        s = s_m
    stiff = 2.0 * k_b * s_b * s_b / s ** 3
    return s, stiff, capacity


def load_limit(R, alpha, ae) -> float:
    """The largest constant force [N] the barrier of a pair of radius R (alpha, A E' =
    ``ae``) can hold before the centres meet: capacity / (s_b + r_0) (module docstring)."""
    _, _, capacity = barrier_absorption(0.0, 1.0, R, alpha, ae)
    s_b = alpha * R
    r0 = 2.0 * R - 2.0 * s_b
    return capacity / (s_b + r0)


def check_loads(scene, mass, radius, material, body, load_body, load_force, gravity,
                mat_table, walls, alpha, group_share=None, group_force=None) -> dict:
    """Refuse (:class:`SceneError` on ``loads[k].force`` or ``groups[k].force``) a load
    whose share on a particle, with the particle's weight, exceeds :func:`load_limit`
    against a particle of its own material and against every boundary. ``group_share``
    [G, N], ``group_force`` [G, 3]: the groups' loads, shared equally. Returns
    {"ratio": the largest share / limit, "load": its load's index or None}."""
    m = np.asarray(mass, np.float64)
    R = np.asarray(radius, np.float64)
    mat = np.asarray(material)
    body = np.asarray(body)
    f = np.zeros((len(m), 3))
    lf = np.asarray(load_force, np.float64).reshape(-1, 3)
    for k, b in enumerate(np.asarray(load_body, int)):
        member = body == b
        f[member] += lf[k][None, :] * (m[member] / m[member].sum())[:, None]
    gs = None if group_share is None else np.asarray(group_share, np.float64).reshape(-1, len(m))
    if gs is not None and len(gs):
        f += gs.T @ np.asarray(group_force, np.float64).reshape(-1, 3)
    f += m[:, None] * np.asarray(gravity, np.float64)[None, :]
    share = np.linalg.norm(f, axis=1)
    out = {"ratio": 0.0, "load": None}
    if not len(m) or not share.any():
        return out
    ep = np.asarray(mat_table["e_prime"], np.float64)
    ac = np.asarray(mat_table["contact_area_factor"], np.float64)
    limit = np.full(len(m), math.inf)
    for a in np.unique(mat):
        sa = mat == a
        r = float(R[sa].min())
        al = float(alpha[a])
        lims = [load_limit(r, al, K.contact_ae(ac[a], ep[a], r, r))] if len(m) > 1 else []
        lims += [load_limit(r, al, K.contact_ae(ac[a], K.series_modulus(ep[a], w["young"]), r, r))
                 for w in walls]
        if lims:
            limit[sa] = min(lims)
    ratio = share / limit
    i = int(np.argmax(ratio))
    out["ratio"] = float(ratio[i])
    loads_on = [k for k, b in enumerate(np.asarray(load_body, int)) if b == body[i]]
    out["load"] = loads_on[0] if loads_on else None
    if out["ratio"] > 1.0 and not scene.run.force_dt:
        b = int(body[i])
        where = (f"loads[{out['load']}].force", list(scene.loads[out["load"]].force)) \
            if out["load"] is not None else ("run.gravity", list(scene.run.gravity))
        gf = np.zeros((0, 3)) if gs is None else np.asarray(group_force, np.float64).reshape(-1, 3)
        on = [k for k in range(len(gf)) if gs[k, i] > 0 and np.any(gf[k] != 0)]
        if on:   # a group's load on this particle (concentrated: the likelier cause)
            where = (f"groups[{on[0]}].force", list(scene.groups[on[0]].force))
        raise SceneError(where[0], where[1],
                         f"a force the no-penetration barrier can hold: particle {i} (of body "
                         f"{scene.bodies[b].name!r}, radius {R[i]:.4g} m, mass {m[i]:.4g} kg) carries "
                         f"{share[i]:.4g} N of it, {out['ratio']:.3g} x the {limit[i]:.4g} N its barrier "
                         "holds before the centres meet (set run.force_dt = true to run anyway)")
    return out


def impact_limit(mass, radius, material, velocity, mat_table, walls, alpha) -> dict:
    """Time-step limit of the fastest impact the initial state allows, and the
    largest impact energy ratio KE / capacity (>= 1: the barrier cannot hold)."""
    m = np.asarray(mass, np.float64)
    R = np.asarray(radius, np.float64)
    mat = np.asarray(material)
    speed = np.linalg.norm(np.asarray(velocity, np.float64), axis=1)
    out = {"dt": math.inf, "energy_ratio": 0.0, "speed": 0.0}
    ep = np.asarray(mat_table["e_prime"], np.float64)
    ac = np.asarray(mat_table["contact_area_factor"], np.float64)
    vmax = float(speed.max()) if len(speed) else 0.0
    cases = []   # (v_rel, m_eff, R, alpha, ae)
    if len(m) > 1 and vmax > 0:
        for a in np.unique(mat):
            for b in np.unique(mat):
                sa, sb = mat == a, mat == b
                r = float(min(R[sa].min(), R[sb].min()))
                me = float(min(m[sa].min(), m[sb].min())) / 2.0
                ae = K.contact_ae(K.mixed("contact_area_factor", ac[a], ac[b]),
                                  K.mixed("e_prime", ep[a], ep[b]), r, r)
                al = K.mixed("penetration_fraction", alpha[a], alpha[b])
                cases.append((2.0 * vmax, me, r, al, ae))
    for w in walls:
        vw = float(np.linalg.norm(w["velocity"]))
        if vmax + vw <= 0:
            continue
        for a in np.unique(mat):
            sa = mat == a
            r = float(R[sa].min())
            # the wall is the mirror image: a pair of radius R and mass 2m closing at 2v
            ae = K.contact_ae(ac[a], K.series_modulus(ep[a], w["young"]), r, r)
            cases.append((2.0 * (vmax + vw), float(m[sa].min()), r, float(alpha[a]), ae))
    for v, me, r, al, ae in cases:
        s, k, cap = barrier_absorption(v, me, r, al, ae)
        ke = 0.5 * me * v * v
        out["energy_ratio"] = max(out["energy_ratio"], ke / cap)
        reach = 2.0 * r - al * r
        dt = 0.5 * reach / v
        if k > 0:
            dt = min(dt, 2.0 / math.sqrt(k / me))
        if dt < out["dt"]:
            out["dt"], out["speed"] = dt, v
    return out


def check_scales(scene, radius, mass, body, mat_table, dtype_name: str) -> None:
    """Refuse particles whose scales are not normal numbers of the working precision
    (with a margin of 2^20 on both sides): R^3, m, 1/m, k = A E' / 2R and k / m."""
    fi = np.finfo(np.float32 if dtype_name == "float32" else np.float64)
    lo, hi = float(fi.tiny) * 2.0 ** 20, float(fi.max) * 2.0 ** -20
    R = np.asarray(radius, np.float64)
    m = np.asarray(mass, np.float64)
    e_max = float(np.max(mat_table["e_prime"]))
    k = K.stiffness(K.contact_ae(1.0, e_max, R, R), 2 * R)
    checks = {"R^3": R ** 3, "m": m, "1/m": 1.0 / m, "k": k, "k/m": k / m}
    for name, q in checks.items():
        bad = np.flatnonzero(~((q > lo) & (q < hi)))
        if len(bad):
            i = int(bad[0])
            b = int(body[i])
            first = int(np.flatnonzero(np.asarray(body) == b)[0])
            field = f"bodies[{b}].radius" if scene.bodies[b].lattice != "explicit" or \
                scene.bodies[b].radii is None else f"bodies[{b}].radii[{i - first}]"
            raise SceneError(field, float(R[i]),
                             f"a particle large and heavy enough for {dtype_name}: its {name} = "
                             f"{float(q[i]):.3g} (radius {R[i]:.3g} m, mass {m[i]:.3g} kg) is outside "
                             f"[{lo:.3g}, {hi:.3g}]; use SI units of a sensible scale or float64")


def recentre(scene, origin=None):
    """The remedy for coordinates far from the origin in float32: the same scene
    translated by -origin (default: the centre of its particles' bounding box,
    computed in float64), and the origin to add back to output positions.

    float32 holds a coordinate x to within half its ulp, |x| 2^-24 (6 um at 100 m,
    0.6 mm at 10 km, 6 mm at 100 km): jaxdem keeps positions as x0 + u, so the
    differences that strain bonds and contacts are exact once x0 is rounded, but the
    rounding of x0 itself moves every particle by up to that much at t = 0, which
    distorts a scene whose gaps or overlaps are not much larger."""
    import dataclasses
    from .scene import Box, Plane
    mats = scene.material_map()
    if origin is None:
        pts = np.concatenate([b.particles(mats[b.material])["position"] for b in scene.bodies])
        origin = 0.5 * (pts.min(0) + pts.max(0))
    o = np.asarray(origin, np.float64)
    bodies = []
    for b in scene.bodies:
        if b.lattice == "explicit":
            bodies.append(dataclasses.replace(b, positions=np.asarray(b.positions, np.float64) - o))
        else:
            bodies.append(dataclasses.replace(b, lo=list(np.asarray(b.lo, float) - o),
                                              hi=list(np.asarray(b.hi, float) - o)))
    walls = []
    for w in scene.boundaries:
        if isinstance(w, Plane):
            walls.append(dataclasses.replace(w, point=list(np.asarray(w.point, float) - o)))
        elif isinstance(w, Box):
            walls.append(dataclasses.replace(w, center=list(np.asarray(w.center, float) - o)))
        else:
            walls.append(w)
    return dataclasses.replace(scene, bodies=bodies, boundaries=walls), o
