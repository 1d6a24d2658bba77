"""A small pile in a quasi-2D slot: static friction holds a heap, Eq. 5 does not.

Scene: 80 grains (d = 10 mm, radii +-10 %, rho = 2500 kg/m^3, E = 5e4 Pa,
lambda_d = 0.3) on a jittered square stack 8 wide and 10 high against a frictionless
left wall, in a slot one grain wide (two frictionless planes 1.12 R from the mid
plane), on a rough floor (mu = 0.8). A square stack of discs is unstable: it collapses
to the right into a half-heap within ~0.6 s (the run lasts 1.2 s); the end wall 0.4 m away (frictionless)
only catches grains that roll along the floor.

Physics checked (the numbers are from runs of this scene, float32; the bounds leave
factors of 2.8 to 100 of margin against them, and the rest/creep bounds separate the
two models: the Eq. 5 pile fails the history bounds and vice versa):

* Cundall-Strack history friction with rotations (``run.tangential = "history"``)
  and rolling resistance: the collapsed pile comes to rest: in the last 0.15 s the
  median grain speed stays below V_REST = 2 mm/s (0.2 d/s; a few grains rolling
  along the floor are ignored; measured 0.7 mm/s at most) and the centre of mass
  drops by less than 0.005 d (measured: 5e-5 d and -2e-5 d). Static tangential and rolling springs carry the shear
  load of the slope. (Without rolling resistance, spheres on a flat floor keep
  rolling away and the pile spreads for a long time: docs/granular.md.)
* The slope it keeps grows with the rolling friction: with mu_r = 0.5 the centre of
  mass rests higher and the runout (front of the pile) is shorter than with
  mu_r = 0.15, by more than 0.1 d and one grain diameter (measured: 0.92 d and 5.4 d).

Run time: ~95 s on a shared 2-core machine, nearly all of it XLA compilation (one
sweep for the two history members, one run for Eq. 5); the 80 grains take ~3300
steps each.
* Eq. 5 (the paper's friction, T = -min(eta |u_t|, mu |P|) t, no rotations) has no
  static branch: a tangential force needs a sliding velocity, so the same pile keeps
  creeping: over the same window its centre of mass keeps dropping, by more than
  0.01 d (measured: 0.032 d) and more than three times as much as the history pile
  with the same mu and the weaker rolling resistance (measured: ~600 times), and its
  median grain speed stays above V_REST (measured: 12 mm/s).
"""
from __future__ import annotations

import numpy as np
import pytest

import jaxdem as jd

# the module's piles are built once, on one worker
pytestmark = pytest.mark.xdist_group("test_heap")

R = 0.005
D = 2 * R
YOUNG = 5e4           # stiffness ratio k_n d / (m g) ~ 600: overlaps ~0.2 % of d under the pile's weight
T_END = 1.2
WINDOW = 0.15         # the last WINDOW seconds are "after settling"
V_REST = 2e-3         # [m/s], bound on the median grain speed of a pile at rest


def slot_pile(mu=0.5, mu_r=0.0, tangential="history", rotations=True, nx=8, nz=10, t_end=T_END):
    rng = np.random.default_rng(1)
    g = np.stack(np.meshgrid(np.arange(nx), np.arange(nz), indexing="ij"), -1).reshape(-1, 2)
    sp = 2.25 * R
    pos = np.zeros((len(g), 3))
    pos[:, 0] = 1.15 * R + g[:, 0] * sp + rng.uniform(-0.1, 0.1, len(g)) * R
    pos[:, 2] = 1.15 * R + g[:, 1] * sp
    rad = R * rng.uniform(0.9, 1.1, len(g))
    mat = jd.Material("g", density=2500.0, young=YOUNG, friction=mu, damping_ratio=0.3, rolling_friction=mu_r)
    walls = [jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=YOUNG, friction=0.8),
             jd.Plane("left", point=(0, 0, 0), normal=(1, 0, 0), young=YOUNG),
             jd.Plane("end", point=(0.4, 0, 0), normal=(-1, 0, 0), young=YOUNG),
             jd.Plane("front", point=(0, -1.12 * R, 0), normal=(0, 1, 0), young=YOUNG),
             jd.Plane("back", point=(0, 1.12 * R, 0), normal=(0, -1, 0), young=YOUNG)]
    # the stability rule alone (contact_steps = 0), as examples/heap_study.py: a pile at
    # rest, not collisions; the default would take about 21x the steps
    run = jd.Run(t_end=t_end, gravity=(0, 0, -9.81), frame_interval=0.025, tangential=tangential,
                 rotations=rotations, dt_safety=0.9, contact_steps=0)
    body = jd.Body("pile", "g", lattice="explicit", positions=pos, radii=rad)
    return jd.Scene([mat], [body], walls, run=run, name="slot-pile")


