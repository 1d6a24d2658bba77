"""Differentiable rollouts for inverse problems (docs/inverse.md): gradients of scene outputs
with respect to the parameters, in reverse mode with checkpointing and in forward mode.

    from jaxdem import inverse as inv
    nbrs = model.init_state(p0, neighbor_capacity=4 * model.n).nbrs   # allocate once, outside
    topo = model.topology()          # the scene's fixed arrays (an argument, see rollout)
    def loss(theta):
        p = inv.with_params(p0, model, friction=theta)
        st, hist = inv.rollout(model, p, model.init_state(p, nbrs=nbrs), 4000, topo,
                               record=inv.draft(model, "blade"), every=20, checkpoint="sqrt")
        return jnp.mean(hist)
    g = jax.grad(loss)(0.1)

:func:`rollout` runs the leapfrog of Eq. 11 (``Model.step``) in a nested ``lax.scan``:
an outer scan over segments of ``checkpoint`` steps whose body, the inner scan over
one segment, is wrapped in ``jax.checkpoint``. Reverse mode then stores the state at
the n / L segment starts and, while it runs back through one segment, the L steps'
residuals of that segment only: memory ~ (n / L) S + L R (S the state, R one step's
residuals), minimal, O(sqrt(n)), for L ~ sqrt(n S / R) ("sqrt" takes L = sqrt(n)),
for about one extra forward pass of compute. Without checkpointing (``checkpoint=None``)
reverse mode stores every step's residuals: O(n). Measured in docs/inverse.md.

Outputs are recorded every ``every`` steps by a function
``record(params, d, state, aux) -> pytree`` of the state after a step, the step's
:class:`~jaxdem.state.StepOutput` ``aux`` (the terms at the state before it:
``aux.reaction``, ``aux.totals.elastic``, ...) and ``d = model.derived(params, topology)``; the recorded value is the mean over the ``every`` steps
(``reduce="mean"``, what the runner does for reactions) or the value at the last of
them (``reduce="last"``). Ready-made records: :func:`reaction`, :func:`draft`,
:func:`energies`, :func:`positions`, :func:`velocities`, :func:`broken_bonds`; combine
them with :func:`combine`.

``truncate=W`` cuts the gradient of the carried state every W steps
(``lax.stop_gradient`` at the window starts: truncated back-propagation through time).
The forward run is unchanged; the gradient of an output recorded in a window reaches
the parameters only through that window's steps (and not the initial state beyond the
first window). This bounds the growth of gradients with the horizon in chaotic
granular flow (docs/inverse.md, "Gradient health") at the price of a bias; with
W >= n_steps the gradient is exact.

The contact neighbour list is a jax-md list updated inside the scan (differentiable:
pair indices carry no gradient). Allocate it outside any transformation
(``model.init_state(params, neighbor_capacity=...)``) with room for the whole run, pass
``nbrs=`` to a traced ``init_state``, and check :func:`check_neighbors` on the final
state of a forward run with the same parameters: a list that overflowed drops pairs.
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

import jax
import jax.numpy as jnp
from jax import lax

from . import potential
from .contacts import bond_geometry, bond_vectors

Record = Callable[[Any, dict, Any, dict], Any]


# ---------------------------------------------------------------------- parameters
def with_params(params, model=None, **values):
    """``params`` with fields replaced, by name.

    A value is a scalar or array broadcast to the field's shape (``friction=0.3``:
    every material), or a dict from index or name to value (``e_prime={"concrete":
    3e10}``, ``wall_velocity={"blade": [0.1, 0, 0]}``; names need ``model``: material
    names for per-material fields, boundary names for ``wall_*``). The pseudo-field
    ``E`` sets ``young`` and ``e_prime`` together (a material whose ``bar_modulus`` is
    None, E' = E: E sets both the bar stiffness of Eq. 3 and eps_c = f_t / E).
    Traceable: values may be tracers."""
    import dataclasses
    if "E" in values:
        e = values.pop("E")
        values = {"young": e, "e_prime": e, **values}
    out = {}
    for name, v in values.items():
        old = getattr(params, name)
        if isinstance(v, dict):
            new = old
            for k, val in v.items():
                idx = _index(model, name, k)
                new = new.at[idx].set(jnp.asarray(val, old.dtype))
        else:
            new = jnp.broadcast_to(jnp.asarray(v, old.dtype), old.shape)
        out[name] = new
    return dataclasses.replace(params, **out)


def _index(model, field, key):
    if isinstance(key, (int, np.integer)):
        return int(key)
    if model is None:
        raise ValueError(f"with_params: a name ({key!r}) needs the model")
    if field.startswith("wall_"):
        return model.boundary_names.index(key)
    return [m.name for m in model.scene.materials].index(key)


# ---------------------------------------------------------------------- rollout
def _float_leaves_stop(tree, cut):
    """Leaves of ``tree`` with their gradient cut where ``cut`` (a traced bool)."""
    def f(a):
        if isinstance(a, jax.Array) and jnp.issubdtype(a.dtype, jnp.inexact):
            return jnp.where(cut, lax.stop_gradient(a), a)
        return a
    return jax.tree_util.tree_map(f, tree)


def segment_length(n_steps: int, every: int = 1, checkpoint="sqrt") -> int | None:
    """Steps per checkpointed segment: None (no checkpointing), ``"sqrt"``
    (every x round(sqrt(n_steps / every)), at least ``every``), or an int (rounded
    down to a multiple of ``every``, at least ``every``)."""
    if checkpoint is None or checkpoint is False:
        return None
    n_samples = n_steps // every
    if checkpoint == "sqrt":
        return every * max(1, int(round(math.sqrt(n_samples))))
    q = int(checkpoint)
    if q < 1:
        raise ValueError(f"checkpoint: a segment length >= 1, got {checkpoint!r}")
    return every * max(1, q // every)


def rollout(model, params, state, n_steps: int, topology, *, record: Record | None = None,
            every: int = 1, reduce: str = "mean", checkpoint="sqrt",
            truncate: int | None = None):
    """``n_steps`` leapfrog steps (Eq. 11) from ``state`` with the scene's ``topology``
    (``model.topology()``, an argument as of ``Model.run``); returns (final state, history).

    ``history`` stacks ``record`` (see the module docstring) over the
    n_steps / every samples (None without ``record``); n_steps must be a multiple of
    ``every``. ``checkpoint``: steps per rematerialised segment (an int), ``"sqrt"``
    or None (plain scan, O(n) reverse-mode memory). ``truncate``: a window of W steps
    (a multiple of ``every``) after which the gradient of the carried state is cut; it
    may be a traced integer (one compiled program for every window length).
    The forward values are those of ``model.run`` whatever the options (the same
    steps in the same order; to round-off, as XLA may fuse the nested scan
    differently)."""
    _check_rollout(n_steps, every, reduce, truncate)
    d = model.derived(params, topology)
    n_samples = n_steps // every
    sample = _sampler(model, params, d, record, every, reduce, truncate)
    L = segment_length(n_steps, every, checkpoint)
    if L is None or L >= n_steps:
        return lax.scan(sample, state, jnp.arange(n_samples))
    return _segmented(sample, state, n_samples, L // every)


def _check_rollout(n_steps: int, every: int, reduce: str, truncate) -> None:
    """Refuse a step count or a truncation window that is not a multiple of ``every``
    and an unknown ``reduce``."""
    if n_steps % every:
        raise ValueError(f"n_steps ({n_steps}) must be a multiple of every ({every})")
    if reduce not in ("mean", "last"):
        raise ValueError(f"reduce: 'mean' or 'last', got {reduce!r}")
    if isinstance(truncate, (int, np.integer)) and (truncate < every or truncate % every):
        raise ValueError(f"truncate ({truncate}) must be a multiple of every ({every})")


def _sampler(model, params, d, record: Record | None, every: int, reduce: str, truncate):
    """The scan body of one record interval of :func:`rollout`: ``every`` steps, the
    gradient of the carried state cut at a ``truncate`` window's start, and the
    interval's record (its mean or its last value)."""
    step = lambda s: model.step(params, d, s)

    def sample(s, g):
        """One record interval; g = index of the sample (for truncation)."""
        if truncate is not None:
            s = _float_leaves_stop(s, (g > 0) & ((g * every) % truncate == 0))
        if record is None:
            s = lax.scan(lambda c, _: (step(c)[0], None), s, None, length=every)[0]
            return s, None
        if reduce == "last":
            if every > 1:
                s = lax.scan(lambda c, _: (step(c)[0], None), s, None, length=every - 1)[0]
            s2, aux = step(s)
            return s2, record(params, d, s2, aux)

        def body(c, _):
            c2, aux = step(c)
            return c2, record(params, d, c2, aux)
        s, ys = lax.scan(body, s, None, length=every)
        return s, jax.tree_util.tree_map(lambda y: jnp.mean(y, axis=0), ys)
    return sample


def _segmented(sample, state, n_samples: int, q: int):
    """``n_samples`` of ``sample`` in checkpointed segments of ``q`` samples (an outer
    scan over segments whose body, ``jax.checkpoint``-ed, scans one segment), the
    remainder in one more; returns (final state, the stacked history)."""
    n_seg, rem = divmod(n_samples, q)

    def segment(s, k, length):
        return lax.scan(sample, s, k * q + jnp.arange(length))
    seg = jax.checkpoint(lambda s, k: segment(s, k, q), prevent_cse=False)
    state, hist = lax.scan(seg, state, jnp.arange(n_seg))
    if hist is not None:
        hist = jax.tree_util.tree_map(lambda h: h.reshape((n_seg * q,) + h.shape[2:]), hist)
    if rem:
        last = jax.checkpoint(lambda s: segment(s, n_seg, rem), prevent_cse=False)
        state, h2 = last(state)
        if hist is not None:
            hist = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), hist, h2)
    return state, hist


