"""Gradient fit (optax L-BFGS) of the bond parameters to a target E and nu.

The continuous parameters are the area factor a, E' and the bond-area exponent p of
A_ij = a (r_e / d)^p A0_ij (jaxdem.model.derived). a and E' enter the bonds only as the
product a E', so they scale the stiffness together and cannot be fitted together: jaxdem
fits theta = (log a, p) with E' fixed (E' = E, the paper's choice, by default), or
(log E', p) with a fixed. nu does not depend on the scale; it depends on p only, so the
reachable nu of an arrangement is the range of nu(p) over p in [-P_MAX, P_MAX]. A
target outside it is refused with that range, before any fit.

With ``multibody=True`` the non-central term of :mod:`jaxdem.multibody` is on and jaxdem
fits theta = (log scale, log g) at p = ``area_exponent`` (default 0): g lowers nu below
the central-force value nu(p) without the anisotropy that p brings, down to
nu(G_MB_MAX) (the term's shear G = G_MB_MAX x the central shear modulus).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import jax
import jax.numpy as jnp
import optax

from ..errors import SceneError
from .arrangements import make_cell
from .elastic import elastic_tensor, moduli, periodic_bonds

P_MAX = 8.0          # |p| searched for the reachable range
G_MB_MAX = 20.0      # the multibody term's shear at the low end of its reachable nu, in
                     # units of the central bonds' (Hill) shear modulus
NU_WEIGHT = 4.0      # residual weight of nu against log(E / E_target)


def default_measure(kind: str) -> str:
    """Which E, nu a target means: along a lattice axis (the uniaxial test of a
    specimen cut along the lattice, as the paper's beams are), or the isotropic
    Hill average for a random packing."""
    return "hill" if kind == "random" else "axis"


def response(pb, a, p, e_prime, measure, multibody_shear=None):
    """(E, nu) of the cell for bond parameters a, p, E' (and the multibody g)."""
    m = moduli(elastic_tensor(pb, a, p, e_prime, multibody_shear=multibody_shear))
    return m[f"E_{measure}"], m[f"nu_{measure}"]


def nu_curve(pb, measure, p_grid):
    """nu(p) on a grid (nan where the cell is unstable: C not positive definite)."""
    def one(p):
        C = elastic_tensor(pb, 1.0, p, 1.0)
        ok = jnp.min(jnp.linalg.eigvalsh(C)) > 1e-9 * jnp.max(jnp.diagonal(C))
        return jnp.where(ok, moduli(C)[f"nu_{measure}"], jnp.nan)
    return np.asarray(jax.vmap(one)(jnp.asarray(p_grid)))


def reachable_nu(pb, measure, n_grid: int = 161):
    """(nu_min, nu_max, p_grid, nu_grid) of central bonds with |p| <= P_MAX."""
    p = np.linspace(-P_MAX, P_MAX, n_grid)
    nu = nu_curve(pb, measure, p)
    ok = np.isfinite(nu)
    if not ok.any():
        return np.nan, np.nan, p, nu
    return float(nu[ok].min()), float(nu[ok].max()), p, nu


@dataclass
class Fit:
    """Result of :func:`fit_elastic`: fitted parameters, achieved values and the run."""

    area_factor: float
    area_exponent: float
    bar_modulus: float
    multibody_shear: float
    young: float
    poisson: float
    target_young: float
    target_poisson: float
    iterations: int
    loss_history: list = field(default_factory=list)
    grad_check: dict = field(default_factory=dict)
    reachable: tuple = (np.nan, np.nan)
    moduli: dict = field(default_factory=dict)

    @property
    def young_rel_error(self):
        return abs(self.young / self.target_young - 1.0)

    @property
    def poisson_error(self):
        return abs(self.poisson - self.target_poisson)


def _check_target(kind, r_infl, measure, young, poisson, lo, hi, multibody=False, central=None):
    """Refuse a target outside the reachable nu range [lo, hi] with the way to move it:
    the multibody term lowers nu, central bonds (p) reach what ``central()`` (their
    range) gives, other nu need another arrangement or r_infl."""
    if not (np.isfinite(young) and young > 0):
        raise SceneError("young", young, "a Young's modulus > 0 [Pa]")
    if not np.isfinite(lo):
        raise SceneError("r_infl", r_infl, f"an influence radius at which the {kind} arrangement "
                         "with central bonds is stable (at this r_infl it has no shear stiffness)")
    if poisson is None or lo - 1e-12 <= poisson <= hi + 1e-12:
        return
    where = f"the {kind} arrangement at r_infl = {r_infl:g}"
    other = "another lattice or r_infl (the reachable range depends on both: docs/calibration.md)"
    if multibody:
        if poisson < lo:
            hint = (f"below it the term's shear would exceed {G_MB_MAX:g}x the bonds': "
                    f"{other}")
        else:   # the term only lowers nu: above its top only central bonds (p) can help
            c_lo, c_hi = central()
            hint = ("its top is the central-bond value and the term only lowers nu; "
                    + (f"central bonds reach it: fit area_exponent without the multibody term "
                       f"(range [{c_lo:.4f}, {c_hi:.4f}])" if c_lo - 1e-12 <= poisson <= c_hi + 1e-12
                       else f"central bonds reach at most {c_hi:.4f} here: {other}"))
        raise SceneError("poisson", poisson,
                         f"a value in the range [{lo:.4f}, {hi:.4f}] reachable on {where} with the "
                         f"multibody term ({measure} nu); {hint}")
    if poisson < lo:
        hint = "a nu below it needs the non-central term (multibody=True, --multibody), which lowers nu"
    else:
        hint = f"the non-central term (--multibody) only lowers nu: a nu above it needs {other}"
    raise SceneError("poisson", poisson,
                     f"a value in the range [{lo:.4f}, {hi:.4f}] reachable by central bonds on {where} "
                     f"({measure} nu, area_exponent in [-{P_MAX:g}, {P_MAX:g}]); {hint}")


def fit_elastic(kind: str, r_infl: float, young: float, poisson: float | None = None, *,
                measure: str | None = None, fit: str = "area_factor", bar_modulus: float | None = None,
                area_factor: float = 1.0, start: tuple | None = None, cell=None,
                max_iter: int = 200, tol: float = 1e-14, multibody: bool = False,
                area_exponent: float = 0.0, log=None) -> Fit:
    """Fit (a or E', p) so that the arrangement has Young's modulus ``young`` and Poisson
    ratio ``poisson`` (None: keep p = 0, fit the scale only); with ``multibody`` fit
    (a or E', g) at p = ``area_exponent`` (``start`` = (scale, g)).

    ``fit`` = "area_factor" (E' = ``bar_modulus`` or ``young``) or "bar_modulus" (a =
    ``area_factor``). ``start`` = (scale, p) starts the fit there; by default the scale
    is the exact one at the p of the grid point whose nu is nearest the target.
    ``log`` (a callable taking a line) hears every 10th iteration.
    Run it inside ``jax.enable_x64(True)``."""
    if fit not in ("area_factor", "bar_modulus"):
        raise SceneError("fit", fit, "'area_factor' or 'bar_modulus'")
    measure = measure or default_measure(kind)
    cell = cell if cell is not None else make_cell(kind)
    pb = periodic_bonds(cell, r_infl)
    fixed = float(bar_modulus if bar_modulus is not None else young) if fit == "area_factor" \
        else float(area_factor)
    lo, hi, pg, nug, g_max = _reachable(kind, r_infl, measure, young, poisson, pb, multibody, area_exponent)
    unpack, forward = _parametrisation(pb, measure, fit, fixed, multibody, area_exponent)

    def residual(theta):
        E, nu = forward(theta)
        r = [jnp.log(E / young)]
        if poisson is not None:
            r.append(NU_WEIGHT * (nu - poisson))
        return jnp.stack(r)

    loss = lambda th: 0.5 * jnp.sum(residual(th) ** 2)
    if start is None and multibody:   # nu is set by g / a: start at the affine estimate
        gr = _multibody_start(pb, measure, area_exponent, poisson, g_max)
        if fit == "area_factor":      # E is linear in (a, g) at fixed g / a
            E1, _ = forward(jnp.array([0.0, np.log(gr)]))
            start = (float(young / E1), float(gr * young / E1))
        else:                         # E is linear in E' at fixed a, g
            E1, _ = forward(jnp.array([0.0, np.log(gr * fixed)]))
            start = (float(young / E1), float(gr * fixed))
    elif start is None:
        p0 = 0.0 if poisson is None else _nearest_root(pg, nug, poisson)
        E1, _ = forward(jnp.array([0.0, p0]))
        start = (float(young / E1), p0)
    theta = _theta_of(start, multibody, poisson)
    if poisson is None:  # the exponent stays where it is: fit the scale only
        mask = jnp.array([1.0, 0.0])
        loss_m = lambda th: loss(th * mask + theta * (1 - mask))
    else:
        loss_m = loss
    theta, hist, it = _minimise(loss_m, theta, max_iter, tol, log)
    E, nu = (float(v) for v in forward(theta))
    a, p, ep, g = (float(v) if v is not None else None for v in unpack(theta))
    m = {k: float(v) for k, v in moduli(elastic_tensor(pb, a, p, ep, multibody_shear=g)).items()}
    return Fit(area_factor=a, area_exponent=p, bar_modulus=ep, multibody_shear=g or 0.0,
               young=E, poisson=nu,
               target_young=young, target_poisson=np.nan if poisson is None else poisson,
               iterations=it, loss_history=hist, grad_check=gradient_check(loss_m, theta + 0.05),
               reachable=(lo, hi), moduli=m)


def _reachable(kind, r_infl, measure, young, poisson, pb, multibody: bool, area_exponent: float):
    """(nu_min, nu_max, the central bonds' grid of p and its nu (None with the
    multibody term), the multibody term's g_max (None without)), the targets refused
    where the range does not hold them (:func:`_check_target`)."""
    if multibody:
        if poisson is None:
            raise SceneError("poisson", None, "a target nu for the multibody term to fit")
        lo, hi, g_max = reachable_nu_multibody(pb, measure, area_exponent)
        _check_target(kind, r_infl, measure, young, poisson, lo, hi, multibody=True,
                      central=lambda: reachable_nu(pb, measure)[:2])
        return lo, hi, None, None, g_max
    lo, hi, pg, nug = reachable_nu(pb, measure)
    _check_target(kind, r_infl, measure, young, poisson, lo, hi)
    return lo, hi, pg, nug, None


def _parametrisation(pb, measure, fit: str, fixed: float, multibody: bool, area_exponent: float):
    """(unpack, forward) of the fit's variables theta = (log scale, p) or, with the
    multibody term, (log scale, log g): unpack gives (a, p, E', g), forward the
    arrangement's (E, nu)."""
    def unpack(theta):
        scale = jnp.exp(theta[0])
        a, ep = (scale, fixed) if fit == "area_factor" else (fixed, scale)
        if multibody:
            return a, area_exponent, ep, jnp.exp(theta[1])
        return a, theta[1], ep, None

    def forward(theta):
        return response(pb, *unpack(theta)[:3], measure, multibody_shear=unpack(theta)[3])
    return unpack, forward


def _theta_of(start: tuple, multibody: bool, poisson) -> jnp.ndarray:
    """The fit's variables at ``start`` = (scale, p) or, with the multibody term,
    (scale, g): (log scale, p) (p = 0 without a target nu) or (log scale, log g)."""
    if multibody:
        return jnp.array([np.log(start[0]), np.log(start[1])])
    return jnp.array([np.log(start[0]), start[1] if poisson is not None else 0.0])


def _minimise(loss, theta, max_iter: int, tol: float, log):
    """optax L-BFGS on ``loss`` from ``theta`` until it falls below ``tol`` or after
    ``max_iter`` iterations; returns (theta, the loss of every iteration, iterations)."""
    opt = optax.lbfgs()
    state = opt.init(theta)
    vg = optax.value_and_grad_from_state(loss)
    step = jax.jit(lambda th, st: _lbfgs_step(opt, vg, loss, th, st))
    hist = []
    it = 0
    for it in range(1, max_iter + 1):
        theta, state, value = step(theta, state)
        hist.append(float(value))
        if float(loss(theta)) < tol:
            break
        if log is not None and it % 10 == 0:
            log(f"elastic fit: iteration {it}, loss {hist[-1]:.3g}")
    return theta, hist, it


def _central_shear(pb, measure, p):
    """(nu, Hill shear modulus G, volume fraction phi) of central bonds (a = E' = 1)."""
    m = moduli(elastic_tensor(pb, 1.0, p, 1.0))
    phi = pb.n_sites * np.pi / 6.0 / pb.volume
    return float(m[f"nu_{measure}"]), float(m["G_hill"]), phi


def reachable_nu_multibody(pb, measure, p: float = 0.0):
    """(nu_min, nu_max, g_max) with the multibody term at area exponent p (a = E' = 1):
    nu_max is the central-bond value (g = 0), nu_min that at g_max, where the term's
    affine shear phi g equals G_MB_MAX x the central shear modulus."""
    nu0, G, phi = _central_shear(pb, measure, p)
    g_max = G_MB_MAX * G / phi
    nu_lo = float(response(pb, 1.0, p, 1.0, measure, multibody_shear=g_max)[1])
    return nu_lo, nu0, g_max


def _multibody_start(pb, measure, p, nu, g_max):
    """g whose affine shear phi g brings the Hill moduli of central bonds (a = E' = 1) to
    nu: x = (3K (1 - 2 nu) - 2G (1 + nu)) / (2 (1 + nu)); then a = 1 scales with the fit's
    starting scale (the ratio g / a is what sets nu)."""
    m = moduli(elastic_tensor(pb, 1.0, p, 1.0))
    K, G = float(m["K_hill"]), float(m["G_hill"])
    phi = pb.n_sites * np.pi / 6.0 / pb.volume
    x = (3 * K * (1 - 2 * nu) - 2 * G * (1 + nu)) / (2 * (1 + nu))
    return float(np.clip(x / phi, 1e-6 * g_max, g_max))


def _nearest_root(p, nu, target):
    """The grid p nearest 0 where nu(p) crosses the target (nu(p) need not be monotone:
    of several solutions, the one with the smallest |p| keeps the shells most alike)."""
    r = nu - target
    cross = np.nonzero(np.isfinite(r[:-1]) & np.isfinite(r[1:]) & (r[:-1] * r[1:] <= 0))[0]
    if len(cross) == 0:
        return float(p[np.nanargmin(np.abs(r))])
    roots = p[cross] - r[cross] * (p[cross + 1] - p[cross]) / (r[cross + 1] - r[cross] + 1e-300)
    return float(roots[np.argmin(np.abs(roots))])


def _lbfgs_step(opt, vg, loss, theta, state):
    value, grad = vg(theta, state=state)
    updates, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=loss)
    return optax.apply_updates(theta, updates), state, value


def gradient_check(loss, theta, h: float = 1e-5) -> dict:
    """jax.grad of ``loss`` against central finite differences (step h) at ``theta``
    (each compiled once: run eagerly, every evaluation would compile its solver's
    loops anew)."""
    g = np.asarray(jax.jit(jax.grad(loss))(theta))
    value = jax.jit(loss)
    fd = np.array([(float(value(theta + h * e)) - float(value(theta - h * e))) / (2 * h)
                   for e in np.eye(len(theta))])
    rel = float(np.max(np.abs(g - fd)) / max(np.max(np.abs(fd)), 1e-300))
    return {"theta": np.asarray(theta).tolist(), "grad": g.tolist(), "fd": fd.tolist(), "max_rel_diff": rel}
