"""The compiled model of a scene: parameters, state and the leapfrog step.

:func:`jaxdem.build.build` turns a validated :class:`~jaxdem.scene.Scene` into a
:class:`Model`: the static structure (particles, the bond list, which boundaries exist
and which force terms the scene uses, :mod:`jaxdem.terms`) plus the functions

    params = model.params()                 # pytree of arrays (differentiable)
    topology = model.topology()             # the scene's fixed arrays (pytree)
    state = model.init_state(params)        # pytree: positions, velocities, bonds...
    state = model.run(params, state, n, topology)   # n leapfrog steps, pure (jit/vmap/grad)

The topology (:class:`jaxdem.derive.Topology`, the scene's fixed arrays) is an argument
of the compiled entry points (:meth:`Model.run`, :meth:`Model.chunk`,
:func:`jaxdem.inverse.rollout`): as constants, it made compile time and memory grow with N.

The step sums only the terms the scene uses: a scene without friction traces no
friction code, one without boundaries no boundary code, and so on.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

import jax
import jax.numpy as jnp
from jax import lax

from . import fracture
from . import granular as G
from . import terms as T
from .cache import StoredProgram, model_key
from .contacts import relative_position
from .derive import Derived, Topology, derive, topology_of
from .errors import SceneError
from .motion import tables_motion
from .state import Params, Slots, State, StepOutput


class Model:
    """A scene compiled to arrays and pure functions. Build with :func:`jaxdem.build.build`;
    ``features`` (:class:`jaxdem.build.Features`) says which terms the step contains.

    ``terms`` and ``stress_terms`` (static tuples of :mod:`jaxdem.terms` functions)
    are what the step and a stress evaluation (:meth:`observe`) sum; ``native`` says
    whether they include the fused CPU kernels (decided once, by the build)."""

    def __init__(self, scene, arrays: dict, features, contact_list, dt_info, dt,
                 terms: tuple, stress_terms: tuple, native: bool):
        self.scene = scene
        self.a = arrays
        self.features = features
        self.contact_list = contact_list
        self.dt_info = dt_info
        self.dt = float(dt)
        self.terms, self.stress_terms, self.native = terms, stress_terms, native
        self.n = len(arrays["radius"])
        self.n_bonds = len(arrays["pairs"])
        self.boundary_kinds = tuple(b.kind for b in scene.boundaries)
        self.boundary_names = tuple(b.name for b in scene.boundaries)
        #: the constrained groups, whose support reactions follow the boundaries'
        self.group_names = tuple(arrays.get("group_names", ()))
        self.precision = scene.run.precision
        # one material and one particle size: the contact law's coefficients are
        # scalars (the material's index), else None (static, decides what compiles)
        mat, rad, vol = arrays["material"], arrays["radius"], arrays["volume"]
        same = self.n > 0 and np.all(mat == mat[0]) and np.all(rad == rad[0]) and np.all(vol == vol[0])
        self.uniform = int(mat[0]) if same else None
        self._stored_start = None

    @property
    def reaction_names(self) -> tuple:
        """The columns of the reactions a chunk records: the boundaries, then the
        constrained groups."""
        return self.boundary_names + self.group_names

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
        # cast on the host and put on the device: jnp.asarray compiles a cast per parameter
        f = lambda v: jax.device_put(np.asarray(v, np.float64).astype(self.dtype))
        return Params(**{k: f(v) for k, v in self.a["params"].items()})

    def init_state(self, params: Params, nbrs=None, *, position=None, velocity=None,
                   omega=None, neighbor_capacity: int | None = None, topology: Topology | None = None) -> State:
        """State at step 0: x_0 and v_{-1/2} = v_0 - dt/2 F_0 / m (leapfrog start).

        ``position`` / ``velocity`` / ``omega`` (N, 3) replace the scene's initial values (the bond
        list stays the one made from the scene's configuration); ``nbrs`` reuses an
        allocated neighbour list, which makes this function traceable;
        ``neighbor_capacity`` sets the room (pairs) of a newly allocated one.
        ``topology``: the model's (:meth:`topology`) unless given; a traced call (a
        vmapped batch of initial states) passes it, else its program holds it as constants."""
        self._check_precision()
        topo = self.topology() if topology is None else topology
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
            gran["omega"] = jnp.asarray(self.a["angular_velocity"] if omega is None else omega, self.dtype)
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
                gran["contact_bond"] = _slot_bonds_jit(self, nbrs.idx, topo.pairs)
        st = State(x0=x, u=jnp.zeros_like(x), v=v0, t=zero, step=jnp.zeros((), jnp.int32),
                   intact=jnp.ones(self.n_bonds, bool), dissipated=zero, boundary_work=zero,
                   external_work=zero, fracture=zero, nbrs=nbrs, **gran)
        return self._start_program()(params, st, topo)

    def _start_program(self):
        """:func:`_start` of this model, compiled (op-by-op dispatch of two force
        evaluations costs seconds in a large scene) and stored
        (:class:`jaxdem.cache.StoredProgram`)."""
        if self._stored_start is None:
            def _start_(params, st, topology):
                return _start(self, params, st, topology)
            _start_.__name__ = "_start"
            self._stored_start = StoredProgram(_start_, lambda: model_key(self))
        return self._stored_start

    def topology(self) -> Topology:
        """The scene's arrays that the step reads and never changes, as JAX arrays
        (:class:`jaxdem.derive.Topology`): the argument ``topology`` of :meth:`run`,
        :meth:`chunk` and :func:`jaxdem.inverse.rollout`. A new copy on the device
        each call: a caller that runs many programs makes it once."""
        return topology_of(self.a, self.features, self.dtype)

    def mass(self, params: Params) -> np.ndarray:
        """The particles' masses [kg] (NumPy) under ``params``, by one compiled program
        (op by op, :func:`jaxdem.derive.derive` compiles a program per operation)."""
        return np.asarray(_mass_jit(self, params, self.topology()))

    # ---------------------------------------------------------------- physics
    def derived(self, params: Params, topology: Topology | None = None) -> Derived:
        """:func:`jaxdem.derive.derive` of ``params`` and ``topology`` (:meth:`topology`).
        Without it, the model's arrays: a convenience for eager use (tests, scripts);
        inside a compiled function they become constants of the program, so compiled
        code passes the topology as an argument (:meth:`run` does)."""
        topo = self.topology() if topology is None else topology
        return derive(params, topo, self.features, self.n, len(self.scene.materials),
                      self.dtype, self.native)

    def forces(self, params: Params, d: Derived, x, v, t, intact, nbrs, *, stress: bool = False,
               u=None, omega=None, springs: T.Springs | None = None, slot_bond=None,
               fracture_test: bool = False) -> tuple[Any, T.Totals]:
        """Total force on every particle (Eq. 10: F_i + F_d + F_e + F_b) and the summed
        terms (:class:`jaxdem.terms.Totals`: elastic energy, boundary reactions, the
        dissipative part of the force, the boundaries' work rates, ...). ``v`` is
        v_{n-1/2}; positions are ``x + u`` (``u`` defaults to 0; the step passes the
        reference positions and the displacement, see :class:`State`). ``stress`` sums
        :attr:`stress_terms` (pure JAX) with the virial W_i = -sum_j f_ij (x) r_ij / 2
        - sum_walls f_iw (x) r_iw [N m] of :func:`jaxdem.stress.particle_stress` (Eq. 9).
        ``omega``, ``springs``: the spins and springs of the last step of the granular
        terms (missing: zero); ``slot_bond``, the bond of each list slot (missing:
        looked up). With ``fracture_test`` the bond kernel makes the fracture test at x
        (:meth:`fused_fracture`) and the totals' ``intact`` is the status after it."""
        u = jnp.zeros_like(x) if u is None else u
        inp = self._inputs(params, d, x, u, v, t, intact, nbrs, omega, springs, slot_bond)
        inp = dataclasses.replace(inp, stress=stress, fracture_test=fracture_test)
        tot = T.total(self, self.stress_terms if stress else self.terms, inp)
        return tot.force, tot

    def _inputs(self, params, d, x, u, v, t, intact, nbrs, omega, springs, slot_bond) -> T.Inputs:
        """:class:`jaxdem.terms.Inputs`, zeros where the granular state is not given."""
        ft, B = self.features, len(self.boundary_kinds)
        z3 = lambda *s: jnp.zeros(s + (3,), x.dtype)
        cap = nbrs.idx.shape[1] if ft.contacts else 0
        s = springs or T.Springs()
        fill = lambda a, on, *shape: (z3(*shape) if a is None else a) if on else a
        s = T.Springs(contact_tangential=fill(s.contact_tangential, ft.history and ft.contacts
                                              and ft.pair_friction, cap),
                      contact_rolling=fill(s.contact_rolling, ft.rolling and ft.contacts, cap),
                      wall_tangential=fill(s.wall_tangential, ft.history, B, self.n),
                      wall_rolling=fill(s.wall_rolling, ft.rolling, B, self.n))
        if ft.rotations and omega is None:
            omega = z3(self.n)
        if ft.exclusive and slot_bond is None:
            slot_bond = self.slot_bonds(nbrs.idx, d.bond.pairs)
        return T.Inputs(params=params, d=d, x0=x, u=u, v=v, t=t, intact=intact, nbrs=nbrs, omega=omega,
                        springs=s, slot_bond=slot_bond)

    def wall_kinematics(self, params: Params, b: int, t):
        """Velocity and reference point of boundary b at time t: it moves with
        wall_velocity while wall_motion[0] <= t < wall_motion[1], or by its motion
        table (:mod:`jaxdem.motion`)."""
        vel, shift = T.wall_motion(params, b, t, self.features.wall_tables)
        return vel, params.wall_origin[b] + shift

    def slot_bonds(self, idx, pairs=None):
        """The bond of each contact-list slot (pairs (2, capacity)), -1 where none.
        ``pairs``: the bond pairs (n_b, 2) (the topology's); default the model's."""
        p = jnp.asarray(self.a["pairs"] if pairs is None else pairs).astype(idx.dtype)
        return G.lookup_pairs(p[:, 0], p[:, 1], idx[0], idx[1])   # sorted by (i, j), i < j

    def fused_fracture(self, stress: bool = False) -> bool:
        """The bond kernel of the summed terms makes the fracture test (the fused
        kernels, which :func:`jaxdem.build.select_terms` picks for the sharp criterion)."""
        return T.bonds_kernel in (self.stress_terms if stress else self.terms)

    # ---------------------------------------------------------------- stepping
    def step(self, params: Params, d: Derived, st: State, *, stress: bool = False):
        """One leapfrog step (Eq. 11) from x_n, v_{n-1/2}:
        F_n = F(x_n, v_{n-1/2}); v_{n+1/2} = v_{n-1/2} + dt F_n / m; x_{n+1} = x_n + dt v_{n+1/2}.
        Bonds whose strain reached eps_c at x_n break before F_n is computed.

        Work of the non-conservative forces is booked so that the leapfrog kinetic
        energy of :meth:`observe` balances it exactly: that energy changes from step
        n-1 to n by dt (F_{n-1} + F_n) . v_{n-1/2} / 2, so step n adds dt F_n . v_n
        (v_n the mean of the half-step velocities) and observe() adds the half step
        dt F_n . v_{n-1/2} / 2 that closes the sum. Returns (new state,
        :class:`StepOutput`)."""
        dt, ft = params.dt, self.features
        nbrs, rebuilt = self.contact_list.update(st.x, st.nbrs, flag=True) if ft.contacts else (None, None)
        slots = Slots.of(st) if ft.slots else Slots()
        if slots.any():   # a rebuilt list: the slots' springs follow their particle pairs
            pairs = d.bond.pairs if ft.bonds else None
            slots = lax.cond(rebuilt, lambda s: self._carry_slots(st.nbrs.idx, nbrs.idx, s, pairs),
                             lambda s: s, slots)
        intact, fused = st.intact, self.fused_fracture(stress)
        if ft.bonds and not fused:
            intact = T.fracture_test(d.bond, st.x0, st.u, st.v, st.intact)
        springs = T.Springs(contact_tangential=slots.contact_tangential,
                            contact_rolling=slots.contact_rolling,
                            wall_tangential=st.wall_tangential, wall_rolling=st.wall_rolling)
        F, tot = self.forces(params, d, st.x0, st.v, st.t, intact, nbrs, u=st.u, stress=stress,
                             omega=st.omega, springs=springs, slot_bond=slots.contact_bond,
                             fracture_test=fused)
        intact, fr = tot.intact, st.fracture
        if ft.bonds:
            fr = fr + fracture.released(self, params, d, st, intact, tot.n_broken)
        if ft.multibody:
            fr = fr + fracture.released_multibody(self, params, d, st, intact, tot)
        v_half = st.v + dt * F * d.inv_mass[:, None]
        u_new = st.u + dt * v_half
        held_force = group_reaction = None
        if ft.constraints:
            v_half, u_new, held_force, group_reaction = self._constrain(params, d, st, F, v_half, u_new)
        w_half = w_mid = None
        if ft.rotations:   # Eq. 11 for the spins: w_{n+1/2} = w_{n-1/2} + dt T_n / I
            w_half = st.omega + dt * tot.torque * d.inv_inertia[:, None]
            w_mid = 0.5 * (st.omega + w_half)
        full = self._work_rates(d, tot, 0.5 * (st.v + v_half), w_mid, held_force)
        out = StepOutput(totals=tot, v_half=v_half, w_half=w_half, intact=intact, fracture=fr,
                         left_rates=self._work_rates(d, tot, st.v, st.omega, held_force),
                         group_reaction=group_reaction)
        slots = slots._replace(**{k: getattr(tot.springs, k) for k in ("contact_tangential", "contact_rolling")
                                  if getattr(slots, k) is not None})
        new = State(x0=st.x0, u=u_new, v=v_half, t=(st.step + 1) * dt,
                    step=st.step + 1, intact=intact,
                    dissipated=st.dissipated + dt * full[0],
                    boundary_work=st.boundary_work + dt * full[1],
                    external_work=st.external_work + dt * full[2], fracture=fr, nbrs=nbrs,
                    omega=w_half, wall_tangential=tot.springs.wall_tangential,
                    wall_rolling=tot.springs.wall_rolling, **slots._asdict())
        return new, out

    def prescribed(self, params: Params, d: Derived, t):
        """The constrained groups' prescribed displacement D(t) = int_0^t v on every
        particle (N, 3) [m] (zero off the groups; :mod:`jaxdem.motion`)."""
        _, D = tables_motion(params.group_time, params.group_velocity, t)
        D = jnp.concatenate([D, jnp.zeros((1, 3), D.dtype)])
        return D[d.constraint_group]

    def _constrain(self, params: Params, d: Derived, st: State, F, v_half, u_new):
        """The constraints of the groups in the leapfrog (Eq. 11): a held component gets
        u_{n+1} = D(t_{n+1}) exactly and v_{n+1/2} = (D(t_{n+1}) - D(t_n)) / dt, the
        prescribed motion (a clamp: D = 0, the particle stays exactly put). Returns
        (v_{n+1/2}, u_{n+1}, the constraint's force on the particles m (v_{n+1/2} -
        v_{n-1/2}) / dt - F_n on the held components (N, 3), the support reaction of each
        constrained group: minus its sum (Gc, 3), the force the particles put on the
        support, as a boundary's reaction)."""
        dt, held = params.dt, d.constraint_mask
        t0 = st.step.astype(v_half.dtype) * dt
        D0, D1 = self.prescribed(params, d, t0), self.prescribed(params, d, t0 + dt)
        v_half = jnp.where(held, (D1 - D0) / dt, v_half)
        u_new = jnp.where(held, D1, u_new)
        force = jnp.where(held, d.mass[:, None] * (v_half - st.v) / dt - F, 0.0)
        Gc = len(self.group_names)
        reaction = -jax.ops.segment_sum(force, d.constraint_group, num_segments=Gc + 1)[:Gc]
        return v_half, u_new, force, reaction

    def _carry_slots(self, old_idx, new_idx, slots: Slots, pairs=None) -> Slots:
        """The per-slot arrays for the list ``new_idx``: a pair kept from ``old_idx``
        keeps its springs (matched by particle pair, not by slot), a new pair starts
        at zero; the bond of each slot is looked up again."""
        at = G.lookup_pairs(old_idx[0], old_idx[1], new_idx[0], new_idx[1])
        valid = (at >= 0) & (new_idx[0] < self.n)
        carry = lambda a: None if a is None else jnp.where(valid[:, None], a[jnp.maximum(at, 0)], 0.0)
        return Slots(carry(slots.contact_tangential), carry(slots.contact_rolling),
                     None if slots.contact_bond is None else self.slot_bonds(new_idx, pairs))

    def with_neighbors(self, st: State, nbrs) -> State:
        """``st`` with the contact list ``nbrs`` (a regrown one, :meth:`ContactList.grow`),
        its per-slot springs carried over by particle pair."""
        slots = Slots.of(st) if self.features.slots else Slots()
        if slots.any():
            pairs = jnp.asarray(self.a["pairs"]) if self.features.bonds else None
            slots = _carry_jit(self, st.nbrs.idx, nbrs.idx, slots, pairs)
        return dataclasses.replace(st, nbrs=nbrs, **{k: v for k, v in slots._asdict().items() if v is not None})

    def _work_rates(self, d: Derived, tot: T.Totals, v, w=None, held_force=None):
        """(dissipation, boundary, external) power with particle velocities ``v`` (and
        angular velocities ``w``: every torque is booked as dissipative, the springs'
        stored part is moved to the elastic energy by :meth:`observe`). The boundary
        power includes the constraints' (``held_force``, :meth:`_constrain`): a driven
        group does work as a moving boundary does, a clamp none."""
        diss = tot.boundary_dissipation - jnp.sum(tot.dissipative * v)
        if w is not None:
            diss = diss - jnp.sum(tot.torque * w)
        loaded = self.features.loads or self.features.group_loads
        ext = jnp.sum(d.f_load * v) if loaded else jnp.zeros((), v.dtype)
        power = tot.boundary_power
        if held_force is not None:
            power = power + jnp.sum(held_force * v)
        return diss, power, ext

    def observe(self, params: Params, d: Derived, st: State) -> dict:
        """Frame data at step n: x_n, v_n = (v_{n-1/2} + v_{n+1/2}) / 2, the displacement
        u_n = x_n - x_0, the per-particle virial stress of Eq. 9
        (:mod:`jaxdem.stress`), the bonds intact after the fracture test at x_n, the
        number of broken bonds of each particle, and energies.

        ``kinetic`` is sum m |v_n|^2 / 2. ``kinetic_leapfrog`` is the integrator's own,
        sum m v_{n-1/2}.v_{n+1/2} / 2: with it the total energy of a linear system is
        conserved exactly and the work booking of :meth:`step` balances exactly, so
        energy balances use it. The two differ by O(dt^2) (by m a^2 dt^2 / 8)."""
        _, out = self.step(params, d, st, stress=True)
        tot, v_half = out.totals, out.v_half
        m = d.mass[:, None]
        broken = jnp.zeros(self.n, jnp.int32)
        if self.features.bonds:
            gone = (~out.intact).astype(jnp.int32)
            broken = broken.at[d.bond.i].add(gone).at[d.bond.j].add(gone)
        half = [0.5 * params.dt * r for r in out.left_rates]
        grav = -jnp.sum(m * st.x * params.gravity) if self.features.gravity else jnp.zeros((), st.x.dtype)
        v_n = 0.5 * (st.v + v_half)
        kin = 0.5 * jnp.sum(m * v_n * v_n)
        kin_lf = 0.5 * jnp.sum(m * st.v * v_half)
        extra = {}
        if self.features.rotations:   # + sum I w^2 / 2, in both forms
            inertia = 1.0 / d.inv_inertia[:, None]
            w_n = 0.5 * (st.omega + out.w_half)
            kin = kin + 0.5 * jnp.sum(inertia * w_n * w_n)
            kin_lf = kin_lf + 0.5 * jnp.sum(inertia * st.omega * out.w_half)
            extra["angular_velocity"] = w_n
        # the springs' stored energy is in "elastic"; the step booked their whole work
        # as dissipated, so it is taken out of that sum here
        return {"time": st.t, "position": st.x, "velocity": v_n, "displacement": st.u,
                "stress": tot.virial / d.volume[:, None, None], "broken_bonds": broken,
                "bond_intact": out.intact, "kinetic": kin, "kinetic_leapfrog": kin_lf,
                "elastic": tot.elastic, "gravity": grav,
                "dissipated": st.dissipated + half[0] - tot.spring_energy,
                "boundary_work": st.boundary_work + half[1], "external_work": st.external_work + half[2],
                "fracture": out.fracture, **extra}

    def health_probe(self, params: Params, d: Derived, st: State) -> dict:
        """The closest pair at x_n relative to the no-penetration barrier (a small
        reduction for :mod:`jaxdem.health`): ``closest`` = min r / r0 over the contact
        list's pairs and the intact bonds, r0 = r_ref - 2 alpha rbar the barrier's
        minimum distance (where it diverges, :mod:`jaxdem.potential`; its linear tail
        carries on to r = 0); ``closest_pair``: the two particles of that pair (none
        without contacts and bonds); ``contacts``: the unbonded pairs touching
        (r < R_i + R_j), the thermo line's and the file's contact count."""
        ft = self.features
        cands, touching = [], jnp.zeros((), jnp.int32)
        if ft.contacts:
            i, j = st.nbrs.idx[0], st.nbrs.idx[1]
            mask = i < self.n
            if ft.exclusive:   # an intact bond replaces its contact: checked as a bond
                sb = st.contact_bond
                mask = mask & ~((sb >= 0) & st.intact[jnp.maximum(sb, 0)])
            ic, jc = jnp.where(mask, i, 0), jnp.where(mask, j, 0)
            dx = relative_position(st.x0, st.u, ic, jc)
            r = jnp.sqrt(jnp.sum(dx * dx, axis=-1))
            law = T.pair_law(self, d, ic, jc)
            q = r / (2.0 * law.rbar * (1.0 - law.alpha))
            cands.append((jnp.where(mask, q, jnp.inf), ic, jc))
            touching = jnp.sum(mask & (r < 2.0 * law.rbar), dtype=jnp.int32)
        if ft.bonds:
            b = d.bond
            dx = relative_position(st.x0, st.u, b.i, b.j)
            r = jnp.sqrt(jnp.sum(dx * dx, axis=-1))
            q = r / (jnp.minimum(b.r_e, 2.0 * b.rbar) - 2.0 * b.alpha * b.rbar)
            cands.append((jnp.where(st.intact, q, jnp.inf), b.i, b.j))
        if not cands:
            return {"contacts": touching}
        q = jnp.concatenate([c[0] for c in cands])
        i = jnp.concatenate([c[1] for c in cands])
        j = jnp.concatenate([c[2] for c in cands])
        if q.shape[0] == 0:   # a list of no room yet (it grows after the chunk) and no bonds
            return {"closest": jnp.asarray(jnp.inf, st.x0.dtype), "closest_pair": jnp.zeros(2, jnp.int32),
                    "contacts": touching}
        k = jnp.argmin(q)
        return {"closest": q[k], "closest_pair": jnp.stack([i[k], j[k]]).astype(jnp.int32), "contacts": touching}

    def run_constants(self, d: Derived, state: State) -> Derived:
        """``d`` with what stays constant over a run of ``state`` (x0 never changes):
        the fused bond kernel's x0_i - x0_j (3, nb), which saves it gathering x0."""
        if not (self.features.bonds and self.native):
            return d
        b = d.bond
        d0 = jnp.transpose(state.x0[b.i] - state.x0[b.j])
        return dataclasses.replace(d, bond=dataclasses.replace(b, d0=d0))

    def run(self, params: Params, state: State, n_steps: int, topology: Topology) -> State:
        """``n_steps`` leapfrog steps in one ``lax.scan``: a pure function of
        (params, state, topology), to jit (``n_steps`` static), vmap or differentiate;
        ``topology``: :meth:`topology`. Check ``state.nbrs.did_buffer_overflow``
        afterwards (the runner does)."""
        d = self.run_constants(self.derived(params, topology), state)
        body = lambda s, _: (self.step(params, d, s)[0], None)
        return lax.scan(body, state, None, length=n_steps)[0]

    def chunk(self, params: Params, state: State, n_frames: int, steps_per_frame: int,
              steps_per_reaction: int, topology: Topology, active=None):
        """``n_frames`` blocks of ``steps_per_frame`` steps; a frame is observed at the
        start of every block and the boundary reactions are averaged over every
        ``steps_per_reaction`` steps. Returns (state, frames, reactions [k, B, 3]).
        ``topology``: :meth:`topology` (an argument, as of :meth:`run`).

        ``active`` (an integer, traced): only the first ``active`` blocks step, and the
        frames of blocks 0 to ``active`` are observed (the last of them is the state
        after the last step); the rest of the frames and reactions are zeros. So one
        compiled program serves every chunk of a run: the shorter last one, and the
        run's last frame (``active`` = 0), as the runner uses it. Each frame carries
        :meth:`health_probe` too."""
        d = self.run_constants(self.derived(params, topology), state)
        n_sub = steps_per_frame // steps_per_reaction

        def sample(s, _):
            def one(carry, _):
                s2, out = self.step(params, d, carry)
                return s2, out.reaction
            s, r = lax.scan(one, s, None, length=steps_per_reaction)
            return s, jnp.mean(r, axis=0)

        def observe(s):
            frame = self.observe(params, d, s)
            frame.update(self.health_probe(params, d, s))   # jaxdem.health's overlap check
            return frame

        steps = lambda s: lax.scan(sample, s, None, length=n_sub)

        def block(s, k):
            if active is None:
                frame = observe(s)
                s, r = steps(s)
                return s, (frame, r)
            zeros = lambda shapes: jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
            frame = lax.cond(k <= active, observe, lambda s: zeros(jax.eval_shape(observe, s)), s)
            s, r = lax.cond(k < active, steps, lambda s: (s, zeros(jax.eval_shape(steps, s)[1])), s)
            return s, (frame, r)

        state, (frames, reac) = lax.scan(block, state, jnp.arange(n_frames))
        return state, frames, reac.reshape((n_frames * n_sub,) + reac.shape[2:])


def _start(model: Model, params: Params, st: State, topology: Topology) -> State:
    """v_{-1/2} = v_0 - dt/2 F(x_0, v_0) / m."""
    d = model.derived(params, topology)
    _, out = model.step(params, d, st)
    # step() gave v_{+1/2} from v_0 passed as v_{-1/2}: dt F_0 / m = v_half - v_0
    st = dataclasses.replace(st, v=st.v - 0.5 * (out.v_half - st.v))
    if model.features.constraints:   # held components: v_{-1/2} = (D(0) - D(-dt)) / dt
        D = model.prescribed(params, d, -params.dt)
        st = dataclasses.replace(st, v=jnp.where(d.constraint_mask, -D / params.dt, st.v))
    if model.features.rotations:   # w_{-1/2} = w_0 - dt/2 T_0 / I likewise
        st = dataclasses.replace(st, omega=st.omega - 0.5 * (out.w_half - st.omega))
    # work accumulators start at -dt/2 F_0 . v_{-1/2}, so that they read 0 at step 0
    _, out = model.step(params, d, st)
    w = [-0.5 * params.dt * r for r in out.left_rates]
    return dataclasses.replace(st, dissipated=w[0], boundary_work=w[1], external_work=w[2])


_slot_bonds_jit = jax.jit(lambda model, idx, pairs: model.slot_bonds(idx, pairs), static_argnums=0)
_mass_jit = jax.jit(lambda model, params, topo: model.derived(params, topo).mass, static_argnums=0)
_carry_jit = jax.jit(lambda model, old, new, slots, pairs: model._carry_slots(old, new, slots, pairs),
                     static_argnums=0)

