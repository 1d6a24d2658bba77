"""Virtual tests on a finite specimen, through the model's own forces (jaxdem.model).

A block of the arrangement is stretched along z: the particles of the bottom layer
have u_z = 0, those of the top layer u_z = strain * L (a random packing: the particles
within d/2 of an end, u_z = strain * (z - z_min)), every other component is free
(frictionless grips, free lateral faces). The small-strain equilibrium K u = 0 of the
free components is solved by conjugate gradients on the Jacobian of
``model.forces`` (jax.jvp; K is never formed), so the result is differentiable in
the parameters (jax's cg differentiates implicitly). The rigid modes the grips leave
free (translation in x, y, rotation about z) are fixed by a penalty on their
projections, which changes nothing else.

Measured in the middle slab of the specimen (|z - z_mid| <= slab * L / 2, all its
cross-section): sigma_zz, the volume mean of the virial stress of Eq. 9
(jaxdem.stress: W_i / V_i), and the strain eps, the symmetric part of the least-squares
affine fit of the displacements; E = sigma_zz / eps_zz, nu = -(eps_xx + eps_yy) / (2 eps_zz).

:func:`tension_to_failure` repeats the solve with bonds removed one event at a time
(sequentially linear, exact for linear-brittle bonds at small strain): at each event
the load is scaled until the most strained intact bond reaches eps_c = f_t / E
(jaxdem.bonds), that bond (and any tied with it) breaks, and the solve is repeated;
the tensile strength is the largest stress of the sequence.
"""
from __future__ import annotations

import numpy as np

import jax
import jax.numpy as jnp
from jax.scipy.sparse.linalg import cg

from .. import Body, Material, Run, Scene, build
from ..errors import SceneError
from ..lattice import CELL_VOLUME, lattice_points
from .arrangements import make_cell

STRAIN = 1e-6  # applied strain of the elastic solve (the force law's nonlinearity is O(strain))
MIN_CORE = 4   # particles the measured core must hold (the affine fit of its strain)


def specimen_positions(kind: str, n: int, n_z: int | None = None, *, seed: int = 0, cell=None):
    """The particle centres (d = 1) of the specimen :func:`specimen_model` builds,
    without building it (``cell``: the random packing it is cut from, if made)."""
    n_z = n if n_z is None else n_z
    if kind in ("cubic", "fcc"):
        a = 1.0 if kind == "cubic" else np.sqrt(2.0)
        return lattice_points(kind, (0.0, 0.0, 0.0), (a * n, a * n, a * n_z), 1.0)
    cell = cell if cell is not None else make_cell("random", n_random=n ** 3, seed=seed)
    reps = max(1, int(round(n_z / n)))
    return np.concatenate([cell.position + np.array([0.0, 0.0, k * cell.L]) for k in range(reps)])


def core(position, slab: float = 0.5, margin: float = 0.0):
    """The measured particles: the middle slab of the length (|z - z_mid| <= slab L / 2),
    at least ``margin`` from the lateral faces."""
    position = np.asarray(position)
    z = position[:, 2]
    lo, hi = z.min(), z.max()
    in_slab = np.abs(z - 0.5 * (lo + hi)) <= 0.5 * slab * (hi - lo) + 1e-9
    if margin:
        xy = position[:, :2]
        in_slab &= np.all((xy >= xy.min(0) + margin - 1e-9) & (xy <= xy.max(0) - margin + 1e-9), axis=1)
    return in_slab


