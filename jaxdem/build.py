"""Build a :class:`~jaxdem.model.Model` from a scene (host side, no tracing): the
particles, the bond list, the parameters, which force terms the step needs
(:func:`select_terms`), the stable time step and the contact list.

The native/JAX choice is made here, once: :func:`jaxdem.native.available` (the CPU
backend with the kernels compiled, unless ``JAXDEM_NATIVE=0``) or the ``native``
argument of :func:`build`; the step's terms and the contact list follow it.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from . import native as NV
from . import terms as T
from .bonds import bond_completion, find_bonds
from .coefficients import MATERIAL_PARAMS
from .errors import AccuracyWarning, PerformanceWarning, SceneError
from .extremes import check_loads, check_scales, impact_limit
from .model import Model
from .neighbors import ContactList
from .motion import constant_table, pad_tables
from .scene import Box, Plane, Scene, select_groups
from .timestep import contact_kinds, contact_steps_needed, multibody_lambda, stable_dt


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
    constraints: bool = False     # groups held or driven in the leapfrog (scene.Group)
    group_loads: bool = False     # groups with a force
    wall_tables: bool = False     # a boundary moves by a motion table (jaxdem.motion)

    @property
    def granular_terms(self) -> bool:
        """The step carries the optional granular terms (jaxdem.granular)."""
        return self.history or self.rotations

    @property
    def exclusive(self) -> bool:
        """Intact bonds are taken out of the contact list: each list slot knows its
        bond (looked up when the list is rebuilt) and is masked while the bond holds
        (rather than the contact law computed on every bond and subtracted: a second
        pair pass on each bond). Needed too once contacts carry history or torques."""
        return self.bonds and self.contacts

    @property
    def slots(self) -> bool:
        """The state carries per-slot arrays of the contact list."""
        return self.contacts and ((self.history and self.pair_friction) or self.rolling
                                  or self.exclusive)


def select_terms(ft: Features, native: bool, n_boundaries: int, extra: tuple = ()) -> tuple[tuple, tuple]:
    """(the step's terms, the terms of a stress evaluation) for ``ft``, in the order
    they are summed: loads and gravity, bonds (first: the bond kernel's fracture test
    sets which contacts the bonds mask), contacts, the multibody term, boundaries,
    global damping, then the ``extra`` terms. The fused kernels (``native``) serve the
    step where they cover the terms (not the damage surrogate), and the stress
    evaluation's contacts and boundaries without the granular terms (their kernels sum
    the virial; its bonds and granular terms are the JAX terms)."""
    def pick(kernels: bool, stress: bool) -> tuple:
        out = [T.external]
        gran, gran_kernels = ft.granular_terms, kernels and not stress   # no virial in the granular kernels
        if ft.bonds:   # the bond kernel sums no virial
            out.append(T.bonds_kernel if kernels and not (ft.damage_band or stress) else T.bonds)
        if ft.contacts:
            out.append((T.contacts_granular_kernel if gran_kernels else T.contacts_granular) if gran else
                       T.contacts_kernel if kernels else T.contacts)
        if ft.multibody:
            out.append(T.multibody)
        if n_boundaries:
            out.append((T.walls_granular_kernel if gran_kernels else T.walls) if gran else
                       T.walls_kernel if kernels else T.walls)
        if ft.global_damping:
            out.append(T.global_damping)
        return tuple(out) + tuple(extra)
    return pick(native, False), pick(native, True)


def model_of(scene, arrays, features, contact_list, dt_info, dt, native: bool, extra_terms=()) -> Model:
    """The :class:`Model` of built arrays and features, its terms selected."""
    terms, stress_terms = select_terms(features, native, len(scene.boundaries), tuple(extra_terms))
    return Model(scene, arrays, features, contact_list, dt_info, dt, terms, stress_terms, native)


def _stack(items, fill):
    return np.array(items, np.float64) if items else np.zeros(fill)


def contact_factor(feats: Features, mt: dict) -> tuple[float, float]:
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
    (docs/performance.md); ``order = "spatial"`` mends it."""
    x, R = p["position"], p["radius"]
    if body.order != "given" or len(x) < ORDER_CHECK_N:
        return
    gap = float(np.median(np.linalg.norm(np.diff(x, axis=0), axis=1))) / (2.0 * float(np.mean(R)))
    if gap > 10.0:
        warnings.warn(f"bodies[{b_id}] ({body.name}): its {len(x)} particles are not in spatial order "
                      f"(consecutive particles lie a median {gap:.0f} diameters apart); a step may cost "
                      f"up to 2x what it costs with bodies[{b_id}].order = \"spatial\"",
                      PerformanceWarning, stacklevel=3)