def measures(time, pos, vel):
    """Centre-of-mass height, runout (third-largest x: robust to one or two grains
    rolling off) and, over the last WINDOW: the drop of the centre of mass, the
    median grain speed (robust to the few grains that roll along the floor) and the
    largest one."""
    zc = pos[:, :, 2].mean(axis=1)
    w = time >= time[-1] - WINDOW - 1e-9
    k0 = int(np.nonzero(w)[0][0])
    speed = np.linalg.norm(vel[w], axis=2)
    return {"zc": float(zc[-1]), "runout": float(np.sort(pos[-1, :, 0])[-3]),
            "drop_window": float(zc[k0] - zc[-1]), "median_speed_window": float(np.median(speed, axis=1).max()),
            "vmax_window": float(speed.max())}


@pytest.fixture(scope="module")
def history_runs():
    """mu_r = 0.15 and 0.5 as one compiled sweep (one compilation for both)."""
    res = jd.sweep(slot_pile(mu_r=0.15), {"g.rolling_friction": [0.15, 0.5]})
    f = res.frames
    out = [measures(np.asarray(f["time"]), np.asarray(f["position"][s]), np.asarray(f["velocity"][s]))
           for s in range(2)]
    print("history mu_r = 0.15, 0.5:", out)
    return out


@pytest.fixture(scope="module")
def eq5_run():
    res = jd.simulate(slot_pile(tangential="eq5", rotations=False))
    f = res.frames
    out = measures(f["time"], f["position"], f["velocity"])
    print("eq5:", out)
    return out


def test_history_pile_comes_to_rest(history_runs):
    for m in history_runs:
        assert m["median_speed_window"] < V_REST, m
        assert abs(m["drop_window"]) < 0.005 * D, m
        # it did collapse (a stack standing still would not test friction on a slope)
        assert m["runout"] > 8 * 2.25 * R + 2 * D, m


def test_rolling_resistance_keeps_a_steeper_pile(history_runs):
    free, resisted = history_runs
    assert resisted["zc"] > free["zc"] + 0.1 * D, (free, resisted)
    assert resisted["runout"] < free["runout"] - D, (free, resisted)


def test_eq5_pile_keeps_creeping(eq5_run, history_runs):
    m = eq5_run
    assert m["drop_window"] > 0.01 * D, m
    assert m["median_speed_window"] > V_REST, m     # its grains are not at rest
    assert m["drop_window"] > 3 * abs(history_runs[0]["drop_window"]), (m, history_runs[0])


if __name__ == "__main__":   # the measured numbers behind the bounds
    import time
    t0 = time.time()
    res = jd.sweep(slot_pile(mu_r=0.15), {"g.rolling_friction": [0.15, 0.5]})
    f = res.frames
    for s in range(2):
        print("history", s, measures(np.asarray(f["time"]), np.asarray(f["position"][s]), np.asarray(f["velocity"][s])))
    r = jd.simulate(slot_pile(tangential="eq5", rotations=False))
    print("eq5", measures(r.frames["time"], r.frames["position"], r.frames["velocity"]), time.time() - t0)
