"""`jaxdem bench` machinery (no speed targets: what is checked is that the cases are
the systems they claim to be and that the report is what was measured).

References: the particle count and spacing of the layouts by construction; a power
law t = c N^k, whose least-squares exponent in log-log is k exactly; the LAMMPS peer
inputs carry jaxdem's own particles and bonds (coordinates read back exactly), and
LAMMPS's force laws (gran/hooke, wall/gran hooke, bpm/spring: their formulas written
out here) with the mapped coefficients give jaxdem's own forces; with LAMMPS
installed, both codes' positions after the same steps of the squeezed block."""
import json

import numpy as np
import pytest

from jaxdem.benchmarks import suite as bench
from jaxdem.benchmarks import peer


def test_granular_layout_is_n_loose_spheres_inside_the_box():
    pos, vel, lo, hi = bench.granular_layout(500)
    assert pos.shape == (500, 3) and vel.shape == (500, 3)
    R = bench.RADIUS
    assert np.all(pos - R >= lo) and np.all(pos[:, :2] + R <= hi[:2])
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(500)
    assert d.min() > 2 * R                      # loose: no two spheres touch at t = 0


def test_scaling_fit_recovers_a_power_law():
    rows = [dict(suite="s", precision="float32", n=n, time_per_step_s=3e-7 * n ** 1.0) for n in (1e3, 1e4, 1e5)]
    rows += [dict(suite="t", precision="float32", n=n, time_per_step_s=1e-9 * n ** 1.5) for n in (1e3, 1e4)]
    fit = bench.scaling(rows)
    assert fit["s/float32"]["exponent"] == pytest.approx(1.0, abs=1e-9)
    assert fit["t/float32"]["exponent"] == pytest.approx(1.5, abs=1e-9)


def test_a_case_reports_what_it_ran(tmp_path):
    r = bench.run_case("bonded", 150, "float32", 5, 1)
    assert r["suite"] == "bonded" and r["steps"] == 5 and r["finite"]
    assert r["bonds"] > 0 and r["intact_bonds"] == r["bonds"] and r["contact_pairs"] > 0
    assert r["particle_steps_per_s"] == pytest.approx(r["n"] / r["time_per_step_s"])
    assert r["bond_steps_per_s"] == pytest.approx(r["bonds"] / r["time_per_step_s"])
    assert r["compile_s"] > 0 and r["peak_rss_mb"] >= r["rss_after_import_mb"] > 0
    res = dict(date="now", machine=dict(platform="p", cpus=2, jax="x", backend="cpu"), cases=[r],
               terms=[], scaling={})
    doc = tmp_path / "perf.md"
    doc.write_text("# Perf\n\nbefore\n\n" + bench.BEGIN + "\nold\n" + bench.END + "\n\nafter\n")
    bench.write_markdown(res, doc)
    text = doc.read_text()
    assert "before" in text and "after" in text and "old" not in text
    assert f"| bonded | float32 | {r['kernels']} | {r['n']} | {r['bonds']} |" in text
    assert r["kernels"] in ("native", "jax")
    json.dumps(r)                                # JSON-serialisable as reported


def test_thread_scaling_reports_speedup_and_efficiency(monkeypatch, tmp_path):
    """thread_scaling with the cases replaced by known rates: each process is held to
    c CPUs with c kernel threads, the rounds alternate the counts, and the best rate,
    spread, speed-up and efficiency (speed-up / 2 for 1 -> 2 cores) are those of the
    rates given; the table lands between its markers."""
    calls = []
    rates = {1: iter([1.0e6, 0.8e6]), 2: iter([1.5e6, 1.8e6])}

    def case(suite, n, precision, steps, repeats, cores=None, threads=None, **kw):
        calls.append((cores, threads))
        r = rates[cores].__next__()
        return dict(suite=suite, n=n, precision=precision, particle_steps_per_s=r, time_per_step_s=n / r,
                    cpu_s_per_step=n / r)
    monkeypatch.setattr(bench, "case_in_subprocess", case)
    doc = tmp_path / "perf.md"
    doc.write_text("x\n" + bench.THREADS_BEGIN + "\nold\n" + bench.THREADS_END + "\ny\n")
    res = bench.thread_scaling(suites=("granular",), ns=(1000,), rounds=2, out=str(tmp_path / "t.json"),
                               markdown_path=str(doc), log=lambda s: None)
    assert calls == [(1, 1), (2, 2), (1, 1), (2, 2)]
    one, two = res["cases"][0]["by_cores"]["1"], res["cases"][0]["by_cores"]["2"]
    assert one["best"] == 1.0e6 and one["spread"] == pytest.approx(0.8)
    assert two["best"] == 1.8e6 and two["speedup"] == pytest.approx(1.8)
    assert two["efficiency"] == pytest.approx(0.9)
    text = doc.read_text()
    assert "old" not in text and text.startswith("x\n") and text.endswith("y\n")
    assert "| granular | float32 | 1000 | 1e+06 (0.80) | 1.8e+06 (0.83) | 90 % |" in text
    assert json.loads((tmp_path / "t.json").read_text())["cases"][0]["by_cores"]["2"]["efficiency"] == pytest.approx(0.9)


