"""The compiled model of a scene: parameters, state, forces and the leapfrog step.

:func:`build` turns a validated :class:`~jaxdem.scene.Scene` into a :class:`Model`:
the static structure (particles, the bond list, which boundaries exist and which
force terms the scene uses) plus the functions

    params = model.params()                 # pytree of arrays (differentiable)
    state = model.init_state(params)        # pytree: positions, velocities, bonds...
    state = model.run(params, state, n)     # n leapfrog steps, pure (jit/vmap/grad)

The step contains only the terms the scene uses: a scene without friction traces no
friction code, one without boundaries no boundary code, and so on.
"""
from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

import jax
import jax.numpy as jnp
from jax import lax

from . import contacts as C
from . import native as NV
from . import granular as G
from . import multibody as MB
from . import potential
from .boundaries import wall_coefficients, wall_forces, wall_geometry
from .bonds import break_bonds, find_bonds
from .potential import bar_strain
from .errors import PerformanceWarning, SceneError
from .neighbors import ContactList
from .scene import Box, Plane, Scene
from .extremes import check_scales, impact_limit
from .timestep import multibody_lambda, stable_dt


def _dataclass_pytree(cls):
    return jax.tree_util.register_dataclass(dataclass(cls))


@_dataclass_pytree
class Params:
    """Every continuous parameter of a run, as arrays: gradients and vmap reach them.

    Per material [M]: density, young (E), e_prime (E'), area_factor (a of bonds),
    area_exponent (p: bond area a (r_e / 2 rbar)^p A0), multibody_shear (g of the
    optional non-central term, :mod:`jaxdem.multibody`), damage_band (the smooth
    damage surrogate's strain band, a fraction of eps_c),
    contact_area_factor, tensile_strength (f_t), damping_ratio (lambda_d), friction
    (mu_d), viscosity_ratio (eta / critical), alpha (co-penetration fraction),
    tangential_stiffness (k_t / k_n), rolling_friction (mu_r), rolling_stiffness
    (k_r / k_n) (:mod:`jaxdem.granular`).
    Per boundary [B]: wall_young, wall_friction, wall_damping and wall_viscosity
    (negative: the particle material's value), wall_velocity [B, 3], wall_origin
    [B, 3] (plane point or box centre at t = 0), wall_shape [B, 3] (plane normal or box
    half size), wall_motion [B, 2] (start and end time of the motion). Global:
    gravity [3], global_damping, load_force [L, 3], dt.
    """

    density: Any
    young: Any
    e_prime: Any
    area_factor: Any
    area_exponent: Any
    multibody_shear: Any
    damage_band: Any
    contact_area_factor: Any
    tensile_strength: Any
    damping_ratio: Any
    friction: Any
    viscosity_ratio: Any
    alpha: Any
    tangential_stiffness: Any
    rolling_friction: Any
    rolling_stiffness: Any
    wall_young: Any
    wall_friction: Any
    wall_damping: Any
    wall_viscosity: Any
    wall_velocity: Any
    wall_origin: Any
    wall_shape: Any
    wall_motion: Any
    gravity: Any
    global_damping: Any
    load_force: Any
    dt: Any


@_dataclass_pytree
class State:
    """Dynamic state at step n: positions x_n = x0 + u (reference positions and the
    displacement since, kept apart so that in float32 the small differences that
    strain a stiff bond are not lost to the rounding of large coordinates),
    v = v_{n-1/2} (leapfrog, Eq. 11), time, bond status, cumulative energies [J] and
    the contact neighbour list.

    Optional (None unless the scene uses them, :mod:`jaxdem.granular`): the angular
    velocities omega = w_{n-1/2} [rad/s] (``run.rotations``); the tangential and the
    rolling spring displacements [m] of each contact-list slot (``contact_tangential``,
    ``contact_rolling``, (capacity, 3), carried to a rebuilt list by particle pair)
    and of each particle at each boundary (``wall_tangential``, ``wall_rolling``,
    (B, N, 3)); ``contact_bond``, the bond of each slot (-1: none), where intact
    bonds are taken out of the contact list.

    ``topology`` (:meth:`Model.topology`): the scene's per-particle and per-bond arrays
    that the step reads and never changes (materials, radii, volumes, bond pairs, ...).
    The state carries them so that a compiled run takes them as arguments; read as
    the model's NumPy arrays they were compiled in as constants, which made the
    compile time and memory grow with N (docs/performance.md, step 14). None: the
    step reads the model's arrays (as constants)."""

    x0: Any
    u: Any
    v: Any
    t: Any
    step: Any
    intact: Any
    dissipated: Any
    boundary_work: Any
    external_work: Any
    fracture: Any
    nbrs: Any
    omega: Any = None
    contact_tangential: Any = None
    contact_rolling: Any = None
    wall_tangential: Any = None
    wall_rolling: Any = None
    contact_bond: Any = None
    topology: Any = None

    @property
    def x(self):
        """Positions x_n = x0 + u."""
        return self.x0 + self.u


@dataclass(frozen=True)
class Features:
    """Which force terms the compiled step contains."""

    bonds: bool
    multibody: bool
    damage_band: bool
    contacts: bool
    pair_damping: bool
    pair_friction: bool
    wall_damping: tuple
    wall_friction: tuple
    gravity: bool
    loads: bool
    global_damping: bool
    history: bool = False
    rotations: bool = False
    rolling: bool = False

    @property
    def granular_terms(self) -> bool:
        """The step carries the optional granular terms (jaxdem.granular)."""
        return self.history or self.rotations

    @property
    def exclusive(self) -> bool:
        """Intact bonds are taken out of the contact list: each list slot knows its
        bond (looked up when the list is rebuilt) and is masked while the bond holds.
        (Before, the contact law was computed on every bond and subtracted, a second
        pair kernel on each bond: docs/performance.md.) Needed too once contacts carry
        history or torques."""
        return self.bonds and self.contacts

    @property
    def slots(self) -> bool:
        """The state carries per-slot arrays of the contact list."""
        return self.contacts and ((self.history and self.pair_friction) or self.rolling
                                  or self.exclusive)


