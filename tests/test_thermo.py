"""The thermo line (jaxdem.thermo, run.log_interval): one line per frame at or after
each multiple of the interval, with the step, time, kinetic energy, energy-balance
error, unbonded contacts touching, broken bonds and rate; the file holds the contact
count of every frame (/frames/contacts). Reference: two grains of conftest.two_spheres
meeting head-on about 1 ms in (touching for ~0.35 ms), frames every 0.25 ms."""
import dataclasses

import h5py
import numpy as np
import pytest

import jaxdem as jd
from conftest import two_spheres
from jaxdem.results import load
from jaxdem.thermo import COLUMNS


def test_thermo_lines_every_interval_and_contacts_in_the_file(tmp_path, capsys):
    sc = two_spheres(v=1.0)
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, t_end=0.002, dt=1e-6, frame_interval=2.5e-4,
                                                         log_interval=500, contact_steps=0))
    out = tmp_path / "thermo.h5"
    res = jd.simulate(sc, out)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    head = next(k for k, ln in enumerate(lines) if ln.split()[:1] == ["step"])
    rows = [ln.split() for ln in lines[head + 1:] if ln.split()[0].isdigit()]
    steps = [int(r[0]) for r in rows]
    assert steps == [0, 500, 1000, 1500, 2000]   # every 500 steps (2 frames of 250)
    with h5py.File(out) as f:
        contacts = f["frames/contacts"][:]
    assert contacts.shape == (len(res.frames["time"]),)
    assert contacts.max() == 1 and contacts[0] == 0 and contacts[-1] == 0   # they met and parted
    frame_of = {int(round(t / 1e-6)): k for k, t in enumerate(res.frames["time"])}
    for r in rows:   # the printed kinetic energy and contacts are the frame's
        k = frame_of[int(r[0])]
        assert float(r[2]) == pytest.approx(float(res.frames["kinetic"][k]), rel=1e-4)
        assert int(r[4]) == contacts[k]
    assert all(abs(float(r[3])) < 0.1 for r in rows)   # the energy balance holds
    # the file keeps the printed rows as numbers (/thermo): each prints as it was printed
    stored = load(out)["thermo"]
    assert [k for k, _ in COLUMNS] == list(stored) and len(stored["step"]) == len(rows)
    for k, r in enumerate(rows):
        assert r[:3] == [str(stored["step"][k]), f"{stored['time'][k]:.6g}", f"{stored['kinetic'][k]:.5g}"]
        assert r[3] == f"{stored['energy_error'][k]:.3g}" and r[4:6] == [str(stored["contacts"][k]),
                                                                        str(stored["broken_bonds"][k])]
        assert r[6] == ("-" if np.isnan(stored["step_rate"][k]) else f"{stored['step_rate'][k]:.3g}")


def test_thermo_rows_in_the_file_survive_a_resume(tmp_path, capsys):
    """A run stopped after one chunk and resumed holds the rows of the uninterrupted
    run (all but the wall-clock step rate equal; those before the stop bit for bit)."""
    sc = two_spheres(v=1.0)
    sc = dataclasses.replace(sc, run=dataclasses.replace(sc.run, t_end=0.002, dt=1e-6, frame_interval=2.5e-4,
                                                         log_interval=500, contact_steps=0, chunk_steps=750))
    whole, part = tmp_path / "whole.h5", tmp_path / "part.h5"
    jd.simulate(sc, whole)
    jd.simulate(sc, part, max_chunks=1)
    before = load(part)["thermo"]
    jd.simulate(sc, part, resume=True)
    a, b = load(whole)["thermo"], load(part)["thermo"]
    # chunks of 3 frames (0, 250, 500 steps; 750, ...): the resumed run's first frame,
    # at 750, is not due (the next line is at 1000)
    assert list(a["step"]) == [0, 500, 1000, 1500, 2000]
    for k in ("step", "time", "kinetic", "energy_error", "contacts", "broken_bonds"):
        np.testing.assert_array_equal(a[k], b[k])
    n = len(before["step"])
    assert 0 < n < len(a["step"])
    for k in before:
        np.testing.assert_array_equal(before[k], b[k][:n])


@pytest.mark.parametrize("bad", [-1, 2.5, True, "often"])
def test_log_interval_must_be_a_whole_number_of_steps(bad):
    sc = two_spheres()
    with pytest.raises(jd.SceneError) as e:
        dataclasses.replace(sc, run=dataclasses.replace(sc.run, log_interval=bad)).validate()
    assert "run.log_interval" in str(e.value)
