"""The compiled step contains only the terms the scene uses: each optional term runs
under a jax.named_scope, which shows in the lowered program only when traced."""
import dataclasses

import jax

import jaxdem as jd


def lowered_text(scene):
    model = jd.build(scene)
    p = model.params()
    st = model.init_state(p)
    f = lambda p, s: model.step(p, model.derived(p), s)[0]
    return jax.jit(f).lower(p, st).as_text(debug_info=True)


def base(friction=0.0, damping=0.0, boundaries=True):
    mat = jd.Material("g", density=2500.0, young=1e7, friction=friction, damping_ratio=damping)
    body = jd.Body("b", "g", lattice="cubic", lo=(0, 0, 0), hi=(0.04, 0.04, 0.04), radius=0.01)
    walls = [jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e8)] if boundaries else []
    return jd.Scene([mat], [body], walls)


def test_frictionless_scene_compiles_no_friction():
    assert "/friction_eq5/" not in lowered_text(base())
    assert "/friction_eq5/" in lowered_text(base(friction=0.3))


def test_undamped_scene_compiles_no_dashpot():
    assert "/pair_damping/" not in lowered_text(base())
    assert "/pair_damping/" in lowered_text(base(damping=0.2))


def test_no_boundaries_no_bonds_compiles_neither():
    text = lowered_text(base(boundaries=False))
    assert "/boundary_floor/" not in text and "/bond_forces/" not in text
    assert "/boundary_floor/" in lowered_text(base())
    bonded = base()
    bonded.materials[0].tensile_strength = 1e5
    assert "/bond_forces/" in lowered_text(bonded)
    assert "/global_damping/" not in text
    damped = base()
    damped.run.global_damping = 5.0
    assert "/global_damping/" in lowered_text(damped)