def build(scene: Scene, native: bool | None = None, extra_terms=()) -> Model:
    """Validate ``scene`` and compile it to a :class:`Model` (host side, no tracing).
    ``native``: use the fused CPU kernels (default: where :func:`jaxdem.native.available`).
    ``extra_terms``: force terms of the user's own, ``term(model, inputs) ->
    jaxdem.terms.Contribution`` (docs/architecture.md), summed after the scene's; the
    stable-step estimate does not know them."""
    scene.validate()
    return built(scene, native, extra_terms)


def built(scene: Scene, native: bool | None = None, extra_terms=()) -> Model:
    """:func:`build` of a scene already validated (:meth:`Scene.validate`), as
    :func:`jaxdem.runner.simulate` has it: a scene is validated once per run."""
    native = NV.available() if native is None else bool(native) and NV.available()
    a = particles(scene)
    mt = {p.name: np.asarray([getattr(m, p.name) for m in scene.materials], np.float64)
          for p in MATERIAL_PARAMS}
    a.update(bonds(scene, a))
    a["params"] = parameters(scene, mt)
    a["load_body"] = np.array([[b.name for b in scene.bodies].index(ld.body) for ld in scene.loads], int)
    a.update(groups(scene, a))
    feats = features(scene, a, mt)
    info, dt = time_step(scene, a, mt, feats)
    a["params"]["dt"] = np.float64(dt)
    return model_of(scene, a, feats, contact_list(scene, a, native) if feats.contacts else None,
                    info, dt, native, extra_terms)


def particles(scene: Scene) -> dict:
    """Every body's particles, concatenated: position, radius, volume, material index,
    body index, velocity, angular velocity and the row in the body's input."""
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
    return {k: np.concatenate(v) for k, v in parts.items()}


def groups(scene: Scene, a: dict) -> dict:
    """The groups' arrays (:class:`jaxdem.scene.Group`): ``group_share`` [G, N] (1 / its
    count on each member: a group's force shared equally), ``constraint_group`` [N] (the
    constrained group of each particle, numbered among the constrained groups; their
    count where none), ``constraint_mask`` [N, 3] (the components held) and
    ``group_names`` (the constrained groups', whose reactions are recorded)."""
    n, G = len(a["radius"]), scene.groups
    share = np.zeros((len(G), n))
    cgroup = np.full(n, sum(g.constrained for g in G), np.int32)
    mask = np.zeros((n, 3), bool)
    names = []
    if G:
        mats = scene.material_map()
        sel = select_groups(scene, [b.particles(mats[b.material]) for b in scene.bodies])
        for k, (g, idx) in enumerate(zip(G, sel)):
            share[k, idx] = 1.0 / len(idx)
            if g.constrained:
                cgroup[idx] = len(names)
                mask[idx] = g.held()[None, :]
                names.append(g.name)
    return {"group_share": share, "constraint_group": cgroup, "constraint_mask": mask,
            "group_names": tuple(names), "group_members": [np.flatnonzero(r) for r in share]}


