"""The default time step resolves contacts: one binary collision at the default dt has
the restitution the model promises.

Reference: the clipped linear spring-dashpot (docs/model.md), e = exp(-zeta (pi - 2
arcsin zeta) / sqrt(1 - zeta^2)) (jaxdem.coefficients.restitution; tests/test_contact.py
checks the same model by root-finding the clip) and its collision duration
t_c = (pi - 2 arcsin zeta) / omega_d. The default dt gives every contact kind
8 + 400 zeta steps per collision (jaxdem.timestep.contact_steps_needed), which
calibration/contact_steps.py measured to hold |e / e_model - 1| <= 0.79 % over 16 onset
phases in both precisions (docs/speed-accuracy.md, "Steps per contact"); the tests take
one phase and the issue's 1 %. At the stability rule alone (dt_safety x limit) a sphere
on a plane spans about 3 steps and the error reaches 25 %."""
import dataclasses
import warnings

import numpy as np
import pytest

import jax

import jaxdem as jd
from jaxdem.build import reaction_samples
from jaxdem import coefficients as K
from jaxdem.errors import AccuracyWarning
from conftest import grain, two_spheres

R, V, E = 0.01, 0.01, 1.0e7
ZETAS = (0.0, 0.05, 0.1, 0.2, 0.3)
GAP = 3.7e-6      # [m]: the contact starts between two steps, at a phase set by dt



def fitted(m, dt):
    """``dt`` as the automatic rule fits it: the largest step <= dt that divides the
    reaction interval into whole steps (interval / ceil(interval / dt)); checked
    against the rule's own value, which it may shrink by one step in the interval
    (the frame interval where dt is longer than a reaction interval)."""
    m_, interval = reaction_samples(m.scene.run)
    interval = interval if dt <= interval else interval * m_   # else: whole frames
    out = interval / np.ceil(interval / dt * (1 - 1e-12))
    assert dt * (1 - 1 / np.ceil(interval / dt)) <= out <= dt * (1 + 1e-12)
    return out

def ball_on_plane(zeta, precision):
    ball = jd.Body("ball", "grain", lattice="explicit", positions=[[0.0, 0.0, R + GAP]], radius=R,
                   velocity=(0.0, 0.0, -V))
    return jd.Scene(materials=[grain(damping_ratio=zeta)], bodies=[ball],
                    boundaries=[jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=E)],
                    run=jd.Run(precision=precision))


def head_on(zeta, precision):
    sc = two_spheres(R=R, v=V, gap=GAP / 2, damping_ratio=zeta)
    return dataclasses.replace(sc, run=jd.Run(precision=precision))


def restitutions(make, precision):
    """e of one collision at each zeta's default dt, all through one compiled program
    (the scene built with zeta = 0.1 so that the dashpot is compiled; each zeta's own
    build gives the Params: its damping ratio and its default dt)."""
    model = jd.build(make(0.1, precision))
    builds = [jd.build(make(z, precision)) for z in ZETAS]
    dt_min = min(b.dt for b in builds)
    t_c = max(c["duration"] for b in builds for c in b.dt_info["contacts"])
    n = int((GAP / V + 1.3 * t_c) / dt_min) + 5
    run = jax.jit(lambda p, st, topo: model.run(p, st, n, topo))
    out = []
    for z, b in zip(ZETAS, builds):
        info = b.dt_info
        assert info["dt_rule"] == "contacts"
        (c,) = info["contacts"]
        # the rule's 8 + 400 zeta steps, a few more where dt is fitted to the interval
        assert c["steps"] == pytest.approx((8 + 400 * z) * info["dt_fit"]["estimate"] / b.dt, rel=1e-9)
        assert b.dt == pytest.approx(fitted(b, info["dt_fit"]["estimate"]), rel=1e-12)
        p = b.params()
        st = run(p, model.init_state(p), model.topology())
        x, v = np.asarray(st.x, np.float64), np.asarray(st.v, np.float64)
        if len(x) == 1:      # ball and plane: parted, rebounding along +z
            assert x[0, 2] > R
            out.append(v[0, 2] / V)
        else:                # two spheres: parted, rebounding apart
            assert x[1, 0] - x[0, 0] > 2 * R
            out.append((v[1, 0] - v[0, 0]) / (2 * V))
    return np.array(out)


@pytest.mark.parametrize("geometry", ["plane", "spheres"])
@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_restitution_at_default_dt(geometry, precision):
    make = ball_on_plane if geometry == "plane" else head_on
    with jax.enable_x64(precision == "float64"):
        e = restitutions(make, precision)
    e_model = K.restitution(np.array(ZETAS))
    np.testing.assert_allclose(e, e_model, rtol=0.01)


def test_stability_rule_alone_underresolves():
    """The rule the default replaces: the ball on the plane at dt_safety x the limit spans
    about pi steps (the issue's 3-4), which the warning reports for a given dt."""
    sc = ball_on_plane(0.2, "float64")
    m = jd.build(dataclasses.replace(sc, run=dataclasses.replace(sc.run, contact_steps=0)))
    (c,) = m.dt_info["contacts"]
    assert m.dt_info["dt_rule"] == "stability"
    assert 2.5 < c["steps"] < 4.0
    with pytest.warns(AccuracyWarning) as rec:
        jd.build(dataclasses.replace(sc, run=dataclasses.replace(sc.run, dt=m.dt)))
    (w,) = rec
    msg = str(w.message)
    assert "grain-wall grain/floor" in msg and f"{c['steps']:.3g} steps" in msg
    assert "run.contact_steps" in msg and "needs 88" in msg


