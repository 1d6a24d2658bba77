"""The paper's two scenes, shortened so that CI stays fast (the full runs are in
examples/ and docs/examples.md).

References: containment (no centre leaves the bin or enters the blade, counted on
every frame); the sign of the wedge (soil in front of the blade moves with it, soil
far ahead does not); causality of the stress wave (a support feels nothing until a
P-wave, with the speed sqrt(C11 / rho) of the lattice's exact Cauchy-Born C11, can
reach it)."""
import numpy as np
import pytest

import jaxdem as jd
from jaxdem import coefficients as K


@pytest.fixture(scope="module")
def cutting():
    # settle 0.1 s, then 0.4 s of blade travel (4 cm)
    sc = jd.load_scene("granular-cutting", ["run.t_end=0.5", "run.frame_interval=0.01",
                                            "blade.motion_start=0.1", "blade.motion_end=2.1"])
    return jd.simulate(sc)


def test_cutting_containment_on_every_frame(cutting):
    x = cutting.frames["position"]
    R = cutting.model.a["radius"]
    sc = cutting.model.scene
    walls = {b.name: b for b in sc.boundaries}
    lo = np.array([walls["left"].point[0], walls["front"].point[1], walls["floor"].point[2]])
    hi = np.array([walls["right"].point[0], walls["back"].point[1], np.inf])
    slack = 0.5 * R[None, :, None]                   # at most half a radius of overlap
    assert not np.any((x < lo - slack) | (x > hi + slack))
    blade = walls["blade"]
    t = cutting.frames["time"]
    shift = np.clip(t - blade.motion_start, 0, blade.motion_end - blade.motion_start) * blade.velocity[0]
    centre = np.asarray(blade.center)[None, :] + np.stack([shift, 0 * t, 0 * t], 1)
    q = np.abs(x - centre[:, None, :]) - np.asarray(blade.half_size)
    assert not np.any(np.all(q < -slack, axis=2))   # no centre inside the blade


def test_cutting_draft_and_wedge(cutting):
    blade = next(b for b in cutting.model.scene.boundaries if b.name == "blade")
    r = cutting.reactions["blade"]
    t, draft = r["time"], -r["force"][:, 0]
    travel = np.clip(t - blade.motion_start, 0, None) * blade.velocity[0]
    # zero before contact: the blade starts 5 mm from the bed
    assert np.abs(draft[travel < 0.002]).max() < 1e-3
    assert draft[travel > 0.01].mean() > 1.0          # it pushes soil once in contact
    # it grows with travel as the blade loads the bed, up to the first failure of the
    # lattice (the full run, docs/examples.md, shows the peak and the softening after)
    s0 = travel[np.argmax(draft > 0.01)]
    early = draft[(travel >= s0) & (travel < s0 + 0.002)].mean()
    later = draft[(travel >= s0 + 0.002) & (travel < s0 + 0.005)].mean()
    assert later > 2 * early > 0
    # the sheared wedge: in the cut layer, soil just ahead moves with the blade,
    # soil far ahead barely moves
    fr = cutting.frames
    k0 = int(np.searchsorted(fr["time"], blade.motion_start))
    ux = fr["displacement"][-1][:, 0] - fr["displacement"][k0][:, 0]
    x = fr["position"][-1]
    face = blade.center[0] + blade.half_size[0] + travel[-1]
    layer = x[:, 2] > blade.center[2] - blade.half_size[2]
    ahead = (x[:, 0] > face) & (x[:, 0] < face + 0.03)
    front = layer & ahead                                          # the grains on the blade
    below = ahead & (x[:, 2] < blade.center[2] - blade.half_size[2] - 0.02)   # under the cut
    pushed = travel[-1] - 0.005                                    # less the initial 5 mm gap
    assert ux[front].mean() > 0.5 * pushed
    assert ux[front].mean() > 3 * abs(ux[below].mean())