def bonds(scene: Scene, a: dict) -> dict:
    """The bond pairs (n_b, 2), their rest lengths, their material pair m_i M + m_j
    (the row of :func:`jaxdem.derive.bond_data`'s table) and their ends' surface
    completion (:func:`jaxdem.bonds.bond_completion` on lattice bodies where
    run.surface_correction, else 1)."""
    r_infl = np.array([m.r_infl for m in scene.materials])
    bondable = np.array([0 < m.tensile_strength for m in scene.materials])
    pairs, r_e = find_bonds(a["position"], a["radius"], a["body"], a["material"], r_infl,
                            bondable, tol=scene.run.bond_tolerance)
    bond_type = (a["material"][pairs[:, 0]] * len(scene.materials) + a["material"][pairs[:, 1]]).astype(np.int32)
    if scene.run.surface_correction:
        lattice = np.array([b.lattice != "explicit" for b in scene.bodies])[a["body"]]
        completion = bond_completion(a["position"], a["radius"], pairs, lattice)
    else:
        completion = np.ones((len(pairs), 2))
    return {"pairs": pairs, "r_e": r_e, "bond_type": bond_type, "completion": completion}


def parameters(scene: Scene, mt: dict) -> dict:
    """The host values of every :class:`~jaxdem.state.Params` field but dt."""
    B, run = scene.boundaries, scene.run
    neg = lambda v: -1.0 if v is None else float(v)
    return dict(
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
        **motion_tables(scene),
    )


def motion_tables(scene: Scene) -> dict:
    """The padded motion tables (:func:`jaxdem.motion.pad_tables`) of the boundaries
    (``wall_time`` [B, K], ``wall_table`` [B, K, 3]; a constant velocity between
    ``motion_start`` and ``motion_end`` as a table too; empty where no boundary has a
    table), of the constrained groups (``group_time``, ``group_velocity``: a clamp's
    velocity 0, a free component's 0 under a mask) and the groups' forces
    ``group_force`` [G, 3] (0 where none)."""
    B = scene.boundaries
    if any(b.motion is not None for b in B):
        wt, wv = pad_tables([b.motion if b.motion is not None else
                             constant_table(b.velocity, b.motion_start, b.motion_end) for b in B])
    else:
        wt, wv = np.zeros((len(B), 0)), np.zeros((len(B), 0, 3))
    C = [g for g in scene.groups if g.constrained]
    if C:
        gt, gv = pad_tables([g.table() for g in C])
        gv = np.nan_to_num(gv, nan=0.0)
    else:
        gt, gv = np.zeros((0, 0)), np.zeros((0, 0, 3))
    gf = _stack([np.zeros(3) if g.force is None else np.asarray(g.force, float) for g in scene.groups], (0, 3))
    return dict(wall_time=wt, wall_table=wv, group_time=gt, group_velocity=gv, group_force=gf)


def features(scene: Scene, a: dict, mt: dict) -> Features:
    """Which terms the scene needs (a term whose coefficients are all zero is left out)."""
    B, run, pairs, mat = scene.boundaries, scene.run, a["pairs"], a["material"]
    any_damp = bool(np.any(mt["damping_ratio"] > 0))
    bonded = lambda name: len(pairs) > 0 and bool(np.any(mt[name][mat[pairs[:, 0]]] > 0))
    return Features(
        bonds=len(pairs) > 0,
        multibody=bonded("multibody_shear"),
        damage_band=bonded("damage_band"),
        contacts=len(a["radius"]) > 1,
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
        constraints=any(g.constrained for g in scene.groups),
        group_loads=any(g.force is not None for g in scene.groups),
        wall_tables=any(b.motion is not None for b in B),
    )


def fastest_velocity(b) -> np.ndarray:
    """A boundary's fastest velocity [m/s]: its ``velocity``, or its motion table's
    fastest row (the table is linear between rows: its speed peaks at a row)."""
    if b.motion is None:
        return np.asarray(b.velocity, float)
    v = np.asarray(b.motion, float)[:, 1:]
    return v[int(np.argmax(np.linalg.norm(v, axis=1)))]