def check_neighbors(state) -> None:
    """Raise if the contact list of a (concrete, forward-run) state overflowed: pairs
    were dropped and the run, and its gradient, are wrong. Reallocate with a larger
    ``neighbor_capacity``."""
    nb = getattr(state, "nbrs", None)
    if nb is not None and bool(nb.did_buffer_overflow):
        raise RuntimeError("the contact neighbour list overflowed during the rollout: allocate it "
                           "with a larger neighbor_capacity (model.init_state(params, "
                           "neighbor_capacity=...))")


# ---------------------------------------------------------------------- records
def combine(**records: Record) -> Record:
    """A record returning a dict of several records' outputs."""
    return lambda p, d, s, aux: {k: r(p, d, s, aux) for k, r in records.items()}


def reaction(model, name: str, component: int | None = None) -> Record:
    """The reaction of boundary ``name`` [N]: the force the particles exert on it
    (minus the sum of its wall forces, Eq. 10's boundary term), all three components
    or one."""
    b = model.boundary_names.index(name)
    if component is None:
        return lambda p, d, s, aux: aux.reaction[b]
    return lambda p, d, s, aux: aux.reaction[b, component]


def draft(model, name: str = "blade", axis: int = 0, sign: float = -1.0) -> Record:
    """The draft force of a blade [N]: ``sign`` x its reaction along ``axis`` (the
    soil pushes a blade moving along +x back, along -x: sign -1 makes the draft positive,
    as in examples/granular_cutting.py)."""
    r = reaction(model, name, axis)
    return lambda p, d, s, aux: sign * r(p, d, s, aux)


