"""Run health (jaxdem/health.py, docs/reliability.md "Run health"): a run that blows up
without going non-finite is stopped (or warned about) with the step, the particle or
boundary and the quantity named, every good frame kept.

References: the no-penetration barrier of potential.py (its minimum distance r0 =
r_ref - 2 delta, R (1 - alpha) at a wall, and the capacity Phi_b(s_m) + F_m (s_m + r0)
of extremes.py, which a constant force f must not exceed over the path s_b + r0); the
leapfrog energy balance of jaxdem.io.total_energy, constant to O(dt^2) in a stable run
(the shipped scenes stay below 1e-3 of their energy scale) and growing without bound
at 1.5x the exact stability limit of a bonded pair (x6.85 a step, tests/test_extremes.py).

Every test here fails on the code before run health existed: there was no load check
(the 1e9 N load ran, exit 0), no jaxdem.health, no run.health / run.energy_tolerance,
no HealthError and no health line in `jaxdem info`."""
import dataclasses
import warnings

import h5py
import numpy as np
import pytest

import jaxdem as jd
import jaxdem.runner
from jaxdem.cli import main
from jaxdem.health import HealthMonitor, HealthWarning
from jaxdem.results import load

R = 0.005


@pytest.fixture
def no_compile(monkeypatch):
    def trap(*a, **k):
        raise AssertionError("jax.jit was called before the input was refused")
    monkeypatch.setattr(jaxdem.runner.jax, "jit", trap)


def loaded(force=-1e9, **run):
    """Two grains resting on a floor (the issue's small body), pressed down by ``force``."""
    mat = jd.Material("g", density=2500.0, young=1e6, damping_ratio=0.3)
    body = jd.Body("grains", "g", lattice="explicit", positions=[[0, 0, 1.1 * R], [0.02, 0, 1.1 * R]],
                   radius=R)
    floor = jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e7)
    kw = dict(t_end=0.01, frame_interval=5e-4, chunk_steps=50)
    kw.update(run)
    return jd.Scene([mat], [body], [floor], loads=[jd.Load("grains", (0, 0, force))],
                    run=jd.Run(**kw), name="loaded")


def struck_pair(factor=1.1, **run):
    """A bonded pair struck by a grain (tests/test_extremes.py), at ``factor`` x the
    stability limit with run.force_dt: the bond's oscillation grows 6.85x a step."""
    mat = jd.Material("s", density=1000.0, young=1e7, tensile_strength=np.inf, r_infl=2.0)
    r = 0.01
    pair = jd.Body("pair", "s", lattice="cubic", lo=(0, 0, 0), hi=(0.04, 0.02, 0.02), radius=r)
    striker = jd.Body("striker", "s", lattice="explicit", positions=[[-1.02 * r, r, r]], radius=r,
                      velocity=(0.1, 0, 0))
    # plain bonds (the growth above; the surface correction doubles the lone bond's stiffness)
    sc = jd.Scene([mat], [pair, striker], run=jd.Run(contact_coordination=1, surface_correction=False),
                  name="struck")
    limit = jd.build(sc).dt_info["limit"]
    kw = dict(dt=factor * limit, force_dt=True, t_end=300 * factor * limit, frame_interval=3 * factor * limit,
              chunk_steps=100)
    kw.update(run)
    return dataclasses.replace(sc, run=dataclasses.replace(sc.run, **kw))


def test_a_fast_impact_past_r0_and_back_is_not_flagged():
    # at 1000 m/s two grains pass the barrier's minimum distance r0 a little (r = 0.99 r0)
    # and rebound at the incoming speed (tests/test_extremes.py): healthy, within the
    # linear tail the impact check admits
    from test_extremes import head_on
    res = jd.simulate(head_on(1000.0, t_end=2e-5))
    assert res.health["health"] == "ok"
    assert 0.0 < res.health["health_worst_overlap"] < 0.5


# ------------------------------------------------------------------ loads, before compiling

def test_a_load_the_barrier_cannot_hold_is_refused_before_compiling(no_compile):
    # the barrier of two such grains holds 8.44e4 N before their centres meet (the
    # capacity of extremes.py over s_b + r0); 1e9 N on 2 grains puts 5e8 N on each
    with pytest.raises(jd.SceneError) as e:
        jd.simulate(loaded())
    msg = str(e.value)
    assert e.value.field == "loads[0].force" and "-1000000000" in msg
    assert "particle 0 (of body 'grains'" in msg and "5e+08 N" in msg and "force_dt" in msg
    lim = float(msg.split(" x the ")[1].split(" N")[0])
    # the limit is within 15 % below the barrier's largest force F_m (its linear tail)
    ae = np.pi * (2 * R) ** 2 / 4 * 2 * 1e6 * 1e7 / (1e6 + 1e7)   # wall: series modulus
    s_b = 0.25 * R
    k_b = 0.5 * s_b * ae / (2 * R)
    f_m = k_b * (s_b ** 2 - (0.01 * s_b) ** 2) / (0.01 * s_b) ** 2
    assert 0.85 * f_m < lim < f_m
    jd.build(loaded(force=-0.5 * lim * 2))   # half the limit on each grain: accepted


