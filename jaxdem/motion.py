"""Prescribed motion from a table of (t, velocity): boundaries (``motion``) and
particle groups with a prescribed velocity (:class:`jaxdem.scene.Group`).

A table ``[[t_0, vx, vy, vz], [t_1, ...], ...]`` (times strictly increasing) gives a
piecewise-linear velocity v(t): linear between rows, the first row's velocity before
t_0 and the last row's after the last time. The displacement is its exact integral
from t = 0, D(t) = int_0^t v(s) ds (piecewise quadratic), so a boundary or a driven
particle is where the table puts it at every step, not where a sum of steps does.

The law is written here once, in JAX (traced time, tables as arrays: jit, vmap and
grad go through it); the host side pads tables to one length (:func:`pad_tables`) and
writes a constant velocity between a start and an end time as a table
(:func:`constant_table`), whose jumps are rows of equal time.
"""
from __future__ import annotations

import math

import numpy as np

import jax
import jax.numpy as jnp


def table_motion(times, vel, t):
    """(v(t), D(t)) of one table: ``times`` [K] (non-decreasing, K >= 2), ``vel``
    [K, 3] [m/s], ``t`` a scalar [s]. Between rows v is linear; before the first time
    and after the last it is the end row's; D(t) = int_0^t v (exact). A pair of rows of
    equal time is a jump of the velocity (the later row holds from that time on)."""
    times, vel = jnp.asarray(times), jnp.asarray(vel)
    K = times.shape[0]
    dt_seg = times[1:] - times[:-1]                              # [K-1]
    area = 0.5 * (vel[1:] + vel[:-1]) * dt_seg[:, None]          # int over each segment
    cum = jnp.concatenate([jnp.zeros((1, 3), vel.dtype), jnp.cumsum(area, axis=0)])   # int_{t_0}^{t_k}

    def from_t0(s):
        """(v(s), int_{t_0}^{s} v) for a scalar s."""
        sc = jnp.clip(s, times[0], times[-1])
        k = jnp.clip(jnp.searchsorted(times, sc, side="right") - 1, 0, K - 2)
        h = dt_seg[k]
        tau = sc - times[k]
        slope = jnp.where(h > 0, (vel[k + 1] - vel[k]) / jnp.where(h > 0, h, 1.0), 0.0)
        v_in = jnp.where(h > 0, vel[k] + slope * tau, vel[k + 1])
        d_in = cum[k] + vel[k] * tau + 0.5 * slope * tau * tau
        before, after = jnp.minimum(s - times[0], 0.0), jnp.maximum(s - times[-1], 0.0)
        v = jnp.where(s < times[0], vel[0], jnp.where(s >= times[-1], vel[-1], v_in))
        return v, d_in + vel[0] * before + vel[-1] * after

    v, d = from_t0(t)
    _, d0 = from_t0(jnp.zeros((), times.dtype))
    return v, d - d0


def tables_motion(times, vel, t):
    """:func:`table_motion` of B tables at once: ``times`` [B, K], ``vel`` [B, K, 3];
    returns ([B, 3], [B, 3])."""
    return jax.vmap(table_motion, in_axes=(0, 0, None))(times, vel, t)


@jax.jit
def displacements(times, vel, t):
    """D(t) [len(t), 3] of one table at the times ``t`` [len(t)] (compiled once per
    shape: the host's evaluation of the step's law, e.g. for jaxdem.health)."""
    return jax.vmap(lambda s: table_motion(times, vel, s)[1])(t)


def constant_table(velocity, start: float = 0.0, end: float | None = None) -> np.ndarray:
    """The table [[t, vx, vy, vz], ...] of a constant ``velocity`` from ``start`` to
    ``end`` (None: for ever), at rest otherwise (the jumps as rows of equal time)."""
    v = np.asarray(velocity, np.float64)
    z = np.zeros(3)
    rows = [[start, *z], [start, *v]]
    if end is None or math.isinf(end):
        rows.append([start + 1.0, *v])
    else:
        rows += [[end, *v], [end, *z]]
    return np.asarray(rows, np.float64)


def pad_tables(tables) -> tuple[np.ndarray, np.ndarray]:
    """(times [B, K], velocities [B, K, 3]) of tables of any lengths (a one-row table
    is a constant velocity): each is extended to the longest (at least 2 rows) by rows
    of its last velocity, 1 s apart after its last time, which change nothing."""
    tables = [np.asarray(t, np.float64).reshape(-1, 4) for t in tables]
    K = max([2] + [len(t) for t in tables])
    out = np.zeros((len(tables), K, 4))
    for b, t in enumerate(tables):
        extra = K - len(t)
        pad = np.repeat(t[-1:], extra, axis=0)
        pad[:, 0] = t[-1, 0] + np.arange(1, extra + 1)
        out[b] = np.concatenate([t, pad])
    return out[..., 0], out[..., 1:]