def positions(indices=None, axis: int | None = None) -> Record:
    """Positions x_{n+1} [m] of the particles ``indices`` (all by default), optionally
    one coordinate."""
    def f(p, d, s, aux):
        x = s.x if indices is None else s.x[jnp.asarray(indices)]
        return x if axis is None else x[..., axis]
    return f


def velocities(indices=None, axis: int | None = None) -> Record:
    """Velocities v_{n+1/2} [m/s] (leapfrog half step) of the particles ``indices``."""
    def f(p, d, s, aux):
        v = s.v if indices is None else s.v[jnp.asarray(indices)]
        return v if axis is None else v[..., axis]
    return f


def energies(model) -> Record:
    """Energies [J] after a step: ``kinetic`` sum m |v_{n+1/2}|^2 / 2 (the half-step
    velocity, O(dt) from the frame value of ``Model.observe``), ``elastic`` (of the
    configuration x_n the step's forces were evaluated at), and the cumulative
    ``dissipated``, ``boundary_work``, ``external_work`` and ``fracture`` of the state.
    For the exactly balanced frame energies record ``Model.observe`` instead (it costs a
    second force evaluation per recorded step)."""
    def f(p, d, s, aux):
        return {"kinetic": 0.5 * jnp.sum(d.mass[:, None] * s.v * s.v),
                "elastic": aux.totals.elastic, "dissipated": s.dissipated,
                "boundary_work": s.boundary_work, "external_work": s.external_work,
                "fracture": s.fracture}
    return f


