"""End-to-end calibration of a material: elastic fit, virtual tests, strength fit, TOML.

:func:`calibrate` fits (a, p) to E, nu on the exact periodic tensor
(:mod:`.fit`), checks them in the finite-specimen uniaxial test (:mod:`.specimen`),
then fits the bond tensile strength (the material's ``tensile_strength``, which sets
the bond critical strain eps_c = tensile_strength / young) so that the specimen's
tension test to failure gives the target f_t, and re-runs that test to report what
is achieved. :func:`write_toml` writes ``[materials.<name>]`` (Material fields only,
to paste or load into a scene) and ``[calibration.<name>]`` (targets, achieved values,
iterations, gradient checks).
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import time
import tomllib
from pathlib import Path

import numpy as np

import jax
import jax.numpy as jnp
import optax
import tomli_w

from ..errors import SceneError
from ..scene import Material
from .arrangements import make_cell
from .fit import fit_elastic, gradient_check
from .specimen import check_size, specimen_model, specimen_neighbors, tension_to_failure, uniaxial


def fit_strength(model, params, v_cell, target: float, *, margin=None, max_iter: int = 50,
                 tol: float = 1e-12, log=None):
    """Fit the bond tensile strength (log-parametrised, optax L-BFGS) so that the
    specimen's tension test gives ``target`` [Pa]; the damage sequence is that of the
    starting value (it does not change when eps_c of one material is scaled).
    Returns (fitted tensile_strength, iterations, gradient check, first record).
    ``log`` (a callable taking a line) hears the stages and every iteration."""
    _, at_peak, rec = tension_to_failure(model, params, v_cell, margin=margin, log=log)
    with_ft = lambda th: dataclasses.replace(params, tensile_strength=jnp.exp(th))
    loss = lambda th: 0.5 * jnp.sum(jnp.log(at_peak(with_ft(th)) / target) ** 2)
    theta = jnp.log(params.tensile_strength)
    opt = optax.lbfgs()
    state = opt.init(theta)
    vg = optax.value_and_grad_from_state(loss)

    @jax.jit
    def step(theta, state):
        value, grad = vg(theta, state=state)
        upd, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=loss)
        theta = optax.apply_updates(theta, upd)
        return theta, state, loss(theta)

    it = 0
    for it in range(1, max_iter + 1):
        theta, state, value = step(theta, state)
        if log is not None:
            log(f"strength fit: iteration {it}, loss {float(value):.3g}")
        if float(value) < tol:
            break
    return float(jnp.exp(theta)[0]), it, gradient_check(loss, theta * 1.01, h=1e-6), rec


MAX_SPECIMEN = 2_000_000   # particles of the virtual-test specimen (the default, 8^3, has 512)


def calibrate(lattice: str, r_infl: float, young: float, poisson: float | None = None,
              tensile_strength: float | None = None, *, name: str = "material",
              density: float | None = None, n: int = 8, n_z: int | None = None,
              fit: str = "area_factor", start=None, multibody: bool = False, cell=None,
              log=None) -> dict:
    """Calibrate a material on ``lattice`` at ``r_infl`` (units of R). Run inside
    ``jax.enable_x64(True)``. ``multibody`` fits the non-central term's g instead of the
    bond-area exponent (:func:`.fit.fit_elastic`); ``cell`` replaces the periodic cell
    of the elastic fit (default for "random": the n^3-sphere packing the specimen is cut
    from, so that both tests see one packing). The specimen's size is checked before
    any fit (:func:`.specimen.check_size`). ``log`` (a callable taking a line, e.g.
    print to stderr) hears each stage and the fits' iterations. Returns a dict with
    "material" (Material fields) and "calibration" (targets, achieved values,
    iterations, checks)."""
    _check_input(tensile_strength, n, r_infl)
    t0 = time.perf_counter()
    say = (lambda line: log(f"{line} ({time.perf_counter() - t0:.0f} s)")) if log is not None else None
    n_z, packing = _specimen_shape(lattice, n, n_z, r_infl, tensile_strength)
    if cell is None and lattice == "random":   # the packing the specimen is cut from
        cell = packing
    if say:
        say(f"elastic fit on the periodic {lattice} cell, r_infl = {r_infl:g} R")
    f = fit_elastic(lattice, r_infl, young, poisson, fit=fit, start=start, multibody=multibody, cell=cell,
                    log=say)
    if say:
        say(f"elastic fit: {f.iterations} iterations, E = {f.young:.6g} Pa, nu = {f.poisson:.5f}")
    mat = Material(name=name, density=density or 1000.0, young=float(young), bar_modulus=f.bar_modulus,
                   area_factor=f.area_factor, area_exponent=f.area_exponent,
                   multibody_shear=f.multibody_shear,
                   tensile_strength=float(tensile_strength or 1.0), r_infl=float(r_infl))
    model, v_cell = specimen_model(lattice, n, mat, n_z=n_z)
    params = model.params()
    nb = specimen_neighbors(model)
    if say:
        say(f"uniaxial test of the {n} x {n} x {n_z} specimen ({model.n} particles, {model.n_bonds} bonds)")
    spec = jax.jit(lambda p: uniaxial(model, p, v_cell, nbrs=nb))(params)
    if say:
        say(f"specimen: E = {float(spec['E']):.6g} Pa, nu = {float(spec['nu']):.5f}")
    cal = _elastic_record(lattice, r_infl, fit, young, poisson, f, model.n, [n, n, n_z], spec)
    out = {"r_infl": float(r_infl), "young": float(young), "bar_modulus": f.bar_modulus,
           "area_factor": f.area_factor, "area_exponent": f.area_exponent}
    if multibody:
        out["multibody_shear"] = f.multibody_shear
    if density is not None:
        out["density"] = float(density)
    if tensile_strength is not None:
        out["tensile_strength"] = _strength_stage(model, params, v_cell, tensile_strength, young, cal, say)
    return {"name": name, "material": out, "calibration": cal}


def _check_input(tensile_strength, n, r_infl) -> None:
    """Refuse a tensile strength that is not a finite positive number and a specimen
    edge too short for its core (the bond reach from every face) to hold particles."""
    if tensile_strength is not None and not (np.isfinite(tensile_strength) and tensile_strength > 0):
        raise SceneError("tensile_strength", tensile_strength, "a tensile strength > 0 [Pa]")
    if not isinstance(n, (int, np.integer)) or n < r_infl + 2:
        raise SceneError("size", n, f"a specimen edge of at least r_infl + 2 = {r_infl + 2:g} particles, "
                         "so that its core (the bond reach from every face) holds particles")


def _specimen_shape(lattice: str, n: int, n_z, r_infl: float, tensile_strength):
    """(the specimen's height n_z in particles (default: 2 n for a tension test, else
    n), the random packing it is cut from (None on a lattice)), its size checked
    before its lattice is made (:func:`.specimen.check_size`)."""
    n_z = n_z or (2 * n if tensile_strength else n)
    if n * n * n_z > MAX_SPECIMEN:   # before its lattice is made (2**31 hung here)
        raise SceneError("size", n, f"a specimen of at most {MAX_SPECIMEN} particles (the virtual "
                         f"tests run it many times): {n} x {n} x {n_z} is {n * n * n_z}")
    packing = make_cell("random", n_random=n ** 3, seed=0) if lattice == "random" else None
    check_size(lattice, n, n_z, r_infl, cell=packing, tension=tensile_strength is not None)
    return n_z, packing


def _elastic_record(lattice, r_infl, fit, young, poisson, f, particles: int, shape: list, spec) -> dict:
    """The "calibration" record of the elastic stage: targets, the periodic cell's
    moduli, the fit's iterations and checks, the specimen's E and nu."""
    cal = {"lattice": lattice, "r_infl": float(r_infl), "fit": fit,
           "target": {"young": float(young)},
           "periodic": {"young": f.young, "poisson": f.poisson, "zener": f.moduli["zener"],
                        "young_hill": f.moduli["E_hill"], "poisson_hill": f.moduli["nu_hill"],
                        "C11": f.moduli["C11"], "C12": f.moduli["C12"], "C44": f.moduli["C44"]},
           "reachable_poisson": list(f.reachable),
           "elastic_fit": {"iterations": f.iterations, "final_loss": f.loss_history[-1] if f.loss_history else 0.0,
                           "young_rel_error": f.young_rel_error, "gradient_check": f.grad_check},
           "specimen": {"particles": particles, "shape": shape, "young": float(spec["E"]),
                        "poisson": float(spec["nu"])}}
    if poisson is not None:
        cal["target"]["poisson"] = float(poisson)
        cal["elastic_fit"]["poisson_error"] = f.poisson_error
    return cal


def _strength_stage(model, params, v_cell, tensile_strength: float, young: float, cal: dict, say) -> float:
    """Fit the bond tensile strength to the target f_t (:func:`fit_strength`), run the
    tension test to failure again with it and book both in ``cal``; returns the fitted
    tensile_strength [Pa]."""
    cal["target"]["tensile_strength"] = float(tensile_strength)
    if say:
        say("strength fit: tension to failure of the specimen")
    ft, it, gc, rec0 = fit_strength(model, params, v_cell, tensile_strength, log=say)
    p2 = dataclasses.replace(params, tensile_strength=jnp.asarray([ft]))
    if say:
        say(f"strength fit: {it} iterations, bond tensile_strength {ft:.6g} Pa; tension to failure again")
    achieved, _, rec = tension_to_failure(model, p2, v_cell, log=say)
    if say:
        say(f"specimen: f_t = {float(achieved):.6g} Pa")
    cal["strength_fit"] = {"iterations": it, "start_strength": rec0["events"][rec0["peak_event"]]["stress"],
                           "gradient_check": gc, "bond_critical_strain": ft / young}
    cal["specimen"]["tensile_strength"] = float(achieved)
    cal["specimen"]["failure_events"] = len(rec["events"])
    cal["specimen"]["peak_event"] = rec["peak_event"]
    return ft


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, float) and not np.isfinite(v):
        return str(v)
    return v


def write_toml(records: list[dict], path) -> None:
    """``[materials.<name>]`` and ``[calibration.<name>]`` of each record."""
    doc = {"materials": {r["name"]: _plain(r["material"]) for r in records},
           "calibration": {r["name"]: _plain(r["calibration"]) for r in records}}
    head = ("# jaxdem calibration (jaxdem calibrate / calibration/*.py).\n"
            "# [materials.<name>]: Material fields; a scene takes them with a top-level\n"
            "# include = \"<this file>\" (its own [materials.<name>] adds density and the other\n"
            "# fields). [calibration.<name>]: targets and the values the virtual tests\n"
            "# achieve with these parameters (not read by a scene).\n")
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    try:   # written beside it and moved over it whole: a failed write leaves the old file
        tmp.write_text(head + tomli_w.dumps(doc))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def read_material(path, name: str, **fields) -> Material:
    """The calibrated ``[materials.<name>]`` of a file as a Material (``fields`` add
    or override, e.g. density)."""
    doc = tomllib.loads(Path(path).read_text())
    table = doc.get("materials", {}).get(name)
    if table is None:
        raise SceneError("materials", name, f"a material of {path}: " + ", ".join(doc.get("materials", {})))
    kw = {"density": 1000.0, **table, **fields}
    return Material(name=name, **kw)
