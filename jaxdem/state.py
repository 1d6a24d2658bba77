"""The typed structures a run carries: the parameters (:class:`Params`), the dynamic
state (:class:`State`), what a step returns beside it (:class:`StepOutput`) and the
contact list's per-slot arrays (:class:`Slots`). The functions that make and advance
them are :class:`jaxdem.model.Model`'s; :mod:`jaxdem.model` re-exports these names.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import terms as T
from .coefficients import MATERIAL_PARAMS
from .derive import pytree_dataclass

#: per-boundary parameters [B] (wall_velocity, wall_origin, wall_shape: [B, 3];
#: wall_motion: [B, 2]) and the global ones
BOUNDARY_PARAMS = ("wall_young", "wall_friction", "wall_damping", "wall_viscosity", "wall_velocity",
                   "wall_origin", "wall_shape", "wall_motion", "wall_time", "wall_table")
#: per group: the force [G, 3]; per constrained group its motion table [Gc, K], [Gc, K, 3]
GROUP_PARAMS = ("group_force", "group_time", "group_velocity")
GLOBAL_PARAMS = ("gravity", "global_damping", "load_force", "dt")

Params = jax.tree_util.register_dataclass(dataclasses.make_dataclass(
    "Params", [(p.name, Any) for p in MATERIAL_PARAMS]
    + [(k, Any) for k in BOUNDARY_PARAMS + GROUP_PARAMS + GLOBAL_PARAMS],
    namespace={"__module__": __name__}))
Params.__doc__ = """Every continuous parameter of a run, as arrays: gradients and vmap reach them.

Per material [M]: the fields of :data:`jaxdem.coefficients.MATERIAL_PARAMS`, named as
the :class:`jaxdem.scene.Material` attributes they come from (e_prime is E').
Per boundary [B]: wall_young, wall_friction, wall_damping and wall_viscosity (negative:
the particle material's value), wall_velocity [B, 3], wall_origin [B, 3] (plane point
or box centre at t = 0), wall_shape [B, 3] (plane normal or box half size), wall_motion
[B, 2] (start and end time of the motion), and where a boundary has a motion table
every boundary's motion as a table (wall_time [B, K], wall_table [B, K, 3],
:mod:`jaxdem.motion`; [B, 0] otherwise). Per group (:class:`jaxdem.scene.Group`):
group_force [G, 3]; per constrained group its motion table group_time [Gc, K] and
group_velocity [Gc, K, 3]. Global: gravity [3], global_damping,
load_force [L, 3], and dt, the time step: the one source of the step's dt, of the step
count of a run and of its times."""


@pytree_dataclass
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

    What the step reads and never changes (materials, radii, volumes, bond pairs, ...)
    is not state: it is the topology (:meth:`jaxdem.model.Model.topology`), an
    argument of its own of the compiled run (:meth:`jaxdem.model.Model.run`), shared
    by the members of a batch."""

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

    @property
    def x(self):
        """Positions x_n = x0 + u."""
        return self.x0 + self.u


class StepOutput(NamedTuple):
    """What a step returns beside the new state: the summed terms at x_n
    (:class:`jaxdem.terms.Totals`), v_{n+1/2} (and w_{n+1/2}), the bond status and the
    fracture energy after the step, and the (dissipation, boundary, external) work
    rates with v_{n-1/2} (the half step :meth:`jaxdem.model.Model.observe` books)."""

    totals: T.Totals
    v_half: Any
    w_half: Any
    intact: Any
    fracture: Any
    left_rates: tuple
    group_reaction: Any = None

    @property
    def reaction(self):
        """Boundary reactions (B, 3) [N] at x_n, followed by the constrained groups'
        support reactions (Gc, 3) where the scene has them (:attr:`jaxdem.model.Model.reaction_names`)."""
        if self.group_reaction is None:
            return self.totals.reaction
        return jnp.concatenate([self.totals.reaction, self.group_reaction])


class Slots(NamedTuple):
    """The state's per-slot arrays of the contact list (None: not carried)."""

    contact_tangential: Any = None
    contact_rolling: Any = None
    contact_bond: Any = None

    @classmethod
    def of(cls, st) -> "Slots":
        return cls(st.contact_tangential, st.contact_rolling, st.contact_bond)

    def any(self) -> bool:
        return any(a is not None for a in self)