def check_size(kind: str, n: int, n_z: int, r_infl: float, *, cell=None, tension: bool = False) -> None:
    """Refuse, before any fit, a specimen whose measured core (the middle half of its
    length, the bond reach r_infl R from the lateral faces: :func:`uniaxial` and
    :func:`tension_to_failure`) holds fewer than MIN_CORE particles; with ``tension``,
    also one whose gauge length (beyond the grips of :func:`tension_to_failure`) holds
    no two layers, so no bond that may break."""
    margin = 0.5 * float(r_infl)
    pos = specimen_positions(kind, n, n_z, cell=cell)
    if tension:
        z, grip = pos[:, 2], margin + 1.0
        zg = z[(z >= z.min() + grip - 1e-9) & (z <= z.max() - grip + 1e-9)]
        if len(zg) < 2 or np.ptp(zg) < 1e-9:
            raise SceneError("size", n, f"a specimen long enough for the tension test: its length "
                             f"{float(np.ptp(z)):g} d leaves no gauge length between grips of "
                             f"r_infl R + d = {grip:g} d at each end (n_z = {n_z}; a longer n_z)")
    held = int(core(pos, margin=margin).sum())
    if held >= MIN_CORE:
        return
    hint = "a larger --size"
    if kind in ("cubic", "fcc"):   # the lattice's smallest size that passes (geometry only)
        for m in range(n + 1, n + 64):
            if core(specimen_positions(kind, m, max(m, n_z * m // n)), margin=margin).sum() >= MIN_CORE:
                hint = f"--size {m} or more"
                break
    raise SceneError("size", n, f"a specimen whose measured core holds at least {MIN_CORE} particles: "
                     f"the {n} x {n} x {n_z} {kind} specimen has {held} in the middle half of its "
                     f"length at least r_infl R = {margin:g} d from the lateral faces at "
                     f"r_infl = {r_infl:g}; {hint}")


def specimen_model(kind: str, n: int, material: Material, *, seed: int = 0, n_z: int | None = None,
                   surface_correction: bool = False):
    """A model of an n x n x n_z block (particle counts per edge for cubic; conventional
    cells for fcc; for random, a periodic packing of n^3 spheres, tiled round(n_z / n)
    times along z, cut open) of spheres of diameter 1. ``surface_correction``: the
    scene's run.surface_correction (:func:`jaxdem.bonds.bond_completion`; lattices
    only). Off by default: the virtual tests measure the core by the per-particle virial
    stress, which splits each bond's virial 1/2 : 1/2 between its ends while the
    completion weights its energy w_i : w_j, so within the bond reach of a completed face
    a particle's virial is not its share of the stress (measured: the core of a 6^3
    multibody block reads E 1.20x the periodic value); with plain bonds the core is
    within 0.7 % from n = 6 (docs/calibration.md). Returns (model, volume per particle)."""
    n_z = n if n_z is None else n_z
    mat = Material(**{**material.__dict__, "name": "specimen",
                      "tensile_strength": material.tensile_strength or 1.0})
    run = Run(precision="float64", bond_tolerance=1e-6, surface_correction=surface_correction)
    if kind in ("cubic", "fcc"):
        a = 1.0 if kind == "cubic" else np.sqrt(2.0)
        hi = (a * n, a * n, a * n_z)
        body = Body("block", "specimen", lattice=kind, lo=(0, 0, 0), hi=hi, radius=0.5)
        v_cell = float(CELL_VOLUME[kind])
    else:   # the periodic cell tiled round(n_z / n) times along z (exact: it is periodic)
        cell = make_cell("random", n_random=n ** 3, seed=seed)
        pos = specimen_positions(kind, n, n_z, cell=cell)
        body = Body("block", "specimen", lattice="explicit", positions=pos, radius=0.5)
        v_cell = cell.volume / n ** 3
    return build(Scene([mat], [body], run=run)), v_cell


def specimen_neighbors(model):
    """The contact list of the specimen at rest (allocate outside jit)."""
    return model.contact_list.allocate(np.asarray(model.a["position"])) if model.features.contacts else None


def _setup(model, strain, slab, margin):
    x0 = jnp.asarray(model.a["position"])
    z = np.asarray(model.a["position"][:, 2])
    lo, hi = z.min(), z.max()
    # the grips: the end layers of a lattice; for an explicit (random) packing, whose
    # ends are single particles, every centre within half a diameter of an end
    depth = 1e-6 if model.scene.bodies[0].lattice != "explicit" else 0.5
    ends = (z < lo + depth) | (z > hi - depth)
    fixed = np.zeros(x0.shape, bool)
    fixed[ends, 2] = True
    uc = np.zeros(x0.shape)
    uc[ends, 2] = strain * (z[ends] - lo)     # affine in the grips (0 and strain L on a lattice)
    c = x0 - jnp.mean(x0, axis=0)
    gauge = jnp.stack([jnp.zeros_like(x0).at[:, 0].set(1.0), jnp.zeros_like(x0).at[:, 1].set(1.0),
                       jnp.stack([-c[:, 1], c[:, 0], jnp.zeros_like(c[:, 0])], 1)])
    gauge = gauge / jnp.linalg.norm(gauge.reshape(3, -1), axis=1)[:, None, None]
    in_slab = core(model.a["position"], slab, margin)
    if in_slab.sum() < MIN_CORE:
        raise ValueError(f"margin = {margin:g}: the measured core of this specimen holds "
                         f"{int(in_slab.sum())} particles; use a wider specimen or margin=0")
    return x0, jnp.asarray(fixed), jnp.asarray(uc), gauge, in_slab


def _slot_bonds(model, nbrs):
    """The bond of each contact slot of the fixed specimen list (Model.slot_bonds)."""
    return model.slot_bonds(nbrs.idx) if model.features.exclusive else None


def solve(model, params, intact=None, *, strain=STRAIN, slab=0.5, margin=0.0, nbrs=None,
          tol=1e-12):
    """Equilibrium displacements u (N, 3) of the stretched specimen and the set-up."""
    x0, fixed, uc, gauge, in_slab = _setup(model, strain, slab, margin)
    d = model.derived(params)
    intact = jnp.ones(model.n_bonds, bool) if intact is None else intact
    if nbrs is None and model.features.contacts:
        raise ValueError("solve: pass nbrs=specimen_neighbors(model) (allocated outside jit)")
    zero = jnp.zeros_like(x0)
    gran = _slot_bonds(model, nbrs)    # once, not in every product of the cg solve
    force = lambda u: model.forces(params, d, x0, zero, 0.0, intact, nbrs, u=u, slot_bond=gran)[0]
    K = lambda u: -jax.jvp(force, (zero,), (u,))[1]
    k_scale = jnp.max(d.bond.ae / d.bond.r_e)
    free = ~fixed

    def A(v):
        g = jnp.einsum("kni,ni->k", gauge, v)
        return jnp.where(free, K(v), 0.0) + k_scale * jnp.einsum("k,kni->ni", g, gauge)

    b = jnp.where(free, -K(uc), 0.0)
    u, _ = cg(A, b, tol=tol, maxiter=20 * x0.size)
    return jnp.where(free, u, 0.0) + uc, (x0, in_slab, d, nbrs, intact)


def measure(model, params, u, setup, v_cell):
    """(sigma_zz, strain tensor eps) of the middle slab."""
    x0, in_slab, d, nbrs, intact = setup
    zero = jnp.zeros_like(x0)
    _, aux = model.forces(params, d, x0, zero, 0.0, intact, nbrs, stress=True, u=u,
                          slot_bond=_slot_bonds(model, nbrs))
    idx = np.nonzero(in_slab)[0]
    sig = jnp.sum(aux.virial[idx], axis=0) / (len(idx) * v_cell)
    X = x0[idx] - jnp.mean(x0[idx], axis=0)
    U = u[idx] - jnp.mean(u[idx], axis=0)
    G = jnp.linalg.solve(X.T @ X, X.T @ U).T
    return sig, 0.5 * (G + G.T)


def default_margin(model) -> float:
    """Lateral margin of the measured core: the bond reach r_infl R (in d = 1 units),
    so that every measured particle has all its bonds."""
    return 0.5 * float(model.scene.materials[0].r_infl)


def uniaxial(model, params, v_cell, *, margin=None, **kw):
    """E and nu of the specimen (dict of jnp scalars, differentiable in params),
    measured in the middle slab at least ``margin`` (default: the bond reach) from
    the lateral faces; margin = 0 measures the whole cross-section."""
    margin = default_margin(model) if margin is None else margin
    u, setup = solve(model, params, margin=margin, **kw)
    sig, eps = measure(model, params, u, setup, v_cell)
    return {"E": sig[2, 2] / eps[2, 2], "nu": -(eps[0, 0] + eps[1, 1]) / (2 * eps[2, 2]),
            "sigma": sig, "eps": eps}


def gauge_bonds(model, grip):
    """Bonds that may break: both particles farther than ``grip`` from the loaded ends
    (the grips are glued platens; failure must start in the gauge length)."""
    z = np.asarray(model.a["position"][:, 2])
    lo, hi = z.min() + grip - 1e-9, z.max() - grip + 1e-9
    zi, zj = z[model.a["pairs"][:, 0]], z[model.a["pairs"][:, 1]]
    return jnp.asarray((zi >= lo) & (zi <= hi) & (zj >= lo) & (zj <= hi))


def _event(model, params, v_cell, intact, nbrs, breakable, margin=0.0):
    """Stress at which the next intact bond breaks, and the bonds that break then."""
    u, setup = solve(model, params, intact, nbrs=nbrs, margin=margin)
    sig, _ = measure(model, params, u, setup, v_cell)
    b = setup[2].bond
    x0 = setup[0]
    dx = (x0[b.i] - x0[b.j]) + (u[b.i] - u[b.j])  # reference + displacement
    eb = (jnp.sqrt(jnp.sum(dx * dx, -1)) - b.r_e) / b.r_e
    ratio = jnp.where(intact & breakable & (eb > 0), b.eps_c / jnp.where(eb > 0, eb, 1.0), jnp.inf)
    lam = jnp.min(ratio)  # load factor on STRAIN at which the first bond breaks
    return lam * sig[2, 2], ratio <= (1.0 + 1e-6) * lam, lam


def tension_to_failure(model, params, v_cell, *, grip: float | None = None, margin=None,
                       max_events: int = 200, stop_fraction: float = 0.8, log=None):
    """Tensile strength [Pa] of the specimen: the peak of the sequentially linear
    event sequence, bonds breaking only in the gauge length (``grip``: depth of the
    glued end zones, default the bond reach r_infl R + d). Returns (strength (jnp,
    the same as a function of params at the peak's damage state, record). ``log`` (a
    callable taking a line) hears every 10th event."""
    intact = jnp.ones(model.n_bonds, bool)
    nbrs = specimen_neighbors(model)
    if grip is None:
        grip = 0.5 * float(model.scene.materials[0].r_infl) + 1.0
    breakable = gauge_bonds(model, grip)
    margin = default_margin(model) if margin is None else margin
    ev = jax.jit(lambda p, m: _event(model, p, v_cell, m, nbrs, breakable, margin))
    hist, masks = [], []
    for _ in range(max_events):
        s, brk, lam = ev(params, intact)
        s = float(s)
        if not np.isfinite(s):
            break
        hist.append((s, int(jnp.sum(brk)), float(lam) * STRAIN))
        masks.append(intact)
        peak = max(h[0] for h in hist)
        if s < stop_fraction * peak:
            break
        if log is not None and len(hist) % 10 == 0:
            log(f"tension to failure: event {len(hist)}, stress {s:.4g} Pa (peak so far {peak:.4g} Pa)")
        intact = intact & ~brk
    if not hist:
        raise ValueError(f"tension_to_failure: no bond of the gauge length is stretched (grip = {grip:g} "
                         f"of a specimen {float(np.ptp(model.a['position'][:, 2])):g} long; make it longer)")
    k = int(np.argmax([h[0] for h in hist]))
    at_peak = lambda p: _event(model, p, v_cell, masks[k], nbrs, breakable, margin)[0]
    return jnp.asarray(hist[k][0]), at_peak, {"events": [{"stress": h[0], "bonds_broken": h[1], "strain": h[2]} for h in hist],
                      "peak_event": k}