def test_warning_names_the_underresolved_kind():
    """Two materials: a given dt that resolves the soft pair but not the stiff one warns
    for the stiff kind only; run.contact_steps = 0 accepts it silently; a number N
    asks N steps of every kind."""
    soft = grain("soft", damping_ratio=0.1)
    stiff = grain("stiff", young=1.0e9, damping_ratio=0.1)
    pos = lambda x: [[x, 0.0, 0.0]]
    bodies = [jd.Body("a", "soft", lattice="explicit", positions=pos(0.0), radius=R),
              jd.Body("b", "stiff", lattice="explicit", positions=pos(0.05), radius=R)]
    sc = jd.Scene(materials=[soft, stiff], bodies=bodies, run=jd.Run(precision="float64"))
    auto = jd.build(sc).dt_info["contacts"]
    kinds = {c["kind"]: c for c in auto}
    assert set(kinds) == {"grain-grain soft/stiff"}       # no pair inside a one-grain body
    c = kinds["grain-grain soft/stiff"]
    given = lambda **kw: jd.build(dataclasses.replace(sc, run=dataclasses.replace(sc.run, **kw)))
    with pytest.warns(AccuracyWarning, match="grain-grain soft/stiff contacts span 40 steps") as rec:
        given(dt=c["duration"] / 40)                      # needs 8 + 400 x 0.1 = 48
    assert len(rec) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error", AccuracyWarning)
        given(dt=c["duration"] / 40, contact_steps=0)
        m = given(contact_steps=100)
    assert m.dt_info["dt_rule"] == "contacts"
    assert m.dt == pytest.approx(fitted(m, c["duration"] / 100), rel=1e-12)
    with pytest.warns(AccuracyWarning, match="run.contact_steps = 100 needs 100"):
        given(dt=c["duration"] / 40, contact_steps=100)


def test_contact_kinds_shortest_collision_brute_force():
    """The shortest grain-grain collision of a polydisperse body (a reduced set of radii
    and masses is searched) against every pair of particles, with the coefficients'
    own k, m_eff and pair damping; the wall kind against every particle. Within one
    material a particle paired with itself counts (the search does not tell particles
    apart: conservative)."""
    rng = np.random.default_rng(3)
    n = 14
    r = rng.uniform(0.5, 2.0, n) * R
    pos = np.stack([np.arange(n) * 5 * R, np.zeros(n), np.full(n, 3 * R)], axis=1)
    mats = [grain("g1", damping_ratio=0.05), grain("g2", young=3.0e7, density=900.0, damping_ratio=0.25)]
    bodies = [jd.Body("bed", "g1", lattice="explicit", positions=pos[:10], radii=r[:10]),
              jd.Body("top", "g2", lattice="explicit", positions=pos[10:], radii=r[10:])]
    wall = jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=2.0e8, damping_ratio=0.3)
    sc = jd.Scene(materials=mats, bodies=bodies, boundaries=[wall], run=jd.Run(precision="float64"))
    m = jd.build(sc)
    kinds = {c["kind"]: c for c in m.dt_info["contacts"]}
    assert set(kinds) == {"grain-grain g1/g1", "grain-grain g1/g2", "grain-grain g2/g2",
                          "grain-wall g1/floor", "grain-wall g2/floor"}
    mass = np.array([mt.density for mt in mats])[m.a["material"]] * m.a["volume"]
    mat, E_ = m.a["material"], np.array([mt.e_prime for mt in mats])
    zeta = np.array([0.05, 0.25])
    names = ["g1", "g2"]
    for kind in ("g1/g1", "g1/g2", "g2/g2"):
        best = np.inf
        for i in range(n):
            for j in range(i, n):
                if f"{names[min(mat[i], mat[j])]}/{names[max(mat[i], mat[j])]}" != kind:
                    continue
                k = K.stiffness(K.contact_ae(1.0, K.series_modulus(E_[mat[i]], E_[mat[j]]), r[i], r[j]), r[i] + r[j])
                best = min(best, K.collision_duration(k, K.reduced_mass(mass[i], mass[j]),
                                                      0.5 * (zeta[mat[i]] + zeta[mat[j]])))
        assert kinds[f"grain-grain {kind}"]["duration"] == pytest.approx(best, rel=1e-12)
    for g in (0, 1):
        sel = mat == g
        k = K.stiffness(K.contact_ae(1.0, K.series_modulus(E_[g], 2.0e8), r[sel], r[sel]), r[sel])
        best = np.min(K.collision_duration(k, mass[sel], 0.3))
        assert kinds[f"grain-wall {names[g]}/floor"]["duration"] == pytest.approx(best, rel=1e-12)
    assert m.dt == pytest.approx(fitted(m, min(c["duration"] / (8 + 400 * c["damping_ratio"])
                                               for c in kinds.values())), rel=1e-12)


def test_bonded_only_keeps_the_stability_rule():
    """One bonded block, no boundaries: no unbonded contact kind, dt = dt_safety x limit."""
    mat = grain("rock", tensile_strength=1.0e5, r_infl=2.0, damping_ratio=0.2)
    body = jd.Body("block", "rock", lattice="cubic", lo=(0, 0, 0), hi=(4 * R, 4 * R, 4 * R), radius=R)
    m = jd.build(jd.Scene(materials=[mat], bodies=[body], run=jd.Run()))
    assert m.n_bonds > 0 and m.dt_info["contacts"] == []
    assert m.dt_info["dt_rule"] == "stability"
    assert m.dt == pytest.approx(fitted(m, 0.5 * m.dt_info["limit"]), rel=1e-12)


@pytest.mark.parametrize("value", ["fast", -1, True, float("nan")])
def test_contact_steps_validated(value):
    sc = ball_on_plane(0.1, "float64")
    with pytest.raises(jd.SceneError, match="run.contact_steps"):
        jd.build(dataclasses.replace(sc, run=dataclasses.replace(sc.run, contact_steps=value)))