def c11_cubic(model, params):
    """Exact small-strain C11 of the periodic cubic lattice (Cauchy-Born sum over the
    bonds of one interior particle, each bond's plain k r_e^2 n_x^4 (without the surface
    completion of its far end), halved, per cell volume)."""
    d = model.derived(params)
    b = d.bond
    x0 = model.a["position"]
    body = model.a["body"]
    beam = np.flatnonzero(body == 0)
    centre = beam[np.argmin(np.linalg.norm(x0[beam] - x0[beam].mean(axis=0), axis=1))]
    i, j = np.asarray(b.i), np.asarray(b.j)
    mine = (i == centre) | (j == centre)
    dx = x0[i[mine]] - x0[j[mine]]
    r = np.linalg.norm(dx, axis=1)
    k = (np.asarray(b.ae) / K.completion_weight(model.a["completion"]))[mine] / np.asarray(b.r_e)[mine]
    return 0.5 * np.sum(k * r**2 * (dx[:, 0] / r) ** 4) / model.a["volume"][centre]


@pytest.fixture(scope="module")
def beams():
    out = {}
    for v0 in (2.0, 8.0):
        t_imp = 0.001 / v0                      # the hammer starts 1 mm above the beam
        t_end = round(np.ceil((t_imp + 0.0012) / 2e-5 - 1e-6) * 2e-5, 12)   # whole frames
        sc = jd.load_scene("beam-impact", [f"hammer.velocity={v0}", f"run.t_end={t_end}",
                                           "run.frame_interval=2e-5", "run.reaction_interval=1e-5"])
        out[v0] = (jd.simulate(sc), t_imp)
    return out


def front_speed(res, t_imp):
    """Measured P-wave speed: arrival of the pressure front (5% of its peak) at the
    particles of the bottom layer, against their distance from the impact point at
    the top of mid-span (line fit)."""
    x0, body, fr = res.model.a["position"], res.model.a["body"], res.frames
    row = np.flatnonzero((body == 0) & (np.abs(x0[:, 2] - x0[body == 0, 2].min()) < 1e-9)
                         & (np.abs(x0[:, 1] - x0[body == 0, 1].min()) < 1e-9))
    p = np.abs(np.trace(fr["stress"][:, row], axis1=2, axis2=3))
    hit = p > 0.05 * p.max()
    top = x0[body == 0, 2].max() + x0[body == 0, 2].min()     # top surface of the beam
    dist = np.hypot(x0[row, 0] - 2.24, top - x0[row, 2])
    ok = hit.any(axis=0) & (dist > 0.8)
    t_arr = fr["time"][np.argmax(hit, axis=0)][ok] - t_imp
    return np.polyfit(t_arr, dist[ok], 1)[0]


def test_beam_reaction_waits_for_the_wave(beams):
    res, t_imp = beams[8.0]
    model = res.model
    c = front_speed(res, t_imp)
    # the measured front speed is the lattice's P-wave speed sqrt(C11 / rho) (5%)
    assert c == pytest.approx(np.sqrt(c11_cubic(model, model.params()) / 2300.0), rel=0.05)
    dist = np.hypot(2.10 - 0.21, 0.56)           # hammer edge to the near edge of the support
    t_wave = dist / c
    r = res.reactions["support_left"]
    t = r["time"] - t_imp
    fz = np.abs(r["force"][:, 2])
    assert np.all(fz[t < 0] == 0.0)              # nothing at all before the impact
    arrival = t[np.argmax(fz > 0.1 * fz.max())]
    assert fz[t < 0.7 * t_wave].max() < 0.02 * fz.max()
    assert arrival == pytest.approx(t_wave, rel=0.2)


def test_beam_peak_grows_with_velocity_and_breaks_at_midspan(beams):
    peak = {v: np.abs(res.reactions["support_left"]["force"][:, 2]).max() for v, (res, _) in beams.items()}
    assert peak[8.0] > 2 * peak[2.0]
    broken = {}
    for v, (res, _) in beams.items():
        pairs, x0 = res.model.a["pairs"], res.model.a["position"]
        gone = ~res.frames["bond_intact"][-1]
        mid = np.abs(0.5 * (x0[pairs[:, 0], 0] + x0[pairs[:, 1], 0]) - 2.24) < 0.3
        broken[v] = (gone.sum(), (gone & mid).sum())
    assert broken[8.0][1] > 0                     # bonds break at mid-span
    assert broken[8.0][0] > broken[2.0][0]        # and more of them the faster the hammer