class Model:
    """A scene compiled to arrays and pure functions. Build with :func:`build`."""

    def __init__(self, scene: Scene, arrays: dict, features: Features, contact_list, dt_info, dt):
        self.scene = scene
        self.a = arrays
        self.features = features
        self.contact_list = contact_list
        self.dt_info = dt_info
        self.dt = float(dt)
        self.n = len(arrays["radius"])
        self.n_bonds = len(arrays["pairs"])
        self.boundary_kinds = tuple(b.kind for b in scene.boundaries)
        self.boundary_names = tuple(b.name for b in scene.boundaries)
        self.precision = scene.run.precision
        # one material and one particle size: the contact kernel's coefficients are
        # scalars (the material's index), else None (static, decides what compiles)
        mat, rad, vol = arrays["material"], arrays["radius"], arrays["volume"]
        same = self.n > 0 and np.all(mat == mat[0]) and np.all(rad == rad[0]) and np.all(vol == vol[0])
        self.uniform = int(mat[0]) if same else None
        # the fused CPU pair kernels (jaxdem.native) for the terms they cover; the
        # pure-JAX path stays for autodiff (their jvp rule), stress and the rest
        self.native = NV.available()

    # ---------------------------------------------------------------- set-up
    @property
    def dtype(self):
        return jnp.float64 if self.precision == "float64" else jnp.float32

    def _check_precision(self):
        if self.precision == "float64" and not jax.config.jax_enable_x64:
            raise SceneError("run.precision", "float64",
                             "to run inside `with jax.enable_x64(True):` (jaxdem.simulate does this)")

    def params(self) -> Params:
        """The scene's parameters as a pytree of arrays."""
        self._check_precision()
        f = lambda v: jnp.asarray(np.asarray(v, np.float64), self.dtype)
        return Params(**{k: f(v) for k, v in self.a["params"].items()})

    def init_state(self, params: Params, nbrs=None, *, position=None, velocity=None,
                   omega=None, neighbor_capacity: int | None = None) -> State:
        """State at step 0: x_0 and v_{-1/2} = v_0 - dt/2 F_0 / m (leapfrog start).

        ``position`` / ``velocity`` / ``omega`` (N, 3) replace the scene's initial values (the bond
        list stays the one made from the scene's configuration); ``nbrs`` reuses an
        allocated neighbour list, which makes this function traceable;
        ``neighbor_capacity`` sets the room (pairs) of a newly allocated one."""
        self._check_precision()
        x = jnp.asarray(self.a["position"] if position is None else position, self.dtype)
        v0 = jnp.asarray(self.a["velocity"] if velocity is None else velocity, self.dtype)
        if nbrs is None:
            nbrs = self.contact_list.allocate(x, capacity=neighbor_capacity) \
                if self.features.contacts else None
        zero = jnp.zeros((), self.dtype)
        ft = self.features
        gran = {}
        z3 = lambda *s: jnp.zeros(s + (3,), self.dtype)
        B = len(self.boundary_kinds)
        if ft.rotations:
            gran["omega"] = jnp.asarray(self.a["angular_velocity"], self.dtype) if omega is None \
                else jnp.asarray(omega, self.dtype)
        if ft.history and B:
            gran["wall_tangential"] = z3(B, self.n)
        if ft.rolling and B:
            gran["wall_rolling"] = z3(B, self.n)
        if ft.slots:
            cap = nbrs.idx.shape[1]
            if ft.history and ft.pair_friction:
                gran["contact_tangential"] = z3(cap)
            if ft.rolling:
                gran["contact_rolling"] = z3(cap)
            if ft.exclusive:
                gran["contact_bond"] = self.slot_bonds(nbrs.idx)
        st = State(x0=x, u=jnp.zeros_like(x), v=v0, t=zero, step=jnp.zeros((), jnp.int32),
                   intact=jnp.ones(self.n_bonds, bool), dissipated=zero, boundary_work=zero,
                   external_work=zero, fracture=zero, nbrs=nbrs, topology=self.topology(), **gran)
        return _start_jit(self, params, st)

    def topology(self) -> dict:
        """The scene's arrays that the step reads and never changes, as JAX arrays
        (:attr:`State.topology`): material index, radius and volume of every particle,
        the body of each particle (scenes with loads) and, with bonds, the bond pairs,
        their material pairs, their host-side rest lengths and the initial positions
        they were found at."""
        a, dt_ = self.a, self.dtype
        t = {"material": jnp.asarray(a["material"]), "radius": jnp.asarray(a["radius"], dt_),
             "volume": jnp.asarray(a["volume"], dt_)}
        if self.features.loads:
            t["body"] = jnp.asarray(a["body"])
        if self.features.bonds:
            t.update(pairs=jnp.asarray(a["pairs"]), r_e=jnp.asarray(a["r_e"], dt_),
                     position=jnp.asarray(a["position"], dt_), bond_type=jnp.asarray(a["bond_type"]))
        return t

    def _arrays(self, state) -> dict:
        """The topology arrays of ``state`` where it carries them, else the model's."""
        t = getattr(state, "topology", None)
        return self.a if t is None else {**self.a, **t}

    # ---------------------------------------------------------------- physics
    def derived(self, params: Params, state: State | None = None) -> dict:
        """Per-particle and per-bond quantities that follow from the parameters, from
        the topology ``state`` carries (:attr:`State.topology`; without a state, or
        one without it, from the model's arrays, which a compiled function then holds
        as constants)."""
        a, dt_ = self._arrays(state), self.dtype
        mat = jnp.asarray(a["material"])
        R = jnp.asarray(a["radius"], dt_)
        vol = jnp.asarray(a["volume"], dt_)
        mass = params.density[mat] * vol
        d = {"mass": mass, "inv_mass": 1.0 / mass, "radius": R, "material": mat, "volume": vol}
        ep = params.e_prime
        d["mix"] = {
            "e": potential.series_modulus(ep[:, None], ep[None, :]),
            "ac": 0.5 * (params.contact_area_factor[:, None] + params.contact_area_factor[None, :]),
            "alpha": 0.5 * (params.alpha[:, None] + params.alpha[None, :]),
            "lam": 0.5 * (params.damping_ratio[:, None] + params.damping_ratio[None, :]),
            "mu": jnp.minimum(params.friction[:, None], params.friction[None, :]),
            "zt": 0.5 * (params.viscosity_ratio[:, None] + params.viscosity_ratio[None, :]),
        }
        ft = self.features
        if ft.history:
            kt = params.tangential_stiffness
            d["mix"]["kt"] = 0.5 * (kt[:, None] + kt[None, :])
        if ft.rolling:
            kr, mr = params.rolling_stiffness, params.rolling_friction
            d["mix"]["kr"] = 0.5 * (kr[:, None] + kr[None, :])
            d["mix"]["mur"] = jnp.minimum(mr[:, None], mr[None, :])
        if ft.rotations:   # a solid sphere of the particle's mass: I = 2/5 m R^2
            d["inv_inertia"] = 1.0 / (0.4 * mass * R * R)
        f_load = jnp.zeros((self.n, 3), dt_)
        if self.features.loads:
            lb = jnp.asarray(a["load_body"])
            body = jnp.asarray(a["body"])
            member = body[None, :] == lb[:, None]  # [L, N]
            share = jnp.where(member, mass[None, :], 0.0)
            share = share / jnp.sum(share, axis=1, keepdims=True)
            f_load = jnp.einsum("ln,lk->nk", share, params.load_force)
        d["f_load"] = f_load
        d["f_ext"] = f_load + mass[:, None] * params.gravity if self.features.gravity else f_load
        if self.features.bonds:
            p = jnp.asarray(a["pairs"])
            i, j = p[:, 0], p[:, 1]
            # per bond: one row gather per bond end and one row of a material-pair table
            # (XLA's CPU gathers cost ~3 ns an element; 22 scalar gathers made this
            # 72 ns a bond, 0.1 s for 1.5M bonds in every call of run: step 17)
            rows = jnp.stack([R, mass], axis=1)
            ri, rj = rows[i], rows[j]
            Ri, Rj, m_i, m_j = ri[:, 0], rj[:, 0], ri[:, 1], rj[:, 1]
            both = lambda f, q: f(q[:, None], q[None, :])
            M = len(params.density)
            table = jnp.stack([both(jnp.minimum, params.area_factor),
                               both(lambda x, y: 0.5 * (x + y), params.area_exponent),
                               both(jnp.minimum, params.tensile_strength / params.young),
                               d["mix"]["e"], d["mix"]["alpha"], d["mix"]["lam"],
                               both(jnp.maximum, params.damage_band)]).reshape(7, M * M)
            bt = jnp.asarray(a["bond_type"])   # material pair m_i M + m_j
            tb = [col[bt] for col in table]    # 1-D gathers: 2x faster than one of rows
            a0 = potential.reference_area(2 * Ri, 2 * Rj)
            # bond-area shape (docs/calibration.md): a (r_e / 2 rbar)^p; p = 0 gives 1 exactly
            af = tb[0] * (jnp.asarray(a["r_e"], dt_) / (Ri + Rj)) ** tb[1]
            m_eff = m_i * m_j / (m_i + m_j)
            eps_c = tb[2]
            # r_e in the working precision, from the same arithmetic as the step's
            # x_i - x_j: a bond of the initial configuration carries exactly no force
            x0 = jnp.asarray(a["position"], dt_)
            dx0 = _rel(x0, jnp.zeros_like(x0), i, j)
            r_e = jnp.sqrt(C.dot3(dx0, dx0))
            if self.features.multibody:
                vol = 4.0 / 3.0 * jnp.pi * R ** 3   # the sphere's volume, whatever the mass model
                shear = params.multibody_shear[mat] * ep[mat]
                d["multibody"] = {"dX": dx0, **MB.setup(dx0, i, j, self.n, vol, shear, R, mat,
                                                         len(self.scene.materials))}
            d["bond"] = {"pairs": p, "i": i, "j": j, "r_e": r_e,
                         "rbar": 0.5 * (Ri + Rj),
                         "ae": af * a0 * tb[3],
                         "alpha": tb[4],
                         "c": 2 * tb[5] * jnp.sqrt(m_eff),
                         "eps_c": eps_c,
                         "band": tb[6]}
            if self.native:   # the dashpot coefficient of the fused bond kernel, once per run
                b = d["bond"]
                b["kd"] = NV.bond_constants(b["r_e"], b["ae"], b["c"])
        return d

    def _contact_terms(self, d, x, u, v, i, j, mask, g=None, dt=None):
        """Contact force, energy and dissipation for pair lists (i, j), and with the
        granular terms (``g``: omega and the slots' spring displacements) a dict of
        torques on i and j, new spring displacements and their stored energy.

        The pair kernel gathers one packed (N, 9) block [x0, u, v] per side (one
        gather instead of six). A scene whose particles share one material and one
        size (``self.uniform``, known at build time) uses scalar pair coefficients and
        gathers nothing else; otherwise (R, m) is gathered packed and the mixed
        coefficients by pair type. Same arithmetic as :func:`_rel` for x_i - x_j."""
        mix, ft = d["mix"], self.features
        dx, dv = _pair_vectors(x, u, v, i, j)
        if self.uniform is not None:
            m0 = self.uniform
            R, mass = d["radius"][0], d["mass"][0]
            rbar, a0, m_eff = R, potential.reference_area(2 * R, 2 * R), 0.5 * mass
            c = {k: t[m0, m0] for k, t in mix.items()}
            Ri = Rj = R
        else:
            pm = jnp.stack([d["radius"], d["mass"]], axis=1)
            pi, pj = pm[i], pm[j]
            rbar = 0.5 * (pi[:, 0] + pj[:, 0])
            a0 = potential.reference_area(2 * pi[:, 0], 2 * pj[:, 0])
            m_eff = pi[:, 1] * pj[:, 1] / (pi[:, 1] + pj[:, 1])
            Ri, Rj = pi[:, 0], pj[:, 0]
            nm = mix["e"].shape[0]
            mat = d["material"]
            t = mat[i] * nm + mat[j]
            keys = tuple(mix)
            tab = jnp.stack([mix[k].reshape(-1) for k in keys], axis=1)[t]
            c = {k: tab[:, n] for n, k in enumerate(keys)}
        sm = jnp.sqrt(m_eff)
        ae = c["ac"] * a0 * c["e"]
        if g is None:
            return C.contact_pairs(dx, dv, rbar, ae, c["alpha"], 2 * c["lam"] * sm,
                                   2 * c["zt"] * sm, c["mu"], mask,
                                   damping=ft.pair_damping, friction=ft.pair_friction)
        hist = ft.history and ft.pair_friction
        r, ok = C.safe_norm(dx, mask)
        nrm = dx / jnp.where(ok, r, 1.0)[..., None]
        if ft.rotations:   # the slip of the contact points (jaxdem.granular)
            wi, wj = g["omega"][i], g["omega"][j]
            dv = G.slip_velocity(dv, nrm, wi, wj, Ri, Rj)
        f, e, fd = C.contact_pairs(dx, dv, rbar, ae, c["alpha"], 2 * c["lam"] * sm,
                                   2 * c["zt"] * sm, c["mu"], mask,
                                   damping=ft.pair_damping, friction=ft.pair_friction and not hist)
        out = {"spring_energy": jnp.zeros((), dx.dtype)}
        active = ok & (r < 2.0 * rbar)
        kn = ae / (2.0 * rbar)
        p = C.dot3(f, nrm)      # the normal force (>= 0): the Coulomb limit's |F_n|
        if hist:
            with jax.named_scope("tangential_history"):
                kt = c["kt"] * kn
                ftan, s_t, es = G.spring_slider(g["ct"], nrm, G.tangential(dv, nrm), dt, kt,
                                                2 * c["lam"] * jnp.sqrt(m_eff * kt), c["mu"] * p, active)
                f, fd = f + ftan, fd + ftan
                out["ct"] = s_t
                out["spring_energy"] += jnp.sum(es)
        if ft.rotations:
            ti, tj = G.contact_torques(f, nrm, Ri, Rj)
            if ft.rolling:
                with jax.named_scope("rolling_resistance"):
                    reff = Ri * Rj / (Ri + Rj)
                    kr = c["kr"] * kn
                    vr = G._col(reff) * G.cross(wi - wj, nrm)
                    fr, s_r, er = G.spring_slider(g["cr"], nrm, vr, dt, kr,
                                                  2 * c["lam"] * jnp.sqrt(m_eff * kr), c["mur"] * p, active)
                    couple = G._col(reff) * G.cross(nrm, fr)
                    ti, tj = ti + couple, tj - couple
                    out["cr"] = s_r
                    out["spring_energy"] += jnp.sum(er)
            out["ti"], out["tj"] = ti, tj
        return f, e, fd, out

    def forces(self, params: Params, d: dict, x, v, t, intact, nbrs, *, stress: bool = False, u=None,
               granular: dict | None = None, fracture_test: bool = False):
        """Total force on every particle (Eq. 10: F_i + F_d + F_e + F_b) and what the
        runner records: elastic energy, boundary reactions, the dissipative part of
        the force (dashpots, Eq. 5, global damping) and the rate of work of the
        boundaries. ``v`` is v_{n-1/2}; positions are ``x + u`` (``u`` defaults to 0; the
        step passes the reference positions and the displacement, see
        :class:`State`). With ``stress`` aux also holds the virial
        sum W_i = -sum_j f_ij (x) r_ij / 2 - sum_walls f_iw (x) r_iw [N m] of
        :func:`jaxdem.stress.particle_stress` (Eq. 9).

        ``granular`` holds what the optional granular terms read (:mod:`jaxdem.granular`):
        omega (w_{n-1/2}), the spring displacements of the last step (ct, cr of the
        list's slots, wt, wr [B, N, 3] of the boundaries) and ``bond`` (the bond of
        each slot); missing entries are zero (no spin, fresh contacts). aux then holds
        the torques, the new spring displacements and their stored energy (in
        ``elastic``; the runner books the rest of their work as dissipation).

        With ``fracture_test`` (the fused bond kernel, :meth:`fused_fracture`)
        ``intact`` is the status before the fracture test at x, which the kernel makes;
        aux["intact"] is the status after it, the one every force used."""
        n, ft = self.n, self.features
        u = jnp.zeros_like(x) if u is None else u
        gr = self._granular_inputs(x, nbrs, granular, d)
        torque = jnp.zeros_like(x) if ft.rotations else None
        spring = jnp.zeros((), x.dtype)
        F = d["f_ext"]
        F_diss = jnp.zeros_like(x)
        W = jnp.zeros((n, 3, 3), x.dtype) if stress else None
        elastic = jnp.zeros((), x.dtype)
        aux = {}
        scatter = lambda F, i, j, f: F.at[i].add(f, mode="drop").at[j].add(-f, mode="drop")

        def virial(W, i, j, f, dx):
            w = -0.5 * f[:, :, None] * dx[:, None, :]
            return W.at[i].add(w, mode="drop").at[j].add(w, mode="drop")
        dissipative = ft.pair_damping or ft.pair_friction
        native_bonds = self.fused_fracture(stress)
        native_contacts = self.native and not (ft.granular_terms or stress)
        if native_bonds:   # first: the contacts' mask needs the bonds after the test
            with jax.named_scope("bond_forces"):
                b = d["bond"]
                flags = NV.DAMPING * ft.pair_damping + NV.FRACTURE * fracture_test
                d0 = b.get("d0", jnp.zeros((3, 0), x.dtype))
                with NV.scopes(pair_damping=ft.pair_damping):
                    Fb, Fdb, eb, on, broken = NV.bonds(flags, x, u, v, b["i"], b["j"], b["r_e"],
                                                       b["rbar"], b["ae"], b["alpha"], b["c"], intact,
                                                       b["eps_c"], b["kd"], d0)
                F, F_diss, elastic = F + Fb, F_diss + Fdb, elastic + eb
                if fracture_test:
                    intact = on
                    aux["n_broken"] = broken
                aux["intact"] = intact
        if ft.contacts:
            with jax.named_scope("contact_forces"):
                i, j = nbrs.idx[0], nbrs.idx[1]
                mask = i < n
                if ft.exclusive:   # an intact bond replaces the contact of its pair
                    sb = gr["bond"]
                    mask = mask & ~((sb >= 0) & intact[jnp.maximum(sb, 0)])
                ic, jc = jnp.where(mask, i, 0), jnp.where(mask, j, 0)
                if native_contacts:
                    Fc, Fdc, e = self._native_contacts(d, x, u, v, nbrs.idx, intact, gr)
                    F, F_diss, elastic = F + Fc, F_diss + Fdc, elastic + e
                elif not ft.granular_terms:
                    f, e, fd = self._contact_terms(d, x, u, v, ic, jc, mask)
                else:
                    f, e, fd, go = self._contact_terms(d, x, u, v, ic, jc, mask, gr, params.dt)
                    spring += go["spring_energy"]
                    aux.update({k: go[k] for k in ("ct", "cr") if k in go})
                    if ft.rotations:
                        iw, jw = jnp.where(mask, i, n), jnp.where(mask, j, n)
                        torque = torque.at[iw].add(go["ti"], mode="drop").at[jw].add(go["tj"], mode="drop")
                if not native_contacts:
                    if stress:
                        W = virial(W, jnp.where(mask, i, n), jnp.where(mask, j, n), f, _rel(x, u, ic, jc))
                    i, j = jnp.where(mask, i, n), jnp.where(mask, j, n)
                    F = scatter(F, i, j, f)
                    if dissipative:
                        F_diss = scatter(F_diss, i, j, fd)
                    elastic += jnp.sum(e)
        if ft.bonds and (ft.multibody or not native_bonds):
            with jax.named_scope("bond_forces"):
                b = d["bond"]
                i, j = b["i"], b["j"]
                w = intact.astype(x.dtype)   # (an intact bond's contact slot is masked above)
                if native_bonds:   # done above
                    if ft.multibody:
                        dx = _rel(x, u, i, j)
                else:
                    on = jnp.ones(i.shape, bool)
                    dx, dv = _pair_vectors(x, u, v, i, j)
                    soft = (b["eps_c"], b["band"]) if ft.damage_band else None
                    f, e, fd = C.bond_pairs(dx, dv, b["r_e"], b["rbar"], b["ae"],
                                            b["alpha"], b["c"], on, damping=ft.pair_damping, soft=soft)
                    F = scatter(F, i, j, f * w[:, None])
                    if stress:
                        W = virial(W, i, j, f * w[:, None], dx)
                    if dissipative:
                        F_diss = scatter(F_diss, i, j, fd * w[:, None])
                    elastic += jnp.sum(e * w)
                if ft.multibody:
                    with jax.named_scope("multibody"):
                        fm, wm = MB.terms(dx, d["multibody"]["dX"], i, j, w, d["multibody"], n)
                        F = scatter(F, i, j, fm)
                        if stress:
                            W = virial(W, i, j, fm, dx)
                        elastic += jnp.sum(wm)
                        aux["multibody_force"] = fm
                        aux["multibody_energy"] = jnp.sum(wm)
        reactions = []
        p_bound = jnp.zeros((), x.dtype)
        p_wall_diss = jnp.zeros((), x.dtype)
        native_walls = native_contacts and bool(self.boundary_kinds)
        if native_walls:   # every boundary in one pass of the fused kernel
            Fw, Fdw, reactions, sc = self._native_walls(params, d, x, u, v, t)
            F, F_diss, elastic = F + Fw, F_diss + Fdw, elastic + sc[0]
            p_bound, p_wall_diss = sc[1], sc[2]
        for b, kind in enumerate(() if native_walls else self.boundary_kinds):
            with jax.named_scope(f"boundary_{self.boundary_names[b]}"):
                fw, ew, fdw, arm, gw = self._wall(params, d, x, u, v, t, b, kind,
                                                  gr if ft.granular_terms else None)
                F = F + fw
                if gw:
                    spring += gw["spring_energy"]
                    if ft.rotations:
                        torque = torque + gw["torque"]
                    for k in ("wt", "wr"):
                        if k in gw:
                            aux.setdefault(k, []).append(gw[k])
                if stress:
                    W = W - fw[:, :, None] * arm[:, None, :]
                F_diss = F_diss + fdw
                reactions.append(-jnp.sum(fw, axis=0))
                elastic += jnp.sum(ew)
                # work rate of the moving boundary on the particles; its dissipative
                # forces dissipate on the velocity relative to it, v_i - V_b
                vel_b = self.wall_kinematics(params, b, t)[0]
                p_bound += jnp.sum(fw * vel_b)
                p_wall_diss += jnp.sum(fdw * vel_b)
        if ft.global_damping:
            with jax.named_scope("global_damping"):
                fg = -params.global_damping * d["mass"][:, None] * v
                F = F + fg
                F_diss = F_diss + fg
        for k in ("wt", "wr"):
            if k in aux:
                aux[k] = jnp.stack(aux[k])
        if ft.rotations:
            aux["torque"] = torque
        aux["spring_energy"] = spring
        elastic += spring
        aux["elastic"] = elastic
        if stress:
            aux["virial"] = W
        aux["f_diss"] = F_diss
        aux["p_boundary"] = p_bound
        aux["p_wall_diss"] = p_wall_diss
        aux["reaction"] = jnp.stack(reactions) if len(reactions) else jnp.zeros((0, 3), x.dtype)
        return F, aux

    def _native_contacts(self, d, x, u, v, idx, intact, gr):
        """The contact block by the fused kernel (:func:`jaxdem.native.contacts`):
        (force, its dissipative part, elastic energy)."""
        ft, mix = self.features, d["mix"]
        flags = NV.DAMPING * ft.pair_damping + NV.FRICTION * ft.pair_friction
        tables = jnp.stack([mix[k].reshape(-1) for k in ("e", "ac", "alpha", "lam", "zt", "mu")])
        if ft.exclusive:
            flags += NV.EXCLUSIVE
            slot, on = gr["bond"], intact
        else:
            slot, on = jnp.zeros((0,), jnp.int32), jnp.zeros((0,), bool)
        with NV.scopes(pair_damping=ft.pair_damping, friction_eq5=ft.pair_friction):
            return NV.contacts(flags, x, u, v, idx, d["radius"], d["mass"], d["material"], tables,
                               slot, on)

    def _native_walls(self, params, d, x, u, v, t):
        """All boundaries by the fused kernel (:func:`jaxdem.native.walls`): force,
        dissipative part, reactions [B, 3] and (energy, boundary power, its dissipative
        part)."""
        ft = self.features
        # the motion of every boundary at once: a few ops per step whatever their number
        vel, shift = self._wall_motion(params, slice(None), t)
        plane = np.array([k == "plane" for k in self.boundary_kinds])[:, None]
        shape = params.wall_shape
        shape = jnp.where(plane, shape / jnp.linalg.norm(shape, axis=1, keepdims=True), shape)
        wp = jnp.concatenate([params.wall_origin, shift, shape, vel, jnp.stack(
            [params.wall_young, params.wall_damping, params.wall_viscosity, params.wall_friction], 1)], 1)
        mp = jnp.stack([params.e_prime, params.contact_area_factor, params.alpha, params.damping_ratio,
                        params.viscosity_ratio])
        cfg = tuple((kind, bool(ft.wall_damping[b]), bool(ft.wall_friction[b]))
                    for b, kind in enumerate(self.boundary_kinds))
        with NV.scopes(**{f"boundary_{name}": True for name in self.boundary_names}):
            return NV.walls(cfg, x, u, v, d["radius"], d["mass"], d["material"], mp, wp)

    def wall_kinematics(self, params: Params, b: int, t):
        """Velocity and reference point of boundary b at time t: it moves with
        wall_velocity while wall_motion[0] <= t < wall_motion[1]."""
        vel, shift = self._wall_motion(params, b, t)
        return vel, params.wall_origin[b] + shift

    def _wall_motion(self, params, b, t):
        """(velocity, displacement) of boundary b at time t ([3] each; b a slice: [B, 3])."""
        t0, t1 = params.wall_motion[b, 0], params.wall_motion[b, 1]
        moving = (t >= t0) & (t < t1)
        vel = jnp.where(moving[..., None], params.wall_velocity[b], 0.0)
        return vel, params.wall_velocity[b] * (jnp.clip(t, t0, t1) - t0)[..., None]

    def _granular_inputs(self, x, nbrs, granular, d):
        """What the granular terms read, zeros where ``granular`` does not give it
        (None when the scene uses none of them)."""
        ft = self.features
        if not (ft.granular_terms or ft.exclusive):
            return None
        g = dict(granular or {})
        z3 = lambda *s: jnp.zeros(s + (3,), x.dtype)
        B = len(self.boundary_kinds)
        cap = nbrs.idx.shape[1] if ft.contacts else 0
        if ft.rotations and g.get("omega") is None:
            g["omega"] = z3(self.n)
        if ft.history:
            if ft.contacts and ft.pair_friction and g.get("ct") is None:
                g["ct"] = z3(cap)
            if g.get("wt") is None:
                g["wt"] = z3(B, self.n)
        if ft.rolling:
            if ft.contacts and g.get("cr") is None:
                g["cr"] = z3(cap)
            if g.get("wr") is None:
                g["wr"] = z3(B, self.n)
        if ft.exclusive and g.get("bond") is None:
            g["bond"] = self.slot_bonds(nbrs.idx, d["bond"]["pairs"])
        return g

    def slot_bonds(self, idx, pairs=None):
        """The bond of each contact-list slot (pairs (2, capacity)), -1 where none.
        ``pairs``: the bond pairs (n_b, 2) (the state's topology, ``d["bond"]``);
        default the model's."""
        p = jnp.asarray(self.a["pairs"] if pairs is None else pairs).astype(idx.dtype)
        return G.lookup_pairs(p[:, 0], p[:, 1], idx[0], idx[1])   # sorted by (i, j), i < j

    def _wall(self, params, d, x, u, v, t, b, kind, gr=None):
        mat, R, mass = d["material"], d["radius"], d["mass"]
        vel, shift = self._wall_motion(params, b, t)
        rel = (x - params.wall_origin[b]) + (u - shift)   # centre relative to the boundary
        h, nrm = wall_geometry(kind, rel, params.wall_shape[b])
        ae, lam, zt = wall_coefficients(params.e_prime[mat], params.contact_area_factor[mat],
                                        params.damping_ratio[mat], params.viscosity_ratio[mat], R,
                                        params.wall_young[b], params.wall_damping[b],
                                        params.wall_viscosity[b])
        sm = jnp.sqrt(mass)
        ft = self.features
        dv = v - vel
        if gr is None:
            f, e, fd = wall_forces(h, nrm, dv, R, ae, params.alpha[mat], 2 * lam * sm, 2 * zt * sm,
                                   params.wall_friction[b], damping=ft.wall_damping[b],
                                   friction=ft.wall_friction[b])
            return f, e, fd, h[:, None] * nrm, None
        # the granular terms (jaxdem.granular): slip of the contact point, tangential
        # history, torques and rolling resistance at the wall
        hist = ft.history and ft.wall_friction[b]
        if ft.rotations:
            dv = G.wall_slip_velocity(dv, nrm, gr["omega"], R)
        f, e, fd = wall_forces(h, nrm, dv, R, ae, params.alpha[mat], 2 * lam * sm, 2 * zt * sm,
                               params.wall_friction[b], damping=ft.wall_damping[b],
                               friction=ft.wall_friction[b] and not hist)
        out = {"spring_energy": jnp.zeros((), x.dtype)}
        active = h < R
        kn = ae / R
        p = C.dot3(f, nrm)
        if ft.history:
            out["wt"] = jnp.zeros_like(x)
        if hist:
            with jax.named_scope("tangential_history"):
                kt = params.tangential_stiffness[mat] * kn
                ftan, s_t, es = G.spring_slider(gr["wt"][b], nrm, G.tangential(dv, nrm), params.dt, kt,
                                                2 * lam * jnp.sqrt(mass * kt), params.wall_friction[b] * p,
                                                active)
                f, fd = f + ftan, fd + ftan
                out["wt"] = s_t
                out["spring_energy"] += jnp.sum(es)
        if ft.rotations:
            out["torque"] = G.contact_torques(f, nrm, R, R)[0]
        if ft.rolling:
            with jax.named_scope("rolling_resistance"):
                kr = params.rolling_stiffness[mat] * kn
                vr = G._col(R) * G.cross(gr["omega"], nrm)
                fr, s_r, er = G.spring_slider(gr["wr"][b], nrm, vr, params.dt, kr,
                                              2 * lam * jnp.sqrt(mass * kr),
                                              params.rolling_friction[mat] * p, active)
                out["torque"] = out["torque"] + G._col(R) * G.cross(nrm, fr)
                out["wr"] = s_r
                out["spring_energy"] += jnp.sum(er)
        return f, e, fd, h[:, None] * nrm, out

    # ---------------------------------------------------------------- stepping
    def step(self, params: Params, d: dict, st: State, *, stress: bool = False):
        """One leapfrog step (Eq. 11) from x_n, v_{n-1/2}:
        F_n = F(x_n, v_{n-1/2}); v_{n+1/2} = v_{n-1/2} + dt F_n / m; x_{n+1} = x_n + dt v_{n+1/2}.
        Bonds whose strain reached eps_c at x_n break before F_n is computed.

        Work of the non-conservative forces is booked so that the leapfrog kinetic
        energy of :meth:`observe` balances it exactly: that energy changes from step
        n-1 to n by dt (F_{n-1} + F_n) . v_{n-1/2} / 2, so step n adds dt F_n . v_n
        (v_n the mean of the half-step velocities) and observe() adds the half step
        dt F_n . v_{n-1/2} / 2 that closes the sum. Returns (new state, aux) with the
        reactions, elastic energy and these "left" work rates in aux."""
        dt = params.dt
        ft = self.features
        nbrs, rebuilt = self.contact_list.update(st.x, st.nbrs, flag=True) if ft.contacts else (None, None)
        slots = self._slot_arrays(st)
        if slots:   # a rebuilt list: the slots' springs follow their particle pairs
            pairs = d["bond"]["pairs"] if ft.bonds else None
            slots = lax.cond(rebuilt, lambda s: self._carry_slots(st.nbrs.idx, nbrs.idx, s, pairs),
                             lambda s: s, slots)
        granular = None
        if ft.granular_terms:
            granular = {"omega": st.omega, "wt": st.wall_tangential, "wr": st.wall_rolling,
                        "ct": slots.get("contact_tangential"), "cr": slots.get("contact_rolling"),
                        "bond": slots.get("contact_bond")}
        elif ft.exclusive:
            granular = {"bond": slots.get("contact_bond")}
        intact, fracture = st.intact, st.fracture
        fused = self.fused_fracture(stress)
        r = None
        if self.features.bonds and not fused:
            b = d["bond"]
            dx = _pair_vectors(st.x0, st.u, st.v, b["i"], b["j"])[0]   # shared with forces()
            r = jnp.sqrt(C.dot3(dx, dx))
            intact = break_bonds(st.intact, bar_strain(r, b["r_e"]), b["eps_c"])
        F, aux = self.forces(params, d, st.x0, st.v, st.t, intact, nbrs, u=st.u, stress=stress,
                             granular=granular, fracture_test=fused)
        if fused:
            intact = aux["intact"]
        if self.features.bonds:
            fracture = fracture + self._released(params, d, st, intact, r, aux.get("n_broken"))
        if self.features.multibody:
            dx = _rel(st.x0, st.u, d["bond"]["i"], d["bond"]["j"])
            fracture = fracture + self._released_multibody(params, d, st, intact, dx, aux)
        v_half = st.v + dt * F * d["inv_mass"][:, None]
        v_mid = 0.5 * (st.v + v_half)
        w_half = w_mid = None
        if ft.rotations:   # Eq. 11 for the spins: w_{n+1/2} = w_{n-1/2} + dt T_n / I
            w_half = st.omega + dt * aux["torque"] * d["inv_inertia"][:, None]
            w_mid = 0.5 * (st.omega + w_half)
        full = self._work_rates(d, aux, v_mid, w_mid)
        aux["left_rates"] = self._work_rates(d, aux, st.v, st.omega)
        aux["v_half"], aux["intact"], aux["fracture"] = v_half, intact, fracture
        aux["w_half"] = w_half
        if "contact_tangential" in slots:
            slots["contact_tangential"] = aux["ct"]
        if "contact_rolling" in slots:
            slots["contact_rolling"] = aux["cr"]
        new = State(x0=st.x0, u=st.u + dt * v_half, v=v_half, t=(st.step + 1) * dt,
                    step=st.step + 1, intact=intact,
                    dissipated=st.dissipated + dt * full[0],
                    boundary_work=st.boundary_work + dt * full[1],
                    external_work=st.external_work + dt * full[2], fracture=fracture, nbrs=nbrs,
                    omega=w_half, wall_tangential=aux.get("wt"), wall_rolling=aux.get("wr"),
                    topology=st.topology, **slots)
        return new, aux

    def _slot_arrays(self, st: State) -> dict:
        """The state's per-slot arrays of the contact list (empty: none)."""
        if not self.features.slots:
            return {}
        return {k: getattr(st, k) for k in ("contact_tangential", "contact_rolling", "contact_bond")
                if getattr(st, k) is not None}

    def _carry_slots(self, old_idx, new_idx, slots: dict, pairs=None) -> dict:
        """The per-slot arrays for the list ``new_idx``: a pair kept from ``old_idx``
        keeps its springs (matched by particle pair, not by slot), a new pair starts
        at zero; the bond of each slot is looked up again."""
        at = G.lookup_pairs(old_idx[0], old_idx[1], new_idx[0], new_idx[1])
        valid = (at >= 0) & (new_idx[0] < self.n)
        out = {}
        for k, a in slots.items():
            if k == "contact_bond":
                out[k] = self.slot_bonds(new_idx, pairs)
            else:
                out[k] = jnp.where(valid[:, None], a[jnp.maximum(at, 0)], 0.0)
        return out

    def with_neighbors(self, st: State, nbrs) -> State:
        """``st`` with the contact list ``nbrs`` (a regrown one, :meth:`ContactList.grow`),
        its per-slot springs carried over by particle pair."""
        slots = self._slot_arrays(st)
        if slots:
            pairs = jnp.asarray(self._arrays(st)["pairs"])   # an argument, not a constant
            slots = _carry_jit(self, st.nbrs.idx, nbrs.idx, slots, pairs)
        return dataclasses.replace(st, nbrs=nbrs, **slots)

    def fused_fracture(self, stress: bool = False) -> bool:
        """The fused bond kernel makes the fracture test (native kernels, the sharp
        criterion, no stress evaluation)."""
        ft = self.features
        return bool(ft.bonds and self.native and not (stress or ft.damage_band))

    def _released(self, params, d, st, intact, r=None, n_broken=None):
        """Energy bonds take with them when they break at x_n (bond lengths ``r``, or
        computed here when None; ``n_broken``, how many broke, when the kernel counted):
        their energy (their contact slot is masked while they hold) minus half their
        work over the last step, Phi(r_n) - Phi'(r_n) (r_n - r_{n-1}) / 2, of which the
        leapfrog kinetic energy has seen only half (the bond force is in F_{n-1}, not in
        F_n).

        Evaluated only in the steps where a bond breaks. With the fused kernels, over
        the bonds that broke (:func:`jaxdem.native.gone` lists them, up to
        :func:`released_room`; more: over every bond): a pass over every bond cost
        16 ns a bond in each such step, 3.5x the bonded block's step while it
        fractured (docs/performance.md, step 16)."""
        b = d["bond"]

        def booked(sel, gone):
            """The sum over the bonds ``sel`` (None: all) where ``gone``."""
            pick = (lambda a: a) if sel is None else (lambda a: a[sel])
            i, j, r_e = pick(b["i"]), pick(b["j"]), pick(b["r_e"])
            dx = _rel(st.x0, st.u, i, j)
            rn = jnp.sqrt(C.dot3(dx, dx)) if r is None else pick(r)
            ddx = dx - params.dt * (st.v[i] - st.v[j])   # v_{n-1/2}: x_n - x_{n-1} = dt v
            r_prev = jnp.sqrt(C.dot3(ddx, ddx))
            ok = rn > 0
            r_use = jnp.where(ok, rn, r_e)   # the energy of contacts.bond_pairs
            geo = (r_use, r_e, pick(b["rbar"]), pick(b["alpha"]), pick(b["ae"]))
            if self.features.damage_band:   # zero at eps >= eps_c: no half-step correction
                soft = (pick(b["eps_c"]), pick(b["band"]))
                dphi = potential.soft_bond_force(rn, *geo[1:], *soft)
                energy = potential.soft_bond_energy(*geo, *soft)
            else:
                dphi = potential.bond_force(rn, *geo[1:])
                energy = potential.bond_energy(*geo)
            energy = jnp.where(ok, energy, 0.0)
            return jnp.sum(jnp.where(gone, energy - 0.5 * dphi * (rn - r_prev), 0.0))

        zero = lambda _: jnp.zeros((), st.u.dtype)
        every = lambda _: booked(None, st.intact & ~intact)
        if n_broken is None:
            return lax.cond(jnp.any(st.intact & ~intact), every, zero, None)
        room = released_room(self.n_bonds)
        if not self.native or room >= self.n_bonds:
            return lax.cond(n_broken > 0, every, zero, None)

        def few(_):
            sel, count = NV.gone(st.intact, intact, room)
            return booked(sel, jnp.arange(room) < count)
        branch = jnp.where(n_broken == 0, 0, jnp.where(n_broken <= room, 1, 2))
        return lax.switch(branch, (zero, few, every), None)

    def _released_multibody(self, params, d, st, intact, dx, aux):
        """Energy the multibody term releases when bonds break at x_n: W_old(x_n) -
        W_new(x_n) plus (f_old - f_new) . (dx_n - dx_{n-1}) / 2, the half step of work
        the leapfrog kinetic energy did not see (the booking of :meth:`_released`)."""
        b = d["bond"]
        i, j = b["i"], b["j"]

        def released(_):
            f_old, w_old = MB.terms(dx, d["multibody"]["dX"], i, j, st.intact.astype(dx.dtype),
                                    d["multibody"], self.n)
            ddx = params.dt * (st.v[i] - st.v[j])
            return (jnp.sum(w_old) - aux["multibody_energy"]
                    + 0.5 * jnp.sum((f_old - aux["multibody_force"]) * ddx))
        return lax.cond(jnp.any(st.intact & ~intact), released,
                        lambda _: jnp.zeros((), dx.dtype), None)

    def _work_rates(self, d, aux, v, w=None):
        """(dissipation, boundary, external) power with particle velocities ``v`` (and
        angular velocities ``w``: every torque is booked as dissipative, the springs'
        stored part is moved to the elastic energy by :meth:`observe`)."""
        diss = aux["p_wall_diss"] - jnp.sum(aux["f_diss"] * v)
        if w is not None:
            diss = diss - jnp.sum(aux["torque"] * w)
        ext = jnp.sum(d["f_load"] * v) if self.features.loads else jnp.zeros((), v.dtype)
        return diss, aux["p_boundary"], ext

    def observe(self, params: Params, d: dict, st: State) -> dict:
        """Frame data at step n: x_n, v_n = (v_{n-1/2} + v_{n+1/2}) / 2, the displacement
        u_n = x_n - x_0, the per-particle virial stress of Eq. 9
        (:mod:`jaxdem.stress`), the bonds intact after the fracture test at x_n, the
        number of broken bonds of each particle, and energies.

        ``kinetic`` is sum m |v_n|^2 / 2. ``kinetic_leapfrog`` is the integrator's own,
        sum m v_{n-1/2}.v_{n+1/2} / 2: with it the total energy of a linear system is
        conserved exactly and the work booking of :meth:`step` balances exactly, so
        energy balances use it. The two differ by O(dt^2) (by m a^2 dt^2 / 8)."""
        _, aux = self.step(params, d, st, stress=True)
        v_half = aux["v_half"]
        m = d["mass"][:, None]
        vol = d["volume"]
        broken = jnp.zeros(self.n, jnp.int32)
        if self.features.bonds:
            gone = (~aux["intact"]).astype(jnp.int32)
            broken = broken.at[d["bond"]["i"]].add(gone).at[d["bond"]["j"]].add(gone)
        half = [0.5 * params.dt * r for r in aux["left_rates"]]
        grav = -jnp.sum(m * st.x * params.gravity) if self.features.gravity else jnp.zeros((), st.x.dtype)
        v_n = 0.5 * (st.v + v_half)
        kin = 0.5 * jnp.sum(m * v_n * v_n)
        kin_lf = 0.5 * jnp.sum(m * st.v * v_half)
        out = {}
        if self.features.rotations:   # + sum I w^2 / 2, in both forms
            inertia = 1.0 / d["inv_inertia"][:, None]
            w_n = 0.5 * (st.omega + aux["w_half"])
            kin = kin + 0.5 * jnp.sum(inertia * w_n * w_n)
            kin_lf = kin_lf + 0.5 * jnp.sum(inertia * st.omega * aux["w_half"])
            out["angular_velocity"] = w_n
        # the springs' stored energy is in "elastic"; the step booked their whole work
        # as dissipated, so it is taken out of that sum here
        return {"time": st.t, "position": st.x, "velocity": v_n, "displacement": st.u,
                "stress": aux["virial"] / vol[:, None, None], "broken_bonds": broken,
                "bond_intact": aux["intact"], "kinetic": kin, "kinetic_leapfrog": kin_lf,
                "elastic": aux["elastic"], "gravity": grav,
                "dissipated": st.dissipated + half[0] - aux["spring_energy"],
                "boundary_work": st.boundary_work + half[1], "external_work": st.external_work + half[2],
                "fracture": aux["fracture"], **out}

    def run_constants(self, d: dict, state: State) -> dict:
        """``d`` with what stays constant over a run of ``state`` (x0 never changes):
        the fused bond kernel's x0_i - x0_j (3, nb), which saves it gathering x0."""
        if not (self.features.bonds and self.native):
            return d
        b = d["bond"]
        d0 = jnp.transpose(state.x0[b["i"]] - state.x0[b["j"]])
        return {**d, "bond": {**b, "d0": d0}}

    def run(self, params: Params, state: State, n_steps: int) -> State:
        """``n_steps`` leapfrog steps in one ``lax.scan``: a pure function of
        (params, state), to jit, vmap or differentiate. Check
        ``state.nbrs.did_buffer_overflow`` afterwards (the runner does)."""
        d = self.run_constants(self.derived(params, state), state)
        body = lambda s, _: (self.step(params, d, s)[0], None)
        return lax.scan(body, state, None, length=n_steps)[0]

    def chunk(self, params: Params, state: State, n_frames: int, steps_per_frame: int,
              steps_per_reaction: int):
        """``n_frames`` blocks of ``steps_per_frame`` steps; a frame is observed at the
        start of every block and the boundary reactions are averaged over every
        ``steps_per_reaction`` steps. Returns (state, frames, reactions [k, B, 3])."""
        d = self.run_constants(self.derived(params, state), state)
        n_sub = steps_per_frame // steps_per_reaction

        def sample(s, _):
            def one(carry, _):
                s2, aux = self.step(params, d, carry)
                return s2, aux["reaction"]
            s, r = lax.scan(one, s, None, length=steps_per_reaction)
            return s, jnp.mean(r, axis=0)

        def block(s, _):
            frame = self.observe(params, d, s)
            s, r = lax.scan(sample, s, None, length=n_sub)
            return s, (frame, r)

        state, (frames, reac) = lax.scan(block, state, None, length=n_frames)
        return state, frames, reac.reshape((n_frames * n_sub,) + reac.shape[2:])


