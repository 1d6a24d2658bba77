"""Members a few particles across against the material they were calibrated as
(docs/calibration.md, "Members"): the axial modulus and Poisson ratio (static stretch),
the bending stiffness (static pure bending) and the longitudinal wave speed (the
lowest axial mode of a free bar) of square bars n x n particles in section, for the
calibrated lattice materials of this folder, with the surface correction
(run.surface_correction, jaxdem.bonds.bond_completion) on and off; the strength of
concrete bars, the calibration specimen of concrete.toml and the first 5 ms of the
beam-impact scene, on and off. Writes members.json and members.png next to this file.

    .venv/bin/python calibration/members.py     (about an hour on 2 free CPU cores; a
                                                 run continues where members.json stops)

Units d = 1 (the specimen of jaxdem.calibration.specimen); every modulus is reported
over the member's outer section (n d)^2 and I = (n d)^4 / 12, against the material's
target E, because that is what a structure of the same outer size would have.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

import jax
import jax.numpy as jnp
from jax.scipy.sparse.linalg import cg

from jaxdem.calibration import (read_material, specimen_model, specimen_neighbors, tension_to_failure,
                                uniaxial)

HERE = Path(__file__).parent
MATERIALS = ("concrete", "steel", "concrete_multibody")   # the lattice materials that ship
SIZES = (3, 4, 6, 8, 12)
WAVE_SIZES = (4,)
STRENGTH_SIZES = (4, 6)    # concrete bars n x n x 2n taken to failure


def length(n: int) -> int:
    """Bar length in particles: the middle half of the length is at least a section
    depth clear of the grips."""
    return max(2 * n, 12)


def stiffness_operator(model, params, nbrs):
    d = model.derived(params)
    x0 = jnp.asarray(model.a["position"])
    zero = jnp.zeros_like(x0)
    gran = model.slot_bonds(nbrs.idx) if model.features.exclusive else None
    intact = jnp.ones(model.n_bonds, bool)
    force = lambda u: model.forces(params, d, x0, zero, 0.0, intact, nbrs, u=u, slot_bond=gran)[0]
    return force, (lambda u: -jax.jvp(force, (zero,), (u,))[1]), d


def bending(model, params, nbrs, theta=1e-6):
    """EI of pure bending about y: the end layers turned by -+theta/2 about their
    centre lines (u_z = -+theta/2 (x - x_c), frictionless grips), every other component
    free. M from the grip's reactions (sum F_z (x - x_c) on the top layer), the
    curvature kappa from a fit u_z = c + b.(x, y, z) + kappa x z + e y z in the middle
    half of the length."""
    force, K, d = stiffness_operator(model, params, nbrs)
    x0 = np.asarray(model.a["position"])
    z = x0[:, 2]
    lo, hi = z.min(), z.max()
    bot, top = z < lo + 1e-6, z > hi - 1e-6
    xc = x0[:, 0].mean()
    fixed = np.zeros(x0.shape, bool)
    fixed[bot | top, 2] = True
    uc = np.zeros(x0.shape)
    uc[bot, 2] = -0.5 * theta * (x0[bot, 0] - xc)
    uc[top, 2] = 0.5 * theta * (x0[top, 0] - xc)
    c = x0 - x0.mean(0)
    gauge = np.stack([np.eye(3)[0][None, :].repeat(len(x0), 0), np.eye(3)[1][None, :].repeat(len(x0), 0),
                      np.stack([-c[:, 1], c[:, 0], 0 * c[:, 0]], 1)])
    gauge = jnp.asarray(gauge / np.linalg.norm(gauge.reshape(3, -1), axis=1)[:, None, None])
    free = jnp.asarray(~fixed)
    k_scale = jnp.max(d.bond.ae / d.bond.r_e)

    def A(v):
        g = jnp.einsum("kni,ni->k", gauge, v)
        return jnp.where(free, K(v), 0.0) + k_scale * jnp.einsum("k,kni->ni", g, gauge)

    b = jnp.where(free, -K(jnp.asarray(uc)), 0.0)
    u, _ = cg(A, b, tol=1e-12, maxiter=20 * x0.size)
    u = np.asarray(jnp.where(free, u, 0.0) + uc)
    f = np.asarray(K(jnp.asarray(u)))            # K u: the reactions at the grips
    M = float(np.sum(f[top, 2] * (x0[top, 0] - xc)))
    mid = np.abs(z - 0.5 * (lo + hi)) <= 0.25 * (hi - lo) + 1e-9
    X = x0[mid] - x0[mid].mean(0)
    basis = np.stack([np.ones(len(X)), X[:, 0], X[:, 1], X[:, 2], X[:, 0] * X[:, 2], X[:, 1] * X[:, 2]], 1)
    coef = np.linalg.lstsq(basis, u[mid, 2], rcond=None)[0]
    return M / coef[4]


def wave_modulus(model, params, nbrs, density):
    """rho c^2 of the lowest longitudinal mode of the free bar: the eigenvector of
    M^-1 K (dense K from jvp columns) most like u_z = cos(pi z / L); a chain of N layers
    of spacing d has omega = 2 (c / d) sin(pi / 2N)."""
    _, K, _ = stiffness_operator(model, params, nbrs)
    x0 = np.asarray(model.a["position"])
    n3 = x0.size
    eye = jnp.eye(n3).reshape(n3, *x0.shape)
    cols = jax.jit(jax.vmap(K))
    Kd = np.concatenate([np.asarray(cols(eye[k:k + 192])).reshape(-1, n3) for k in range(0, n3, 192)])
    Kd = 0.5 * (Kd + Kd.T)
    m = float(model.mass(params)[0])            # rho d^3, equal for every particle of the bar
    w2, V = np.linalg.eigh(Kd / m)
    z = x0[:, 2]
    N = len(np.unique(np.round(z, 6)))
    L = N * 1.0
    probe = np.zeros(x0.shape)
    probe[:, 2] = np.cos(np.pi * (z - z.min() + 0.5) / L)
    probe = probe.ravel() / np.linalg.norm(probe)
    k = int(np.argmax(np.abs(V.T @ probe)))
    omega = np.sqrt(max(w2[k], 0.0))
    c = omega / (2.0 * np.sin(np.pi / (2 * N)))
    return density * c ** 2, float(np.abs(V[:, k] @ probe))


def member_row(name, n, corrected):
    mat = read_material(HERE / f"{name}.toml", name)
    t = time.perf_counter()
    model, vc = specimen_model("cubic", n, mat, n_z=length(n), surface_correction=corrected)
    params = model.params()
    nb = specimen_neighbors(model)
    ax = jax.jit(lambda p: uniaxial(model, p, vc, nbrs=nb, margin=0.0))(params)
    EI = bending(model, params, nb)
    I = n ** 4 / 12.0
    I_lumped = n ** 2 * (n ** 2 - 1) / 12.0        # sum of x^2 over the n x n columns of area 1
    row = {"material": name, "n": n, "n_z": length(n), "particles": model.n, "corrected": corrected,
           "E_axial_rel": float(ax["E"]) / mat.young, "nu": float(ax["nu"]),
           "EI_rel": EI / (mat.young * I), "EI_rel_lumped_I": EI / (mat.young * I_lumped)}
    if n in WAVE_SIZES:
        Ew, overlap = wave_modulus(model, params, nb, mat.density)
        row.update(E_wave_rel=Ew / mat.young, wave_mode_overlap=overlap)
    row["seconds"] = time.perf_counter() - t
    print(json.dumps(row), flush=True)
    return row


def strength_row(n, corrected):
    """Tensile strength of a concrete bar n x n x 2n over its whole section (the
    sequentially linear test of jaxdem.calibration.specimen, glued end zones) against
    the calibrated f_t."""
    mat = read_material(HERE / "concrete.toml", "concrete")
    target = 2.7e6
    model, vc = specimen_model("cubic", n, mat, n_z=2 * n, surface_correction=corrected)
    s, _, rec = tension_to_failure(model, model.params(), vc, margin=0.0)
    row = {"material": "concrete", "n": n, "n_z": 2 * n, "corrected": corrected,
           "strength_rel": float(s) / target, "events": len(rec["events"]), "peak_event": rec["peak_event"]}
    print(json.dumps(row), flush=True)
    return row


def specimen_row(corrected):
    """The calibration specimen of concrete.toml (10 x 10 x 20, measured in the core
    the bond reach from the faces, as jaxdem.calibration.calibrate does): E, nu, f_t."""
    mat = read_material(HERE / "concrete.toml", "concrete")
    model, vc = specimen_model("cubic", 10, mat, n_z=20, surface_correction=corrected)
    nb = specimen_neighbors(model)
    core = jax.jit(lambda p: uniaxial(model, p, vc, nbrs=nb))(model.params())
    s, _, rec = tension_to_failure(model, model.params(), vc)
    row = {"corrected": corrected, "E_core": float(core["E"]), "nu_core": float(core["nu"]),
           "f_t_core": float(s), "events": len(rec["events"]), "peak": rec["peak_event"]}
    print(json.dumps(row), flush=True)
    return row


def beam_row(corrected, v0=4.0, t_end=0.005):
    """The beam-impact scene's first t_end (float32, as shipped): the first arrival (10 %
    of the peak) and the peak of the left support's vertical reaction after the impact,
    and the bonds broken at t_end."""
    import jaxdem as jd
    t_imp = 0.001 / v0                  # the hammer starts 1 mm above the beam
    sc = jd.load_scene("beam-impact", [f"hammer.velocity={v0}", f"run.t_end={t_end}",
                                       "run.frame_interval=0.00025", "run.reaction_interval=1e-5",
                                       f"run.surface_correction={'true' if corrected else 'false'}"])
    res = jd.simulate(sc)
    r = res.reactions["support_left"]
    t, fz = r["time"] - t_imp, np.abs(r["force"][:, 2])
    k = int(np.argmax(fz))
    row = {"corrected": corrected, "v0": v0, "t_end": t_end, "dt_limit": res.model.dt_info["limit"],
           "arrival_ms": 1e3 * float(t[np.argmax(fz > 0.1 * fz.max())]), "peak_kN": float(fz.max()) / 1e3,
           "peak_time_ms": 1e3 * float(t[k]), "broken_bonds": int((~res.frames["bond_intact"][-1]).sum())}
    print(json.dumps(row), flush=True)
    return row


def plot(rows):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for name, col in zip(MATERIALS, ("C0", "C1", "C2")):
        for corr, ls, lab in ((False, "o--", "off"), (True, "s-", "on")):
            r = [x for x in rows if x["material"] == name and x["corrected"] == corr]
            ax[0].plot([x["n"] for x in r], [x["E_axial_rel"] for x in r], ls, color=col,
                       label=f"{name}, correction {lab}")
            ax[1].plot([x["n"] for x in r], [x["EI_rel"] for x in r], ls, color=col,
                       label=f"{name}, correction {lab}")
    ns = np.array(SIZES, float)
    lumped, = ax[1].plot(ns, (ns ** 2 - 1) / ns ** 2, "k:", label="(n² − 1)/n²: the columns' second moment")
    for a, what in zip(ax, ("axial E / target E", "EI / (E (nd)⁴/12)")):
        a.axhspan(0.98, 1.02, color="0.9")
        a.axhline(1.0, color="k", lw=0.8)
        a.set(xlabel="particles across the section (n x n)", ylabel=what, xticks=list(SIZES))
    ax[0].set_title("axial modulus (static stretch)")
    ax[1].set_title("bending stiffness (pure bending)")
    ax[0].legend(fontsize=7)
    ax[1].legend(handles=[lumped], fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(HERE / "members.png", dpi=110)


def main():
    """Every (material, size, correction) not yet in members.json (``--redo``: all);
    the file is rewritten after each row, so an interrupted study continues."""
    out = HERE / "members.json"
    redo = "--redo" in sys.argv
    rows = json.loads(out.read_text())["rows"] if out.exists() and not redo else []
    done = {(r["material"], r["n"], r["corrected"]) for r in rows}
    key = lambda r: (MATERIALS.index(r["material"]), r["n"], r["corrected"])
    with jax.enable_x64(True):
        # the beam's material first, then the middle sizes of the others
        order = [("concrete", n) for n in SIZES] + [(m, n) for n in (4, 6, 8, 3, 12) for m in MATERIALS[1:]]
        for name, n in order:
            for corrected in (False, True):
                if (name, n, corrected) in done:
                    continue
                rows.append(member_row(name, n, corrected))
                rows.sort(key=key)
                out.write_text(json.dumps({"lattice": "cubic", "sizes": list(SIZES), "rows": rows},
                                          indent=1))
    doc = json.loads(out.read_text())
    strength = doc.get("strength", [])
    have = {(r["n"], r["corrected"]) for r in strength}
    with jax.enable_x64(True):
        for n in STRENGTH_SIZES:
            for corrected in (False, True):
                if (n, corrected) not in have:
                    strength.append(strength_row(n, corrected))
                    doc["strength"] = strength
                    out.write_text(json.dumps(doc, indent=1))
        for part, fn in (("specimen", specimen_row), ("beam", beam_row)):
            if part not in doc:
                doc[part] = [fn(False), fn(True)]
                out.write_text(json.dumps(doc, indent=1))
    plot(rows)


if __name__ == "__main__":
    main()
