"""The compiled step contains only the terms the scene uses: each optional term runs
under a jax.named_scope, which shows in the lowered program only when traced."""
import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np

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


def bonded_block(n_side):
    mat = jd.Material("c", density=2300.0, young=30e9, tensile_strength=2.7e6, r_infl=3.0,
                      damping_ratio=0.1, friction=0.3)
    d = 0.02
    body = jd.Body("b", "c", lattice="cubic", lo=(0, 0, 0), hi=(n_side * d,) * 3, radius=d / 2)
    return jd.Scene([mat], [body], [jd.Plane("floor", point=(0, 0, 0), normal=(0, 0, 1), young=1e9)])


def constant_sizes(text):
    """Element counts of the constants of a lowered (StableHLO) program."""
    sizes = []
    for m in re.finditer(r"stablehlo\.constant dense<[^>]*> : tensor<([0-9x]*)[a-z]", text):
        dims = [int(k) for k in m.group(1).split("x") if k]
        sizes.append(int(np.prod(dims)) if dims else 1)
    return sizes


def test_compiled_run_takes_the_scene_arrays_as_arguments():
    """Compile cost must not grow with N: the scene's per-particle and per-bond arrays
    (materials, radii, volumes, bond pairs, initial positions: Model.topology()) reach
    the compiled run as an argument (``Model.run(params, state, n, topology)``), not as
    constants folded into the program, where a
    bonded block of 1e5 particles lowers to 64 MB of program text and compiles in 7 s
    (49 s at 1e6; docs/performance.md, "Topology as arguments of the compiled run").
    Checked: no constant of the lowered run has as many elements as the
    scene has particles, and from 64 to 512 particles (8x the particles and bonds) the
    program's text grows by less than 25 %: the shapes' digits, and the unrolled binary
    search of the slots' bond lookup, a few steps more per doubling of the bonds (11 %
    here). With the arrays compiled in as constants it grows 2.2x."""
    sizes = {}
    for k in (4, 8):
        model = jd.build(bonded_block(k))
        p = model.params()
        st = model.init_state(p)
        text = jax.jit(model.run, static_argnums=2).lower(p, st, 2, model.topology()).as_text()
        assert model.n == k ** 3 and model.n_bonds > 2 * model.n
        biggest = max(constant_sizes(text), default=0)
        assert biggest < model.n, f"a constant of {biggest} elements in the compiled run (N = {model.n})"
        sizes[k] = len(text)
    assert sizes[8] < 1.25 * sizes[4], sizes


def test_sweep_chunk_takes_the_scene_arrays_as_arguments():
    """The sweep's programs (its initial state and Model.chunk, vmapped over the members
    and shard_mapped over the devices) take the one topology of its members, and the
    initial state its initial positions, as arguments, unbatched and replicated, as the
    single run's does: no constant of either lowered program has as many elements as
    the scene has particles (64; each array of the topology has at least that many).
    Reference: the check of the single run above."""
    from jaxdem.runner import _plan
    from jaxdem.sweep import Members, batch_model, member_scenes
    keys, combos, scenes = member_scenes(bonded_block(4), {"c.friction": [0.3, 0.4]})
    models = [jd.build(s) for s in scenes]
    model = batch_model(models, keys, combos)
    params = [dataclasses.replace(m.params(), dt=jnp.asarray(model.dt, model.dtype)) for m in models]
    members = Members(model, _plan(model), params, [m.a["velocity"] for m in models], keys, combos,
                      scenes, None, None)
    members._programs()
    init, args = members._init, []
    members._init = lambda *a: args.append(a) or jax.eval_shape(init, *a)   # shapes: nothing compiled
    state = members.start(None)
    for name, program in (("initial state", init.lower(*args[0])),
                          ("chunk", members._chunk.lower(members.P_d, state, members.T_d, jnp.int32(1)))):
        text = program.as_text()
        assert model.n == 64 and "stablehlo.constant" in text
        biggest = max(constant_sizes(text), default=0)
        assert biggest < model.n, f"a constant of {biggest} elements in the sweep's {name} (N = {model.n})"
