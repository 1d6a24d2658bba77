"""The thermo line (jaxdem.thermo, run.log_interval): one line per frame at or after
each multiple of the interval, with the step, time, kinetic energy, energy-balance
error, unbonded contacts touching, broken bonds and rate; the file holds the contact
count of every frame (/frames/contacts). Reference: two grains of conftest.two_spheres
meeting head-on about 1 ms in (touching for ~0.35 ms), frames every 0.25 ms."""
import dataclasses

import h5py
import pytest

import jaxdem as jd
from conftest import two_spheres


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


@pytest.mark.parametrize("bad", [-1, 2.5, True, "often"])
def test_log_interval_must_be_a_whole_number_of_steps(bad):
    sc = two_spheres()
    with pytest.raises(jd.SceneError) as e:
        dataclasses.replace(sc, run=dataclasses.replace(sc.run, log_interval=bad)).validate()
    assert "run.log_interval" in str(e.value)