def _fake_bed(tmp_path, n=60):
    """A loose lattice stored as a bed file (the settled one takes minutes to make)."""
    pos, _, lo, hi = bench.granular_layout(n)
    path = tmp_path / "bed.npz"
    np.savez(path, position=pos, lo=lo, hi=hi)
    return path


def test_touching_counts_pairs_closer_than_their_radii_less_bonds():
    x = np.array([[0.0, 0, 0], [0.0199, 0, 0], [0.0401, 0, 0], [0.0, 0.0, 0.0199]])
    assert peer.touching(x, 0.01) == 2                     # (0,1) and (0,3); (1,2) 0.0202 apart
    assert peer.touching(x, 0.01, exclude=np.array([[1, 0]])) == 1


def test_gran_hooke_coefficients_give_jaxdems_contact_and_wall_forces(tmp_path):
    """LAMMPS gran/hooke: F_n = Kn delta - m_eff gamma_n v_n (>= 0, limit_damping),
    F_t = -min(xmu F_n, m_eff gamma_t |v_t|) t; wall/gran hooke the same with m_eff = m.
    Against jaxdem's force on two overlapping spheres and a sphere on the floor, with
    approach and sliding velocities in both branches of Eq. 5. Tolerance 1e-3: jaxdem's
    spring is Eq. 3's eps = u + u^2 / 2, softer than Hooke's by delta / 4R = 2.5e-4 here."""
    import jax
    import jaxdem as jd
    R = bench.RADIUS
    delta = 1e-3 * R
    x = np.array([[0.1, 0.1, 0.1], [0.1 + 2 * R - delta, 0.1, 0.1], [0.3, 0.1, R - delta]])
    with jax.enable_x64(True):
        scene, _ = bench.granular_scene(3, "float64", gravity=False,
                                        layout=(x, np.zeros_like(x), np.zeros(3), np.array([0.4, 0.2, 0.4])))
        m = jd.build(scene, native=False)
        p = m.params()
        st = m.init_state(p)
        force = jax.jit(lambda v: m.forces(p, m.derived(p), st.x0, v, st.t, st.intact, st.nbrs, u=st.u)[0])
    c = peer.granular_coefficients(m)
    for vt in (1e-4, 0.3):                                  # viscous and Coulomb branch of Eq. 5
        v = np.array([[0.0, 0.0, 0.0], [-1e-3, vt, 0.0], [vt, 0.0, -1e-3]])
        with jax.enable_x64(True):
            F = np.asarray(force(jax.numpy.asarray(v)))
        meff = c["mass"] / 2
        # pair on particle 1 (n = +x from 0 to 1): normal pushes +x, tangential opposes +y slip
        fn = c["kn"] * delta - meff * c["gamma_n"] * (-1e-3)
        ft = min(c["mu"] * fn, meff * c["gamma_t"] * vt)
        np.testing.assert_allclose(F[1], [fn, -ft, 0.0], rtol=1e-3, atol=1e-3 * fn)
        fw = c["kn_wall"] * delta - c["mass"] * c["gamma_n_wall"] * (-1e-3)
        fwt = min(c["mu_wall"] * fw, c["mass"] * c["gamma_t_wall"] * vt)
        np.testing.assert_allclose(F[2], [-fwt, 0.0, fw], rtol=1e-3, atol=1e-3 * fw)