def time_step(scene: Scene, a: dict, mt: dict, feats: Features) -> tuple[dict, float]:
    """(the stability estimate of :func:`jaxdem.timestep.stable_dt` with the impact
    limit of :mod:`jaxdem.extremes` and the contact kinds of
    :func:`jaxdem.timestep.contact_kinds`, the time step): the smaller of run.dt_safety
    x the limit and the largest dt that gives every contact kind the steps
    run.contact_steps asks (:func:`resolve_contacts`), or run.dt checked against the
    limit (and warned about where it under-resolves a contact kind). Refuses an impact
    or a load the barrier cannot hold. ``info["dt_rule"]``: "stability", "contacts" or "given";
    ``info["contacts"]``: per kind its name, collision duration, damping ratio, the
    steps it needs and the steps it spans."""
    run = scene.run
    mass = mt["density"][a["material"]] * a["volume"]
    info = _stability_estimate(scene, a, mt, feats, mass)
    _check_impact_and_loads(scene, a, mt, mass, info)
    kinds = contact_kinds(scene, a, mass, mt)
    info["contacts"], info["contact_dt"] = resolve_contacts(kinds, run.contact_steps)
    dt = _chosen_dt(run, info)
    for c in info["contacts"]:
        c["steps"] = c["duration"] / dt
    _warn_contacts(info["contacts"], run)
    return info, dt


def _stability_estimate(scene: Scene, a: dict, mt: dict, feats: Features, mass) -> dict:
    """:func:`jaxdem.timestep.stable_dt` of the scene's particles, bonds and walls
    (with the multibody term's eigenvalue bound where the scene has it)."""
    B, run, pairs = scene.boundaries, scene.run, a["pairs"]
    walls = [{"young": b.young, "damping_ratio": b.damping_ratio, "friction": b.friction,
              "viscosity_ratio": b.friction_viscosity_ratio} for b in B]
    extra = None
    if feats.multibody:
        dX = a["position"][pairs[:, 0]] - a["position"][pairs[:, 1]]
        vg = 4.0 / 3.0 * np.pi * a["radius"] ** 3 * mt["multibody_shear"][a["material"]] \
            * mt["e_prime"][a["material"]]
        extra = multibody_lambda(mass, pairs, dX, vg)
    return stable_dt(mass, a["radius"], a["material"], pairs, a["r_e"], mt, walls,
                     contact_coordination=run.contact_coordination,
                     global_damping=run.global_damping, contacts=feats.contacts,
                     extra_lambda=extra, contact_factor=contact_factor(feats, mt),
                     completion=a["completion"])


def _check_impact_and_loads(scene: Scene, a: dict, mt: dict, mass, info: dict) -> None:
    """Refuse particles too small for the working precision, an initial impact and a
    constant force (loads and gravity) the no-penetration barrier cannot hold
    (:mod:`jaxdem.extremes`); book the impact limit and the load ratio in ``info``,
    the impact limit lowering ``info["limit"]`` where it is the smaller."""
    B, run = scene.boundaries, scene.run
    check_scales(scene, a["radius"], mass, a["body"], mt, run.precision)
    imp = impact_limit(mass, a["radius"], a["material"], a["velocity"], mt,
                       [{"young": b.young, "velocity": fastest_velocity(b)} for b in B],
                       mt["penetration_fraction"])
    info["impact"], info["impact_energy_ratio"] = imp["dt"], imp["energy_ratio"]
    if imp["energy_ratio"] >= 1.0 and not run.force_dt:
        k = int(a["body"][int(np.argmax(np.linalg.norm(a["velocity"], axis=1)))])
        raise SceneError(f"bodies[{k}].velocity", list(scene.bodies[k].velocity),
                         f"a speed whose head-on impact the no-penetration barrier can hold: at "
                         f"{imp['speed']:.4g} m/s closing speed a pair carries "
                         f"{imp['energy_ratio']:.3g} x the energy the barrier absorbs before the "
                         "centres meet (set run.force_dt = true to run anyway)")
    walls_e = [{"young": b.young} for b in B]
    ld = check_loads(scene, mass, a["radius"], a["material"], a["body"], a["load_body"],
                     a["params"]["load_force"], run.gravity, mt, walls_e, mt["penetration_fraction"],
                     a["group_share"], a["params"]["group_force"])
    info["load_ratio"] = ld["ratio"]
    if imp["dt"] < info["limit"]:
        info["limit"], info["limited_by"] = imp["dt"], "impact"