def test_the_forced_load_stops_at_the_floor_and_info_reports_it(tmp_path, capsys):
    # the run: forced past the load check, the grains go through the floor in
    # the first frame interval; the run stops naming the grain, the floor and the
    # distance, keeps the good frame (t = 0) and records the verdict in the file
    out = tmp_path / "loaded.h5"
    with pytest.raises(jd.HealthError) as e:
        jd.simulate(loaded(force_dt=True), out)
    err = e.value
    assert err.kind == "boundary" and err.boundary == "floor" and err.body == "grains"
    assert err.particle in (0, 1) and err.step > 0 and err.frames_kept == 1
    msg = str(err)
    assert f"at step {err.step} (t = " in msg and "boundary 'floor'" in msg
    assert "less than 0.5 x the barrier's minimum distance R (1 - alpha) = 0.00375 m" in msg
    assert "1 good frames kept" in msg
    assert err.value < 0   # its centre is behind the floor
    res = load(out)
    assert len(res["frames"]["time"]) == 1 and not res["attrs"]["complete"]
    assert res["attrs"]["health"] == "stopped" and res["attrs"]["health_kind"] == "boundary"
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "health: stopped (run.health = 'stop'); first violation at step" in text
    assert "boundary 'floor'" in text


# ------------------------------------------------------------------ a forced dt