def test_bpm_spring_types_carry_each_bonds_stiffness_and_dashpot():
    """bpm/spring's k of a bond's type is dF/dr of jaxdem's bond force at rest (autodiff
    of Eq. 3-4's force), and its gamma the dashpot 2 lambda_d sqrt(m_eff k) of Eq. 10, to
    rounding; a cubic lattice with r_infl = 2d has bonds of four lengths, each at 1, 1.5
    or 2 times its area where an end lies on the surface (run.surface_correction): one
    type per distinct stiffness."""
    import jax
    import jaxdem as jd
    from jaxdem import potential
    scene, _ = peer.squeeze_scene(150, "float64")
    m = jd.build(scene)
    kind, k, g, spread = peer.bond_types(m)
    assert spread < 1e-12 and len(kind) == m.n_bonds
    with jax.enable_x64(True):
        b = m.derived(m.params()).bond
        mass = float(np.asarray(m.derived(m.params()).mass)[0])
        dfdr = jax.vmap(jax.grad(lambda r, re, rb, a, ae: potential.bond_force(r, re, rb, a, ae)))(
            b.r_e, b.r_e, b.rbar, b.alpha, b.ae)
    np.testing.assert_allclose(k[kind], np.asarray(dfdr), rtol=1e-12)
    distinct = np.unique(np.round(np.asarray(dfdr) / float(np.max(dfdr)), 9))
    assert 4 <= len(k) == len(distinct)
    lam = scene.materials[0].damping_ratio
    np.testing.assert_allclose(g[kind], 2 * lam * np.sqrt(mass / 2 * k[kind]), rtol=1e-12)


def test_lammps_inputs_carry_jaxdems_particles_and_bonds(tmp_path):
    bed = _fake_bed(tmp_path)
    inp = peer.bed_input("bed-eq5", bed, 10, tmp_path)
    text = inp.read_text()
    assert "pair_style gran/hooke " in text and "wall/gran hooke " in text and "fix int all nve\n" in text
    lines = (tmp_path / "bed.data").read_text().split("Atoms # sphere")[1].split()
    atoms = np.array(lines, float).reshape(-1, 7)
    np.testing.assert_array_equal(atoms[:, 4:], np.load(bed)["position"])       # 17 digits: exact
    import jaxdem as jd
    m = jd.build(peer.bed_scene(bed, "float64")[0])
    c = peer.granular_coefficients(m)
    mass = atoms[0, 3] * 4 / 3 * np.pi * (atoms[0, 2] / 2) ** 3                 # what LAMMPS computes
    assert mass == pytest.approx(c["mass"], rel=1e-14)
    hist = peer.bed_input("bed-history", bed, 10, tmp_path).read_text()
    assert "gran/hooke/history" in hist and "nve/sphere" in hist
    sq = peer.squeeze_input(150, 10, tmp_path).read_text()
    m = jd.build(peer.squeeze_scene(150)[0])
    data = (tmp_path / "squeeze.data").read_text()
    assert f"{m.n} atoms" in data and f"{m.n_bonds} bonds" in data
    assert f"{len(peer.bond_types(m)[1])} bond types" in data
    assert "bond_style bpm/spring break no smooth no" in sq and "special_bonds lj 0.0 1.0 1.0" in sq
    bonds = np.array(data.split("Bonds")[1].split(), int).reshape(-1, 4)
    np.testing.assert_array_equal(bonds[:, 2:] - 1, np.asarray(m.a["pairs"]))


@pytest.mark.skipif(peer.lammps_command() is None, reason="LAMMPS (the peer extra) is not installed")
def test_squeezed_block_is_the_same_run_in_both_codes(tmp_path):
    """Both codes, float64, 2 x 40 steps of the squeezed block: the same positions to
    1e-8 d (the remaining differences are Eq. 3's u^2 / 2 and rounding; the walls
    have moved 4e-7 d), the same bonds, no contacts, and the counts the rows record."""
    place = peer.placement(1)
    inp = peer.squeeze_input(150, 40, tmp_path)
    lam = peer.run_lammps(inp, place)
    jx = peer.jaxdem_case("squeeze", 150, "float64", 40, 1, out=str(tmp_path / "j.npz"))
    z = np.load(tmp_path / "j.npz")
    d = 2 * bench.RADIUS
    assert np.abs(z["end"] - lam["end"]).max() < 1e-8 * d
    assert np.abs(z["end"] - z["start"]).max() > 1e-7 * d          # the block moved
    assert lam["bonds_start"] == lam["bonds_end"] == jx["bonds_start"] * jx["n"] / 2 == jx["bonds"]
    assert jx["contacts_start"] == jx["contacts_end"] == 0 and jx["rebuilds"] == 0
