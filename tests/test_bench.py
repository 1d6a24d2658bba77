"""`jaxdem bench` machinery (no speed targets: what is checked is that the cases are
the systems they claim to be and that the report is what was measured).

References: the particle count and spacing of the layouts by construction; a power
law t = c N^k, whose least-squares exponent in log-log is k exactly; the LAMMPS
inputs carry jaxdem's own particles and bonds (counts and coordinates)."""
import json

import numpy as np
import pytest

from jaxdem.benchmarks import suite as bench
from jaxdem.benchmarks.peer import bonded_input, granular_input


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


def test_lammps_inputs_carry_jaxdems_particles_and_bonds(tmp_path):
    g = granular_input(200, 10, tmp_path)
    data = (tmp_path / "granular.data").read_text()
    assert "200 atoms" in data and "pair_style granular" in g.read_text()
    b = bonded_input(300, 10, tmp_path)
    scene, _ = bench.bonded_scene(300)
    import jaxdem as jd
    m = jd.build(scene)
    data = (tmp_path / "bonded.data").read_text()
    assert f"{m.n} atoms" in data and f"{m.n_bonds} bonds" in data
    text = b.read_text()
    assert "bond_style bpm/spring" in text and "special_bonds lj 0.0 1.0 1.0" in text