def _chosen_dt(run, info: dict) -> float:
    """run.dt_safety x the stability limit, or the contacts' dt where that is smaller,
    fitted (:func:`fit_dt`) to the reaction interval, or to the frame interval where
    it is longer than a reaction interval (every frame, and the last at t_end, on a
    step); or run.dt, refused above the limit unless run.force_dt. Sets
    ``info["dt_rule"]`` and ``info["dt_fit"]`` (the estimate, the interval and the steps in it)."""
    limit = info["limit"]
    if run.dt is None:
        if not math.isfinite(limit):
            raise SceneError("run.dt", None, "a time step: this scene has no stiffness to estimate one from")
        dt = run.dt_safety * limit
        info["dt_rule"] = "stability"
        if info["contact_dt"] < dt:
            dt, info["dt_rule"] = info["contact_dt"], "contacts"
        (m, interval), of = reaction_samples(run), "reaction"
        if dt > interval:   # reactions sampled every step (as spr = 1 does): whole frames
            interval, of = interval * m, "frame"
        fitted = fit_dt(dt, interval)
        info["dt_fit"] = {"estimate": dt, "interval": interval, "of": of, "steps": round(interval / fitted)}
        return fitted
    dt = float(run.dt)
    info["dt_rule"] = "given"
    if dt > limit and not run.force_dt:
        raise SceneError("run.dt", dt, f"at most the estimated stability limit {limit:.4g} s "
                         f"(limited by {info['limited_by']}); set run.force_dt = true to run anyway")
    return dt


def frame_interval(run) -> float:
    """``run.frame_interval`` [s] (default t_end / 50; one longer than t_end is t_end)."""
    return min(run.frame_interval or run.t_end / 50, run.t_end)


def frame_count(run) -> tuple[int, float]:
    """(number of frame intervals, frame interval [s]) of a run: t_end must be a whole
    number of :func:`frame_interval`, so that the last frame is at t_end. A t_end
    between two frames is refused rather than run on to the next frame or given a
    shorter last block, which would compile a second chunk program."""
    fi = frame_interval(run)
    ratio = run.t_end / fi
    if not math.isfinite(ratio):
        raise SceneError("run.frame_interval", run.frame_interval,
                         f"an interval that gives a finite number of frames in run.t_end = {run.t_end:g} s")
    n = max(1, round(ratio))
    if abs(ratio - n) > 1e-6 * n:
        lo, hi = math.floor(ratio) * fi, math.ceil(ratio) * fi
        raise SceneError("run.t_end", run.t_end,
                         f"a whole number of run.frame_interval ({fi:g} s): {lo:g} or {hi:g}, "
                         "or set run.frame_interval (the last frame is at t_end)")
    return n, fi


def reaction_samples(run) -> tuple[int, float]:
    """(reaction samples per frame, reaction interval [s]): ``run.reaction_interval``
    (default :func:`frame_interval` / 10; one longer than it is the frame interval)
    rounded to the nearest interval that divides the frame interval into whole samples
    (every built-in scene's divides it already)."""
    fi = frame_interval(run)
    ri = min(run.reaction_interval or fi / 10, fi)
    m = max(1, round(fi / ri))
    return m, fi / m


def fit_dt(dt: float, interval: float) -> float:
    """The largest time step <= ``dt`` that divides ``interval`` into whole steps:
    ``interval`` / ceil(``interval`` / ``dt``) (never larger than ``dt``, which the
    stability and contact rules bound; a ratio within 1e-12 of a whole number is that
    number, so a dt that divides the interval already is kept)."""
    return interval / max(1, math.ceil(interval / dt * (1 - 1e-12)))