def released_room(n_bonds: int) -> int:
    """How many bonds breaking in one step :meth:`Model._released` books from a list of
    them (more: a pass over every bond): 1/64 of the bonds, at least 64."""
    return max(64, n_bonds // 64)


def _rel(x0, u, i, j):
    """x_i - x_j from reference positions and displacements: (x0_i - x0_j) + (u_i - u_j).
    The first difference is a constant of the pair, so its float rounding does not
    change from step to step (no round-off heating of stiff bonds)."""
    return (x0[i] - x0[j]) + (u[i] - u[j])


def _pair_vectors(x0, u, v, i, j):
    """(x_i - x_j, v_i - v_j) with the arithmetic of :func:`_rel`, from one gather per
    side of the packed (N, 9) block [x0, u, v]; the fracture test and the bond kernel
    make the identical gather, which XLA's common-subexpression pass can merge."""
    s = jnp.concatenate([x0, u, v], axis=1)
    si, sj = s[i], s[j]
    return (si[:, 0:3] - sj[:, 0:3]) + (si[:, 3:6] - sj[:, 3:6]), si[:, 6:9] - sj[:, 6:9]


def _start(model: Model, params: Params, st: State) -> State:
    """v_{-1/2} = v_0 - dt/2 F(x_0, v_0) / m."""
    d = model.derived(params, st)
    _, aux = model.step(params, d, st)
    # step() gave v_{+1/2} from v_0 passed as v_{-1/2}: dt F_0 / m = v_half - v_0
    st = dataclasses.replace(st, v=st.v - 0.5 * (aux["v_half"] - st.v))
    if model.features.rotations:   # w_{-1/2} = w_0 - dt/2 T_0 / I likewise
        st = dataclasses.replace(st, omega=st.omega - 0.5 * (aux["w_half"] - st.omega))
    # work accumulators start at -dt/2 F_0 . v_{-1/2}, so that they read 0 at step 0
    _, aux = model.step(params, d, st)
    w = [-0.5 * params.dt * r for r in aux["left_rates"]]
    return dataclasses.replace(st, dissipated=w[0], boundary_work=w[1], external_work=w[2])


# compiled: op-by-op dispatch of two force evaluations costs seconds in a large scene
_start_jit = jax.jit(_start, static_argnums=0)
_carry_jit = jax.jit(lambda model, old, new, slots, pairs: model._carry_slots(old, new, slots, pairs),
                     static_argnums=0)


def _stack(items, fill):
    return np.array(items, np.float64) if items else np.zeros(fill)


def _contact_factor(feats: Features, mt: dict) -> tuple[float, float]:
    """(elastic, viscous) factors on the contact rows of the time-step estimate for
    the granular terms. A tangential spring k_t = kappa k_n on a pair of spheres with
    rotations has the rate k_t (1/m + R^2/I) = 3.5 k_t / m per grain (1 k_t / m
    without rotations); a rolling spring at a wall 2.5 k_r / m (1.25 k_r / m on a
    pair); the rows already hold k_n / m, so the elastic factor is the largest of 1 and
    these ratios. Rotations raise the rate of Eq. 5's viscous branch by 3.5 likewise;
    with the history model that branch is not used (its dashpot is lambda_d's, in the
    damping ratio of the estimate)."""
    rot = 3.5 if feats.rotations else 1.0
    el = 1.0
    if feats.history:
        el = max(el, rot * float(np.max(mt["tangential_stiffness"])))
    if feats.rolling:
        el = max(el, 2.5 * float(np.max(mt["rolling_stiffness"])))
    return el, 0.0 if feats.history else rot


# bodies at least this large are checked for a particle order that scatters the gathers
ORDER_CHECK_N = 20000


def _warn_order(b_id: int, body, p: dict) -> None:
    """A :class:`PerformanceWarning` for a large body given in an order that is not
    spatial: the median distance between consecutive particles is over 10 diameters
    (a lattice row or the "spatial" order: about 1). Such an order costs up to 2x a step
    (docs/performance.md, step 15); ``order = "spatial"`` mends it."""
    x, R = p["position"], p["radius"]
    if body.order != "given" or len(x) < ORDER_CHECK_N:
        return
    gap = float(np.median(np.linalg.norm(np.diff(x, axis=0), axis=1))) / (2.0 * float(np.mean(R)))
    if gap > 10.0:
        warnings.warn(f"bodies[{b_id}] ({body.name}): its {len(x)} particles are not in spatial order "
                      f"(consecutive particles lie a median {gap:.0f} diameters apart); a step may cost "
                      f"up to 2x what it costs with bodies[{b_id}].order = \"spatial\"",
                      PerformanceWarning, stacklevel=3)


def build(scene: Scene) -> Model:
    """Validate ``scene`` and compile it to a :class:`Model` (host side, no tracing)."""
    scene.validate()
    run = scene.run
    mats = scene.material_map()
    mat_names = [m.name for m in scene.materials]
    parts = {"position": [], "radius": [], "volume": [], "material": [], "body": [], "velocity": [],
             "angular_velocity": [], "source_index": []}
    for b_id, body in enumerate(scene.bodies):
        p = body.particles(mats[body.material])
        k = len(p["radius"])
        for key in ("position", "radius", "volume", "source_index"):
            parts[key].append(p[key])
        _warn_order(b_id, body, p)
        parts["material"].append(np.full(k, mat_names.index(body.material)))
        parts["body"].append(np.full(k, b_id))
        parts["velocity"].append(np.tile(np.asarray(body.velocity, np.float64), (k, 1)))
        parts["angular_velocity"].append(np.tile(np.asarray(body.angular_velocity, np.float64), (k, 1)))
    a = {k: np.concatenate(v) for k, v in parts.items()}
    n = len(a["radius"])
    mt = {
        "density": [m.density for m in scene.materials],
        "young": [m.young for m in scene.materials],
        "e_prime": [m.e_prime for m in scene.materials],
        "area_factor": [m.area_factor for m in scene.materials],
        "area_exponent": [m.area_exponent for m in scene.materials],
        "multibody_shear": [m.multibody_shear for m in scene.materials],
        "damage_band": [m.damage_band for m in scene.materials],
        "contact_area_factor": [m.contact_area_factor for m in scene.materials],
        "tensile_strength": [m.tensile_strength for m in scene.materials],
        "damping_ratio": [m.damping_ratio for m in scene.materials],
        "friction": [m.friction for m in scene.materials],
        "viscosity_ratio": [m.friction_viscosity_ratio for m in scene.materials],
        "alpha": [m.penetration_fraction for m in scene.materials],
        "tangential_stiffness": [m.tangential_stiffness for m in scene.materials],
        "rolling_friction": [m.rolling_friction for m in scene.materials],
        "rolling_stiffness": [m.rolling_stiffness for m in scene.materials],
    }
    mt = {k: np.asarray(v, np.float64) for k, v in mt.items()}
    r_infl = np.array([m.r_infl for m in scene.materials])
    bondable = np.array([0 < m.tensile_strength for m in scene.materials])
    pairs, r_e = find_bonds(a["position"], a["radius"], a["body"], a["material"], r_infl,
                            bondable, tol=run.bond_tolerance)
    a["pairs"], a["r_e"] = pairs, r_e
    # the material pair of each bond, m_i M + m_j (Model.derived's table row)
    a["bond_type"] = (a["material"][pairs[:, 0]] * len(scene.materials)
                      + a["material"][pairs[:, 1]]).astype(np.int32)
    B = scene.boundaries
    neg = lambda v: -1.0 if v is None else float(v)
    a["params"] = dict(
        mt,
        wall_young=_stack([b.young for b in B], (0,)),
        wall_friction=_stack([b.friction for b in B], (0,)),
        wall_damping=_stack([neg(b.damping_ratio) for b in B], (0,)),
        wall_viscosity=_stack([neg(b.friction_viscosity_ratio) for b in B], (0,)),
        wall_velocity=_stack([np.asarray(b.velocity, float) for b in B], (0, 3)),
        wall_motion=_stack([[b.motion_start, np.inf if b.motion_end is None else b.motion_end]
                            for b in B], (0, 2)),
        wall_origin=_stack([np.asarray(b.point if isinstance(b, Plane) else b.center, float) for b in B], (0, 3)),
        wall_shape=_stack([np.asarray(b.normal if isinstance(b, Plane) else b.half_size, float) for b in B], (0, 3)),
        gravity=np.asarray(run.gravity, np.float64),
        global_damping=np.float64(run.global_damping),
        load_force=_stack([np.asarray(ld.force, float) for ld in scene.loads], (0, 3)),
        dt=np.float64(0.0),
    )
    a["load_body"] = np.array([[b.name for b in scene.bodies].index(ld.body) for ld in scene.loads], int)
    mass = mt["density"][a["material"]] * a["volume"]
    any_damp = bool(np.any(mt["damping_ratio"] > 0))
    feats = Features(
        bonds=len(pairs) > 0,
        multibody=len(pairs) > 0 and bool(np.any(mt["multibody_shear"][a["material"][pairs[:, 0]]] > 0)),
        damage_band=len(pairs) > 0 and bool(np.any(mt["damage_band"][a["material"][pairs[:, 0]]] > 0)),
        contacts=n > 1,
        pair_damping=any_damp,
        pair_friction=bool(np.any(mt["friction"] > 0)),
        wall_damping=tuple(any_damp if b.damping_ratio is None else b.damping_ratio > 0 for b in B),
        wall_friction=tuple(b.friction > 0 for b in B),
        gravity=bool(np.any(np.asarray(run.gravity) != 0)),
        loads=len(scene.loads) > 0,
        global_damping=run.global_damping > 0,
        history=run.tangential == "history" and bool(np.any(mt["friction"] > 0)
                                                      or any(b.friction > 0 for b in B)),
        rotations=bool(run.rotations),
        rolling=bool(run.rotations) and bool(np.any(mt["rolling_friction"] > 0)),
    )
    walls = [{"young": b.young, "damping_ratio": b.damping_ratio, "friction": b.friction,
              "viscosity_ratio": b.friction_viscosity_ratio} for b in B]
    extra = None
    if feats.multibody:
        dX = a["position"][pairs[:, 0]] - a["position"][pairs[:, 1]]
        vg = 4.0 / 3.0 * np.pi * a["radius"] ** 3 * mt["multibody_shear"][a["material"]] \
            * mt["e_prime"][a["material"]]
        extra = multibody_lambda(mass, pairs, dX, vg)
    info = stable_dt(mass, a["radius"], a["material"], pairs, r_e, mt, walls,
                     contact_coordination=run.contact_coordination,
                     global_damping=run.global_damping, contacts=feats.contacts,
                     extra_lambda=extra, contact_factor=_contact_factor(feats, mt))
    # the fastest impact of the initial state, and particles too small for the
    # working precision (jaxdem/extremes.py)
    check_scales(scene, a["radius"], mass, a["body"], mt, run.precision)
    imp = impact_limit(mass, a["radius"], a["material"], a["velocity"], mt,
                       [{"young": b.young, "velocity": np.asarray(b.velocity, float)} for b in B],
                       mt["alpha"])
    info["impact"], info["impact_energy_ratio"] = imp["dt"], imp["energy_ratio"]
    if imp["energy_ratio"] >= 1.0 and not run.force_dt:
        k = int(a["body"][int(np.argmax(np.linalg.norm(a["velocity"], axis=1)))])
        raise SceneError(f"bodies[{k}].velocity", list(scene.bodies[k].velocity),
                         f"a speed whose head-on impact the no-penetration barrier can hold: at "
                         f"{imp['speed']:.4g} m/s closing speed a pair carries "
                         f"{imp['energy_ratio']:.3g} x the energy the barrier absorbs before the "
                         "centres meet (set run.force_dt = true to run anyway)")
    if imp["dt"] < info["limit"]:
        info["limit"], info["limited_by"] = imp["dt"], "impact"
    limit = info["limit"]
    if run.dt is None:
        if not math.isfinite(limit):
            raise SceneError("run.dt", None, "a time step: this scene has no stiffness to estimate one from")
        dt = run.dt_safety * limit
    else:
        dt = float(run.dt)
        if dt > limit and not run.force_dt:
            raise SceneError("run.dt", dt, f"at most the estimated stability limit {limit:.4g} s "
                             f"(limited by {info['limited_by']}); set run.force_dt = true to run anyway")
    a["params"]["dt"] = np.float64(dt)
    lo = np.min(a["position"], axis=0)
    hi = np.max(a["position"], axis=0)
    for b in B:   # the cell list spans the finite boundaries too (a blade's path, supports)
        if isinstance(b, Box):
            c, h = np.asarray(b.center, float), np.asarray(b.half_size, float)
            lo, hi = np.minimum(lo, c - h), np.maximum(hi, c + h)
    rmax, rmin = float(np.max(a["radius"])), float(np.min(a["radius"]))
    skin = run.neighbor_skin if run.neighbor_skin is not None else rmin
    cl = ContactList(2 * rmax, skin, lo, hi, run.neighbor_capacity_multiplier) if feats.contacts else None
    return Model(scene, a, feats, cl, info, dt)
