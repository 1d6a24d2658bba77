"""Small scenes for the inverse-problem examples (docs/inverse.md): coarse versions of
the paper's two examples and a bar for elastic waves, small enough that a gradient
through a whole run takes seconds on a 2-core CPU. float64 (build them inside
``with jax.enable_x64(True):``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

import jaxdem as jd


def small_beam(v0=0.5, band=0.9, nx=16, ny=2, nz=4, R=0.035, gap=1e-4, t_end=None):
    """The beam impact (Fig. 5; jaxdem/scenes/beam-impact.toml) coarsened: a concrete
    beam of nx x ny x nz particles of R = 35 mm (the full scene: 64 x 4 x 8) on two
    steel supports under its ends, struck at mid-span by a 2 x 2 x 2 steel hammer at
    ``v0`` [m/s] that starts ``gap`` [m] above the beam (the full scene: 1 mm). Concrete: E = 30 GPa, f_t = 2.7 MPa, r_infl = 4 R, the scene's
    calibrated a and p, lambda_d = 0.2, the damage surrogate with ``band`` (so that
    gradients reach f_t through fracture). No gravity (as in the full scene)."""
    d = 2 * R
    L, W, H = nx * d, ny * d, nz * d
    concrete = jd.Material("concrete", density=2300.0, young=30e9, area_factor=0.344314415282877,
                           area_exponent=-2.760086907172609, tensile_strength=2.7e6, r_infl=4.0,
                           damping_ratio=0.2, friction=0.3, damage_band=band)
    steel = jd.Material("steel", density=8000.0, young=200e9, area_factor=0.14056292853770985,
                        tensile_strength=np.inf, r_infl=4.0, damping_ratio=0.2, friction=0.3)
    xm = 0.5 * L
    bodies = [jd.Body("beam", "concrete", lattice="cubic", lo=(0, 0, 0), hi=(L, W, H), radius=R),
              jd.Body("hammer", "steel", lattice="cubic", lo=(xm - d, 0, H + gap),
                      hi=(xm + d, d * 2, H + gap + 2 * d), radius=R, velocity=(0, 0, -v0))]
    sup = [jd.Box("support_left", center=(d, W / 2, -0.05), half_size=(R, W, 0.05), young=200e9),
           jd.Box("support_right", center=(L - d, W / 2, -0.05), half_size=(R, W, 0.05), young=200e9)]
    run = jd.Run(precision="float64", dt=5e-6, t_end=t_end or 0.003)
    return jd.Scene([concrete, steel], bodies, sup, run=run, name="small-beam")


def small_cutting(nx=10, ny=3, nz=5, R=0.01, speed=0.5, mu=0.1, wall_mu=0.1, t_start=0.0):
    """The granular cutting (Fig. 4; jaxdem/scenes/granular-cutting.toml) coarsened:
    a cubic bed of nx x ny x nz grains of R = 10 mm (the full scene: 33 x 5 x 7) in a
    bin, the blade 5 mm from the bed cutting its top 2 layers at ``speed`` [m/s] from
    ``t_start`` (the full scene: 0.1 m/s after 0.3 s of settling; a cubic bed barely
    settles, so the small one starts at once). Soil: rho = 855, E = 2.76 MPa, a = 2/pi,
    lambda_d = 0.2, mu_d = ``mu`` grain-grain, ``wall_mu`` grain-wall."""
    d = 2 * R
    L, W, H = nx * d, ny * d, nz * d
    soil = jd.Material("soil", density=855.0, young=2.76e6, tensile_strength=0.0, r_infl=2.0,
                       contact_area_factor=2 / np.pi, damping_ratio=0.2, friction=mu)
    bed = jd.Body("bed", "soil", lattice="cubic", lo=(0, 0, 0), hi=(L, W, H), radius=R)
    cut = H - 2 * d                                   # the blade's lower edge
    top = H + 0.1
    wall = dict(young=3e8, friction=wall_mu)
    blade = jd.Box("blade", center=(-0.01, W / 2, 0.5 * (cut + top)), half_size=(0.005, W / 2 + 0.01,
                   0.5 * (top - cut)), velocity=(speed, 0, 0), motion_start=t_start, **wall)
    planes = [jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), **wall),
              jd.Plane("left", point=(-0.005, 0, 0), normal=(1, 0, 0), **wall),
              jd.Plane("right", point=(L, 0, 0), normal=(-1, 0, 0), **wall),
              jd.Plane("front", point=(0, 0, 0), normal=(0, 1, 0), **wall),
              jd.Plane("back", point=(0, W, 0), normal=(0, -1, 0), **wall)]
    # the cutting scene's step: the stability rule alone (contacts span 4.7-6.5 steps;
    # the draft does not move with dt, docs/speed-accuracy.md)
    run = jd.Run(precision="float64", gravity=(0, 0, -9.81), dt_safety=0.9, contact_steps=0)
    return jd.Scene([soil], [bed], [blade] + planes, run=run, name="small-cutting")


def bar(n=40, R=0.01, E=1e9, a=1.0, density=2000.0, damping=0.0):
    """A 1-D chain of n bonded particles along x (nearest-neighbour bonds, r_infl = 2 R):
    an elastic bar for wave arrival times. The wave speed of the chain's long waves is
    c = d sqrt(k / m), k = a E' A0 / d, A0 = pi d^2 / 2 (Eqs. 3-4 with A = a A0)."""
    d = 2 * R
    mat = jd.Material("bar", density=density, young=E, tensile_strength=np.inf, r_infl=2.0,
                      area_factor=a, damping_ratio=damping)
    pos = np.stack([np.arange(n) * d, np.zeros(n), np.zeros(n)], axis=1)
    body = jd.Body("bar", "bar", lattice="explicit", positions=pos, radius=R)
    return jd.Scene([mat], [body], run=jd.Run(precision="float64", dt_safety=0.5), name="bar")