def test_forced_dt_stops_with_a_named_error_through_the_cli(tmp_path, capsys):
    sc = struck_pair()
    toml = tmp_path / "struck.toml"
    toml.write_text(jd.scene_to_toml(sc))
    out = tmp_path / "struck.h5"
    assert main(["run", str(toml), "--out", str(out), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert "jaxdem: run stopped: health check failed at step" in err and "good frames kept" in err
    assert "Traceback" not in err and "non-finite" not in err   # caught before it overflowed
    res = load(out)
    n = len(res["frames"]["time"])
    assert n > 0 and np.isfinite(res["frames"]["position"]).all()
    assert res["attrs"]["health"] == "stopped"
    step = int(res["attrs"]["health_step"])
    # the frames kept are the ones before the failing frame
    assert res["frames"]["time"][-1] < step * res["attrs"]["dt"]
    # the energy the blow-up created is booked nowhere: the balance error is the check
    # that fails first here (the pair has not yet passed through its barrier)
    assert res["attrs"]["health_kind"] == "energy"
    assert "energy balance error" in res["attrs"]["health_message"]
    assert "run.energy_tolerance = 0.1)" in res["attrs"]["health_message"]


def test_warn_mode_warns_once_per_check_and_completes(tmp_path, capsys):
    out = tmp_path / "warned.h5"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = jd.simulate(struck_pair(health="warn"), out)
    health = [str(w.message) for w in caught if issubclass(w.category, HealthWarning)]
    assert health and health[0].startswith("run health: at step ")
    assert "energy balance error" in health[0]
    kinds = [m.split("): ")[1].split(" ")[0] for m in health]
    assert len(kinds) == len(set(kinds))              # once per kind of check, not per chunk
    assert res.complete and res.health["health"] == "warned" and res.health["health_kind"] == "energy"
    assert len(res.frames["time"]) == 101             # every frame, the bad ones too
    # jaxdem info: the stored verdict, and the same failure found again from the frames
    capsys.readouterr()
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "health: warned (run.health = 'warn'); first violation at step 12" in text
    assert "health from the frames (101 frames): FAILS at step 12 (t = " in text


# ------------------------------------------------------------------ the checks on given frames

def monitor(sc):
    m = jd.build(sc)
    return m, HealthMonitor.of_model(m, m.params())


def frames_of(model, positions, energy=None, t=None):
    x = np.asarray(positions, np.float64)
    F = len(x)
    fr = {"time": np.arange(F) * model.dt * 10 if t is None else np.asarray(t),
          "position": x, "velocity": np.zeros_like(x)}
    e = {k: np.zeros(F) for k in ("kinetic", "kinetic_leapfrog", "elastic", "gravity", "dissipated",
                                  "boundary_work", "external_work", "fracture")}
    e.update(energy or {})
    fr.update(e)
    return fr


def test_checks_of_given_frames():
    sc = loaded(force=-1e-3)
    sc.boundaries.append(jd.Box("blade", center=(0.1, 0, 0.02), half_size=(0.01, 0.01, 0.01), young=1e7))
    model, mon = monitor(sc)
    x0 = np.asarray(model.a["position"])
    # a healthy frame pair: nothing
    assert mon.check(frames_of(model, [x0, x0])) is None
    # grain 1 a little past the floor's barrier minimum (h = 0.9 R (1 - alpha)) in frame 1,
    # as a fast impact admitted by the impact check may go: no violation; past half of
    # it (0.4 R (1 - alpha)) in frame 2: through the floor
    x = np.stack([x0, x0, x0])
    x[1, 1, 2] = 0.9 * 0.75 * R
    x[2, 1, 2] = 0.4 * 0.75 * R
    v = mon.check(frames_of(model, x))
    assert v.kind == "boundary" and v.frame == 2 and v.particle == 1 and v.boundary == "floor"
    assert "through the barrier of boundary 'floor'" in v.message
    # inside the blade (a box): its name and "inside"
    x = np.stack([x0, x0])
    x[1, 0] = (0.1, 0, 0.02)
    v = mon.check(frames_of(model, x))
    assert v.kind == "boundary" and v.boundary == "blade" and "inside boundary 'blade'" in v.message
    # far above the scene: outside the extent (its largest edge plus twice the free path)
    x = np.stack([x0, x0])
    x[1, 1, 2] = 1e3
    v = mon.check(frames_of(model, x))
    assert v.kind == "extent" and v.particle == 1 and "left the scene's extent" in v.message
    # energy created from nothing: kinetic up 1 J, booked nowhere
    e = {"kinetic_leapfrog": np.array([1.0, 1.0, 2.0]), "kinetic": np.array([1.0, 1.0, 2.0])}
    mon2 = monitor(sc)[1]
    v = mon2.check(frames_of(model, np.stack([x0] * 3), e))
    # error 1 J of the scale 2 J, less the float32 rounding allowance 100 eps sum|terms|
    assert v.kind == "energy" and v.frame == 2 and v.value == pytest.approx(0.5, rel=1e-4)
    assert "kinetic_leapfrog +1 J" in v.message
    # ... and the same kinetic energy booked as the loads' work: balanced
    e["external_work"] = np.array([0.0, 0.0, 1.0])
    assert monitor(sc)[1].check(frames_of(model, np.stack([x0] * 3), e)) is None
    # a pair closer than half the barrier's minimum distance r0 (the in-chunk probe's
    # min r / r0); 0.9 r0 in frame 1 is not yet through
    fr = frames_of(model, np.stack([x0, x0, x0]))
    fr.update(closest=np.array([1.5, 0.9, 0.4]), closest_pair=np.array([[0, 1], [0, 1], [0, 1]]))
    v = mon.check(fr)
    assert v.kind == "overlap" and v.frame == 2 and v.value == pytest.approx(0.4)
    assert "closer than 0.5 x the barrier's minimum distance r0 (r / r0 = 0.4)" in v.message
    # off: nothing is checked
    mon.mode = "off"
    assert mon.check(fr) is None


def test_run_health_settings_are_validated(no_compile):
    for key, bad, text in (("health", "maybe", "one of 'stop', 'warn', 'off'"),
                           ("energy_tolerance", 0.0, "a number > 0"),
                           ("energy_tolerance", float("nan"), "a finite number")):
        with pytest.raises(jd.SceneError) as e:
            jd.simulate(loaded(force=-1e-3, **{key: bad}))
        assert e.value.field == f"run.{key}" and text in str(e.value)


# ------------------------------------------------------------------ a healthy run

def test_a_healthy_run_passes_and_info_says_so(tmp_path, capsys):
    # the two grains under a small load settle on the floor: every check passes
    out = tmp_path / "ok.h5"
    res = jd.simulate(loaded(force=-1e-2, t_end=0.02, frame_interval=1e-3, chunk_steps=200), out)
    h = res.health
    assert h["health"] == "ok" and "health_message" not in h
    # the balance error, 1.3e-2 of the energy scale (the dashpot switching on at contact,
    # O(dt)), is 0.13 of the tolerance 0.1
    assert h["health_worst_energy"] < 0.3
    assert h["health_worst_boundary"] < 1.0 and h["health_worst_extent"] < 1.0
    assert main(["info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "health: ok (run.health = 'stop')" in text
    assert "health from the frames (21 frames): all checks pass" in text
    assert "energy balance error" in text and "(tolerance 0.1)" in text
    with h5py.File(out) as f:
        assert f.attrs["health"] == "ok" and f.attrs["health_frames_checked"] == 21