def bond_strain(model, d, state):
    """eps of every bond at the state's positions (Eq. 3's bar strain, from the bond's
    reference vector and displacement difference: the bond term's, without cancellation,
    :func:`jaxdem.contacts.bond_geometry`)."""
    b = d.bond
    d0, du, _ = bond_vectors(state.x0, state.u, state.v, b.i, b.j)
    return potential.strain_of_stretch(bond_geometry(d0, du, b.dX, b.r_e)[2])


def broken_bonds(model) -> Record:
    """The number of broken bonds: sum over bonds of 1 - h(eps) for an intact bond and 1
    for a broken one, h the damage surrogate's softening (``potential.softening``,
    Material.damage_band). With the surrogate on this count is smooth in the
    parameters (a bond in its band counts as partly broken, 1 - h in [0, 1]); with the
    sharp criterion (band 0, h = 1 below eps_c) it is the integer count, whose gradient
    is zero."""
    def f(p, d, s, aux):
        if not model.features.bonds:
            return jnp.zeros((), s.u.dtype)
        b = d.bond
        h = potential.softening(bond_strain(model, d, s), b.eps_c, b.band)
        return jnp.sum(jnp.where(s.intact, 1.0 - h, 1.0))
    return f


# ---------------------------------------------------------------------- measurement
def compiled_memory(fn, *args) -> dict:
    """XLA's memory analysis of ``jax.jit(fn)`` compiled for ``args`` (deterministic,
    nothing is run): temp (the working memory, where reverse mode keeps its
    residuals), argument and output bytes."""
    m = jax.jit(fn).lower(*args).compile().memory_analysis()
    return {"temp_bytes": int(m.temp_size_in_bytes), "argument_bytes": int(m.argument_size_in_bytes),
            "output_bytes": int(m.output_size_in_bytes)}


def gauss_newton_sigma(jac, sigma: float):
    """Standard deviations of least-squares estimates, sqrt(diag(sigma^2 (J^T J)^-1)),
    J the jacobian of the residuals (before division by the noise) with respect to the
    parameters and ``sigma`` the noise of one residual: the error that noise implies
    (linearised, Gauss-Newton). Also returns the covariance."""
    J = np.asarray(jac, np.float64).reshape(-1, np.asarray(jac).shape[-1])
    cov = sigma ** 2 * np.linalg.inv(J.T @ J)
    return np.sqrt(np.diag(cov)), cov