# ---------------------------------------------------------------------- fitting
def fit(residuals, z0, *, max_iter=40, gtol=1e-7, optimizer="lbfgs", learning_rate=0.05, log=print):
    """Least squares with optax: minimise 0.5 mean(residuals(z)^2) over z (log-parameters
    scaled to O(1)), from z0. ``residuals`` must be jax-traceable. L-BFGS with optax's
    zoom line search (``optimizer="lbfgs"``) or Adam with a learning rate decaying 10x
    over the run (``"adam"``; returns the lowest-loss iterate). Stops when the gradient's max-norm is
    below ``gtol`` or after ``max_iter`` iterations. Returns dict(z, loss, iterations,
    wall_s (the iterations), compile_s (compiling one iteration), history)."""
    import time
    import jax
    import jax.numpy as jnp
    import optax

    loss = lambda z: 0.5 * jnp.mean(residuals(z) ** 2)
    if optimizer == "lbfgs":
        opt = optax.lbfgs()
    else:   # Adam, the learning rate decaying 10x over max_iter: robust to small ripples
        opt = optax.adam(optax.exponential_decay(learning_rate, max_iter, 0.1))
    vg = optax.value_and_grad_from_state(loss) if optimizer == "lbfgs" else jax.value_and_grad(loss)

    @jax.jit
    def step(z, s):
        if optimizer == "lbfgs":
            v, g = vg(z, state=s)
            u, s = opt.update(g, s, z, value=v, grad=g, value_fn=loss)
        else:
            v, g = vg(z)
            u, s = opt.update(g, s, z)
        return optax.apply_updates(z, u), s, v, g

    z = jnp.asarray(z0)
    s = opt.init(z)
    t0 = time.perf_counter()
    step = step.lower(z, s).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    hist = []
    it = 0
    best = (np.inf, np.asarray(z), 0)
    for it in range(1, max_iter + 1):
        z_in = np.asarray(z)
        z, s, v, g = step(z, s)
        gmax = float(jnp.max(jnp.abs(g)))
        if float(v) < best[0]:
            best = (float(v), z_in, it)
        hist.append({"iteration": it, "loss": float(v), "grad_max": gmax, "z": z_in.tolist()})
        if log:
            log(f"  it {it:3d}  loss {float(v):.6e}  |g| {gmax:.3e}  z {np.round(z_in, 5)}")
        if gmax < gtol:
            break
    wall = time.perf_counter() - t0
    if optimizer == "lbfgs":
        zf = np.asarray(z)
        return {"z": zf, "loss": float(jax.jit(loss)(zf)), "iterations": it,
                "wall_s": wall, "compile_s": compile_s, "history": hist}
    # Adam: the iterate with the lowest loss seen (its loss was evaluated at it)
    return {"z": best[1], "loss": best[0], "iterations": it, "best_iteration": best[2],
            "wall_s": wall, "compile_s": compile_s, "history": hist}


def save_result(key, value, path=None):
    """Merge ``value`` under ``key`` into docs/inverse_results.json (examples/output/ is
    git-ignored)."""
    import json
    path = Path(path or Path(__file__).resolve().parents[1] / "docs" / "inverse_results.json")
    data = json.loads(path.read_text()) if path.exists() else {}
    data[key] = value
    path.write_text(json.dumps(data, indent=1, default=float) + "\n")
    print("wrote", path)