def resolve_contacts(kinds: list[dict], setting) -> tuple[list[dict], float]:
    """(the contact kinds with the steps each must span, the largest dt that gives
    them): ``setting`` = run.contact_steps, "auto" (each kind's
    :func:`jaxdem.timestep.contact_steps_needed` for its damping ratio: the restitution
    of one collision within 1 % of the model's), a number N (N steps for every kind) or
    0 (no requirement: the stability rule alone)."""
    out = []
    for c in kinds:
        need = float(contact_steps_needed(c["damping_ratio"])) if setting == "auto" else float(setting)
        out.append(dict(c, needed=need))
    dts = [c["duration"] / c["needed"] for c in out if c["needed"] > 0]
    return out, min(dts, default=math.inf)


def dt_report(info: dict, dt: float) -> str:
    """One line on the time step: dt, the stability limit, which rule set dt and the
    steps each contact kind spans (and needs)."""
    rule = {"stability": "dt_safety x the stability limit", "contacts": "the contacts' steps (run.contact_steps)",
            "given": "run.dt"}[info["dt_rule"]]
    kinds = ", ".join(f"{c['kind']} {c['steps']:.3g}" + (f" (needs {c['needed']:.3g})" if c["needed"] > 0 else "")
                      for c in info["contacts"])
    fit = info.get("dt_fit")
    if fit is not None and info["dt_rule"] != "given":
        rule += (f", fitted to {fit['steps']} steps per {fit['of']} interval ({fit['interval']:.4g} s) "
                 f"from {fit['estimate']:.4g} s so that every frame and t_end fall on a step")
    return (f"dt {dt:.4g} s, set by {rule}; stability limit {info['limit']:.4g} s ({info['limited_by']}); "
            f"steps per contact: {kinds or 'no unbonded contact kinds (bonded-only: the stability rule)'}")


def _warn_contacts(contacts: list[dict], run) -> None:
    """An :class:`AccuracyWarning` for each contact kind that spans fewer steps than
    run.contact_steps asks (only a given run.dt can do that)."""
    for c in contacts:
        if c["steps"] < c["needed"] * (1 - 1e-9):
            what = ("the restitution of one collision within 1 % of the model's"
                    if run.contact_steps == "auto" else f"run.contact_steps = {run.contact_steps}")
            warnings.warn(f"{c['kind']} contacts span {c['steps']:.3g} steps at run.dt = {run.dt:.4g} s "
                          f"(collision duration {c['duration']:.4g} s, damping ratio {c['damping_ratio']:.3g}); "
                          f"{what} needs {c['needed']:.3g} (dt <= {c['duration'] / c['needed']:.4g} s): a smaller "
                          f"run.dt resolves them, run.contact_steps = 0 accepts the error "
                          "(docs/speed-accuracy.md, \"Steps per contact\")", AccuracyWarning, stacklevel=4)


def contact_list(scene: Scene, a: dict, native: bool) -> ContactList:
    """The contact list: cut-off 2 max R, skin run.neighbor_skin (default min R), over
    the particles' and the finite boundaries' extent (a blade's path, supports)."""
    run = scene.run
    lo = np.min(a["position"], axis=0)
    hi = np.max(a["position"], axis=0)
    for b in scene.boundaries:
        if isinstance(b, Box):
            c, h = np.asarray(b.center, float), np.asarray(b.half_size, float)
            lo, hi = np.minimum(lo, c - h), np.maximum(hi, c + h)
    rmax, rmin = float(np.max(a["radius"])), float(np.min(a["radius"]))
    skin = run.neighbor_skin if run.neighbor_skin is not None else rmin
    return ContactList(2 * rmax, skin, lo, hi, run.neighbor_capacity_multiplier, native=native)
