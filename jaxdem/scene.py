"""The scene: materials, bodies of particles, rigid boundaries, loads and run settings.

A scene is plain data (dataclasses of Python floats and NumPy arrays). It is validated
before anything is compiled: every error names the field, the value and what was
expected (:class:`jaxdem.errors.SceneError`). :mod:`jaxdem.config` reads and writes it
as TOML. Units are SI throughout.
"""
from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import KW_ONLY, dataclass, field
from typing import Any

import numpy as np

from .errors import SceneError
from . import packing
from .lattice import CELL_VOLUME, lattice_points, spatial_order

# ---------------------------------------------------------------------------------
# field checks shared by the dataclasses and the TOML reader

def _num(path, v, *, lo=None, lo_open=False, hi=None, allow_inf=False):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise SceneError(path, v, "a number")
    v = float(v)
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise SceneError(path, v, "a finite number")
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise SceneError(path, v, f"a number {'>' if lo_open else '>='} {lo:g}")
    if hi is not None and v > hi:
        raise SceneError(path, v, f"a number <= {hi:g}")
    return v


def _vec3(path, v, *, unit=False):
    a = np.asarray(v, dtype=object) if not isinstance(v, np.ndarray) else v
    if a.shape != (3,):
        raise SceneError(path, v, "a list of 3 numbers")
    out = np.array([_num(f"{path}[{k}]", x) for k, x in enumerate(a)], dtype=np.float64)
    if unit:
        n = np.linalg.norm(out)
        if n == 0.0:
            raise SceneError(path, v, "a non-zero vector")
        out = out / n
    return out


def _array(path, v, expected):
    """``v`` as a float64 array; anything that is not numbers is a SceneError."""
    if isinstance(v, (str, bytes, dict)) or v is None:
        raise SceneError(path, v, expected)
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise SceneError(path, v, expected) from None
    try:
        boolean = np.asarray(v).dtype.kind == "b"
    except (TypeError, ValueError):
        boolean = False
    if boolean:
        raise SceneError(path, v, expected)
    return a


def _choice(path, v, options):
    if v not in options:
        raise SceneError(path, v, "one of " + ", ".join(repr(o) for o in options))
    return v


def _name(path, v):
    if not isinstance(v, str) or not v or not v.replace("_", "").replace("-", "").isalnum():
        raise SceneError(path, v, "a non-empty name of letters, digits, '_' or '-'")
    return v


def motion_table(path, v, *, free=False):
    """A motion table ``[[t, vx, vy, vz], ...]`` (:mod:`jaxdem.motion`) as an (K, 4)
    float64 array: at least one row of 4 finite numbers, times strictly increasing.
    ``free``: a velocity column may be NaN (None in Python), in every row alike (that
    component is not prescribed)."""
    a = _array(path, v, "a table [[t, vx, vy, vz], ...] of numbers [s, m/s]")
    if a.ndim != 2 or a.shape[1] != 4 or a.shape[0] == 0:
        raise SceneError(path, v, "a table [[t, vx, vy, vz], ...]: one or more rows of 4 numbers")
    for i in range(a.shape[0]):
        for k in range(4):
            x = a[i, k]
            if math.isinf(x) or (math.isnan(x) and not (free and k > 0)):
                raise SceneError(f"{path}[{i}][{k}]", float(x), "a finite number"
                                 + (" (or nan in every row: a free component)" if free and k else ""))
    if free:
        nan = np.isnan(a[:, 1:])
        for k in range(3):
            if nan[:, k].any() and not nan[:, k].all():
                i = int(np.argmin(nan[:, k]) if nan[0, k] else np.argmax(nan[:, k]))
                raise SceneError(f"{path}[{i}][{k + 1}]", float(a[i, k + 1]),
                                 "nan in every row or in none (a component is free for the whole run)")
    for i in range(1, a.shape[0]):
        if not a[i, 0] > a[i - 1, 0]:
            raise SceneError(f"{path}[{i}][0]", float(a[i, 0]),
                             f"a time > the previous row's {a[i - 1, 0]:g} s (times strictly increasing)")
    return a


# ---------------------------------------------------------------------------------

@dataclass
class Material:
    """A material of the particle model (MODEL.md, "Force potential", "Two regimes").

    young: target Young's modulus E [Pa]; sets the bond critical strain f_t / E.
    bar_modulus: E' of the bars of Eq. 3 [Pa]; defaults to ``young``.
    area_factor: a(r_infl) of bonds, A_ij = a * pi (d_i + d_j)^2 / 8.
    area_exponent: shape parameter p of the bond area, A_ij = a * (r_e / (2 rbar))^p
        * pi (d_i + d_j)^2 / 8 (docs/calibration.md); it sets the weight of the far
        neighbour shells and so the reachable Poisson ratio. 0 (default) is the paper's
        A_ij = a A0_ij.
    multibody_shear: g of the optional non-central term (:mod:`jaxdem.multibody`): each
        bonded particle adds the deviatoric energy V G |dev E|^2 with G = g E', which
        lowers nu below the central-force 1/4. 0 (default): off, not compiled.
    damage_band: the optional smooth damage surrogate (for gradients through fracture):
        a bond's tensile force fades to zero over the strain band [(1 - band) eps_c,
        eps_c] (jaxdem.potential.softening) instead of dropping at eps_c. 0 (default):
        the sharp criterion, not compiled.
    contact_area_factor: a of unbonded contacts (the paper's granular a ~ 1).
    tensile_strength: f_t [Pa]; 0 makes no bonds (granular matter).
    r_infl: influence radius in units of the particle radius R, the paper's
        r_infl / (d/2); a bond joins two particles of one body whose initial distance
        r_e <= r_infl * (R_i + R_j) / 2 * (1 + bond_tolerance) (a shell exactly at
        r_infl is in).
    damping_ratio: lambda_d of the pair dashpot (Eq. 10).
    friction: mu_d of Eq. 5 (particle-particle).
    friction_viscosity_ratio: eta of Eq. 5 as a fraction of the critical value,
        eta = 2 * ratio * sqrt(m_eff k).
    penetration_fraction: alpha, the maximum co-penetration delta = alpha * rbar.
    tangential_stiffness: k_t / k_n of the tangential spring of ``run.tangential =
        "history"`` (Cundall-Strack, :mod:`jaxdem.granular`), k_n = A E' / (2 rbar) the
        contact's normal stiffness; 2/7 (default, LAMMPS gran/hooke/history's default)
        gives equal normal and tangential periods of a sphere with rotations.
    rolling_friction: mu_r of the optional rolling resistance (elastic-plastic
        spring-dashpot-slider, LAMMPS granular ``rolling sds``): the rolling torque is
        capped at mu_r R_eff |F_n|, R_eff = R_i R_j / (R_i + R_j) (R at a wall). 0
        (default): off, not compiled. Needs ``run.rotations``.
    rolling_stiffness: k_r / k_n of the rolling spring (default 2/7).
    """

    name: str
    density: float
    young: float
    bar_modulus: float | None = None
    area_factor: float = 1.0
    area_exponent: float = 0.0
    multibody_shear: float = 0.0
    damage_band: float = 0.0
    contact_area_factor: float = 1.0
    tensile_strength: float = 0.0
    r_infl: float = 2.0
    damping_ratio: float = 0.0
    friction: float = 0.0
    friction_viscosity_ratio: float = 0.1
    penetration_fraction: float = 0.25
    tangential_stiffness: float = 2.0 / 7.0
    rolling_friction: float = 0.0
    rolling_stiffness: float = 2.0 / 7.0

    def validate(self, path: str) -> None:
        _name(f"{path}.name", self.name)
        _num(f"{path}.density", self.density, lo=0, lo_open=True)
        _num(f"{path}.young", self.young, lo=0, lo_open=True)
        if self.bar_modulus is not None:
            _num(f"{path}.bar_modulus", self.bar_modulus, lo=0, lo_open=True)
        _num(f"{path}.area_factor", self.area_factor, lo=0, lo_open=True)
        _num(f"{path}.area_exponent", self.area_exponent, lo=-20.0, hi=20.0)
        _num(f"{path}.multibody_shear", self.multibody_shear, lo=0.0, hi=100.0)
        _num(f"{path}.damage_band", self.damage_band, lo=0.0, hi=0.9)
        _num(f"{path}.contact_area_factor", self.contact_area_factor, lo=0, lo_open=True)
        _num(f"{path}.tensile_strength", self.tensile_strength, lo=0, allow_inf=True)
        _num(f"{path}.r_infl", self.r_infl, lo=2.0)
        _num(f"{path}.damping_ratio", self.damping_ratio, lo=0, hi=0.99)
        _num(f"{path}.friction", self.friction, lo=0)
        _num(f"{path}.friction_viscosity_ratio", self.friction_viscosity_ratio, lo=0)
        _num(f"{path}.penetration_fraction", self.penetration_fraction, lo=0, lo_open=True, hi=0.9)
        _num(f"{path}.tangential_stiffness", self.tangential_stiffness, lo=0, lo_open=True, hi=10.0)
        _num(f"{path}.rolling_friction", self.rolling_friction, lo=0, hi=10.0)
        _num(f"{path}.rolling_stiffness", self.rolling_stiffness, lo=0, lo_open=True, hi=10.0)

    @property
    def e_prime(self) -> float:
        return float(self.young if self.bar_modulus is None else self.bar_modulus)


@dataclass
class Body:
    """A body made of particles of one material.

    lattice: "cubic" or "fcc" fill the box [lo, hi] with spheres of ``radius``;
        "explicit" takes ``positions`` (n, 3) and ``radii`` (n,) or one radius;
        "random" places ``count`` grains (or as many as fill the volume ``fraction`` of
        the box) without overlap in [lo, hi] by seeded random sequential insertion
        (:func:`jaxdem.packing.random_packing`), of one ``radius`` or of radii uniform
        in ``radius = [r_min, r_max]``. A poured bed is a random body above a floor
        that the run settles under gravity (docs/granular.md, "A poured bed").
    positions: an (n, 3) array [m], or the path of a ``.csv`` or ``.npy`` file of
        columns x, y, z and optionally the radius (:func:`jaxdem.packing.read_positions`;
        in a scene file, relative to the file's folder). The file is read when the body
        is made: the body, and the scene a result stores, hold the array.
    count, fraction: the size of a random body, one of the two: a number of grains,
        or a volume fraction of the box (at most :data:`jaxdem.packing.MAX_FRACTION`),
        count = round(fraction V / <4/3 pi r^3>).
    seed: the seed of a random body's insertion (NumPy's default_rng): the same seed
        gives the same grains.
    mass_model: "cell" gives each particle the mass of its lattice cell (compact
        solids: the bulk density equals rho), "sphere" the mass of the sphere (grains);
        "auto" is "cell" for a bonded lattice body and "sphere" otherwise.
    velocity: initial velocity of every particle [m/s].
    angular_velocity: initial angular velocity of every particle about its own centre
        [rad/s] (its spin, not a rigid rotation of the body); needs ``run.rotations``.
    order: "given" keeps the particles in the order of ``positions`` (or the lattice's
        rows: z, then y, then x); "spatial" sorts them in rows of cells of one diameter
        (:func:`jaxdem.lattice.spatial_order`), so that particles near in space are
        near in memory. A step in random order costs up to 2x more
        (docs/performance.md, "Particle order"). Frames and the state follow the sorted order;
        the result's ``particles/source_index`` is each particle's row in the body's
        input.
    """

    name: str
    material: str
    lattice: str = "cubic"
    lo: Any = None
    hi: Any = None
    radius: float | None = None
    positions: Any = None
    radii: Any = None
    velocity: Any = (0.0, 0.0, 0.0)
    mass_model: str = "auto"
    angular_velocity: Any = (0.0, 0.0, 0.0)
    order: str = "given"
    count: int | None = None
    fraction: float | None = None
    seed: int = 0

    def __post_init__(self):
        # a positions file is read now, so that the body (and a stored scene) holds the
        # array; a file that cannot be read is reported by validate, naming the field
        self._positions_error = None
        if isinstance(self.positions, (str, os.PathLike)):
            source = os.fspath(self.positions)
            try:
                pos, rad = packing.read_positions(source)
            except packing.PositionsFileError as e:
                self._positions_error = (source, e.expected)
                return
            if rad is not None and (self.radii is not None or self.radius is not None):
                self._positions_error = (source, f"a file without a radius column, or no radius/radii: "
                                         f"{source} has a radius column and the body sets "
                                         f"{'radii' if self.radii is not None else 'radius'} too")
                return
            self.positions = pos
            if rad is not None:
                self.radii = rad

    def radius_bounds(self) -> tuple[float, float]:
        """(smallest, largest) radius of the body's particles [m] (fields valid)."""
        if self.lattice == "explicit":
            rad = np.asarray(self.radii if self.radii is not None else self.radius, np.float64)
            return float(np.min(rad)), float(np.max(rad))
        if self.lattice == "random" and np.ndim(self.radius) == 1:
            return float(self.radius[0]), float(self.radius[1])
        return float(self.radius), float(self.radius)

    def random_count(self) -> int:
        """Grains of a random body: ``count``, or the grains of ``fraction`` of the box."""
        if self.count is not None:
            return int(self.count)
        return packing.count_for_fraction(self.lo, self.hi, *self.radius_bounds(), float(self.fraction))

    def _validate_random(self, path: str) -> None:
        r = self.radius
        if isinstance(r, (list, tuple, np.ndarray)):
            if len(r) != 2:
                raise SceneError(f"{path}.radius", r, "a radius, or [r_min, r_max] of a random body")
            r_lo = _num(f"{path}.radius[0]", r[0], lo=0, lo_open=True)
            _num(f"{path}.radius[1]", r[1], lo=r_lo)
        else:
            _num(f"{path}.radius", r, lo=0, lo_open=True)
        r_lo, r_hi = self.radius_bounds()
        for k in ("positions", "radii"):
            if getattr(self, k) is not None:
                raise SceneError(f"{path}.{k}", getattr(self, k), "no value with lattice = "
                                 "\"random\" (the insertion makes the grains; \"explicit\" takes them)")
        if (self.count is None) == (self.fraction is None):
            raise SceneError(f"{path}.count", self.count, "a number of grains, or a volume fraction "
                             "(fraction), for a random body: one of the two")
        if self.count is not None:
            if isinstance(self.count, bool) or not isinstance(self.count, (int, np.integer)) \
                    or not 1 <= self.count <= packing.MAX_GRAINS:
                raise SceneError(f"{path}.count", self.count,
                                 f"a whole number of grains in [1, {packing.MAX_GRAINS:.0e}]")
        else:
            _num(f"{path}.fraction", self.fraction, lo=0, lo_open=True, hi=packing.MAX_FRACTION)
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise SceneError(f"{path}.seed", self.seed, "a whole number >= 0")
        lo, hi = _vec3(f"{path}.lo", self.lo), _vec3(f"{path}.hi", self.hi)
        for k in range(3):
            if hi[k] - lo[k] < 2 * r_hi * (1 - 1e-9):
                raise SceneError(f"{path}.hi[{k}]", float(hi[k]),
                                 f"at least lo[{k}] + 2*radius = {lo[k] + 2 * r_hi:g} "
                                 "so that the region holds one grain")
        if self.count is not None:
            n = int(self.count)
            phi = n * packing.mean_sphere_volume(r_lo, r_hi) / float(np.prod(hi - lo))
            if phi > packing.MAX_FRACTION:
                raise SceneError(f"{path}.count", self.count,
                                 f"at most the grains of a volume fraction {packing.MAX_FRACTION} of "
                                 f"the box (random insertion jams near 0.38, less in a box): "
                                 f"{n} grains fill {phi:.3g}")
        else:
            n = self.random_count()
            if n > packing.MAX_GRAINS:
                raise SceneError(f"{path}.fraction", self.fraction,
                                 f"a fraction of at most {packing.MAX_GRAINS:.0e} grains ({n} here)")

    def validate(self, path: str, materials: dict[str, Material]) -> None:
        _name(f"{path}.name", self.name)
        if not isinstance(self.material, str) or self.material not in materials:
            raise SceneError(f"{path}.material", self.material,
                             "the name of a material in the scene: " + ", ".join(sorted(materials)))
        _choice(f"{path}.lattice", self.lattice, ("cubic", "fcc", "explicit", "random"))
        _choice(f"{path}.mass_model", self.mass_model, ("auto", "cell", "sphere"))
        _choice(f"{path}.order", self.order, ("given", "spatial"))
        _vec3(f"{path}.velocity", self.velocity)
        _vec3(f"{path}.angular_velocity", self.angular_velocity)
        if isinstance(self.positions, (str, os.PathLike)):
            err = getattr(self, "_positions_error", None)
            if err is not None and err[0] == os.fspath(self.positions):
                raise SceneError(f"{path}.positions", err[0], err[1])
            raise SceneError(f"{path}.positions", os.fspath(self.positions),
                             "an (n, 3) array: a file name is read when the body is made "
                             "(Body(positions=\"file.csv\") or a scene file), not when set later")
        if self.lattice != "random":
            for k in ("count", "fraction"):
                if getattr(self, k) is not None:
                    raise SceneError(f"{path}.{k}", getattr(self, k), "no value unless lattice = \"random\"")
        if self.lattice == "random":
            self._validate_random(path)
        elif self.lattice == "explicit":
            if self.positions is None:
                raise SceneError(f"{path}.positions", None, "an (n, 3) array of particle centres")
            pos = _array(f"{path}.positions", self.positions, "a non-empty (n, 3) array of numbers")
            if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] == 0:
                raise SceneError(f"{path}.positions", self.positions, "a non-empty (n, 3) array")
            bad = np.argwhere(~np.isfinite(pos))
            if len(bad):
                i, k = bad[0]
                raise SceneError(f"{path}.positions[{i}][{k}]", pos[i, k], "a finite number")
            rad = self.radii if self.radii is not None else self.radius
            if rad is None:
                raise SceneError(f"{path}.radii", None, "a radius or an (n,) array of radii")
            field = f"{path}.radii" if self.radii is not None else f"{path}.radius"
            rad = _array(field, rad, "a radius or an (n,) array of radii")
            rad = np.broadcast_to(rad, (pos.shape[0],)) if rad.ndim == 0 else rad
            if rad.shape != (pos.shape[0],):
                raise SceneError(f"{path}.radii", self.radii, f"{pos.shape[0]} radii, one per particle")
            for i, r in enumerate(rad):
                if not (np.isfinite(r) and r > 0):
                    raise SceneError(f"{path}.radii[{i}]", float(r), "a finite radius > 0")
        else:
            _num(f"{path}.radius", self.radius, lo=0, lo_open=True)
            lo, hi = _vec3(f"{path}.lo", self.lo), _vec3(f"{path}.hi", self.hi)
            for k in range(3):
                if hi[k] - lo[k] < 2 * self.radius * (1 - 1e-9):
                    raise SceneError(f"{path}.hi[{k}]", float(hi[k]),
                                     f"at least lo[{k}] + 2*radius = {lo[k] + 2 * self.radius:g} "
                                     "so that the region holds one particle")

    def particles(self, material: Material, path: str = "body") -> dict[str, np.ndarray]:
        """Centres, radii and mass volumes of this body's particles, in the body's
        ``order``, and the row of each in the body's input (``source_index``; a random
        body's input is the insertion's packing, in rows). ``path`` names the body in
        the error of a random body the insertion cannot fill."""
        if self.lattice == "explicit":
            pos = np.asarray(self.positions, dtype=np.float64)
            rad = self.radii if self.radii is not None else self.radius
            rad = np.broadcast_to(np.asarray(rad, dtype=np.float64), (len(pos),)).copy()
        elif self.lattice == "random":
            n = self.random_count()
            try:
                pos, rad = packing.random_packing(self.lo, self.hi, *self.radius_bounds(), n, int(self.seed))
            except packing.PackingError as e:
                key = "count" if self.count is not None else "fraction"
                raise SceneError(f"{path}.{key}", getattr(self, key),
                                 f"grains random sequential insertion can place in the box: it {e}; "
                                 "ask for fewer grains or a larger box (or another seed)") from None
        else:
            pos = lattice_points(self.lattice, self.lo, self.hi, 2.0 * self.radius)
            rad = np.full(len(pos), float(self.radius))
        model = self.mass_model
        if model == "auto":
            bonded = material.tensile_strength > 0 and self.lattice in CELL_VOLUME
            model = "cell" if bonded else "sphere"
        if model == "cell":
            vol = CELL_VOLUME[self.lattice] * (2.0 * rad) ** 3
        else:
            vol = np.pi * (2.0 * rad) ** 3 / 6.0
        src = np.arange(len(pos))
        if self.order == "spatial" and len(pos):
            src = spatial_order(pos, 2.0 * float(np.max(rad)))
            pos, rad, vol = pos[src], rad[src], vol[src]
        return {"position": pos, "radius": rad, "volume": vol, "source_index": src}


@dataclass
class _Boundary:
    """Fields every rigid boundary has (keyword-only after the name).

    young: E of the boundary, combined with the particle's E' in series.
    friction: particle-boundary mu_d of Eq. 5. damping_ratio, friction_viscosity_ratio:
    the pair values for particle-boundary contacts (default: the particle material's).
    velocity: constant velocity [m/s] from ``motion_start`` to ``motion_end`` [s]
    (default: from 0, for ever); the boundary rests otherwise.
    motion: a prescribed velocity history instead, a table ``[[t, vx, vy, vz], ...]``
    [s, m/s] of strictly increasing times: the velocity is linear between rows, the
    first row's before its time and the last row's after (:mod:`jaxdem.motion`; the
    displacement is its exact integral). With a table, ``velocity``, ``motion_start``
    and ``motion_end`` keep their defaults.
    """

    name: str
    _: KW_ONLY
    young: float
    friction: float = 0.0
    damping_ratio: float | None = None
    friction_viscosity_ratio: float | None = None
    velocity: Any = (0.0, 0.0, 0.0)
    motion_start: float = 0.0
    motion_end: float | None = None
    motion: Any = None

    def validate(self, path):
        _name(f"{path}.name", self.name)
        _num(f"{path}.young", self.young, lo=0, lo_open=True)
        _num(f"{path}.friction", self.friction, lo=0)
        if self.damping_ratio is not None:
            _num(f"{path}.damping_ratio", self.damping_ratio, lo=0, hi=0.99)
        if self.friction_viscosity_ratio is not None:
            _num(f"{path}.friction_viscosity_ratio", self.friction_viscosity_ratio, lo=0)
        _vec3(f"{path}.velocity", self.velocity)
        t0 = _num(f"{path}.motion_start", self.motion_start, lo=0)
        if self.motion_end is not None:
            _num(f"{path}.motion_end", self.motion_end, lo=t0, lo_open=True)
        if self.motion is not None:
            motion_table(f"{path}.motion", self.motion)
            for k, default in (("velocity", None), ("motion_start", 0.0), ("motion_end", None)):
                v = getattr(self, k)
                moved = np.any(np.asarray(v, float) != 0) if k == "velocity" else v != default
                if moved:
                    raise SceneError(f"{path}.{k}", list(v) if k == "velocity" else v,
                                     f"its default with a motion table ({path}.motion gives the "
                                     "whole velocity history)")


@dataclass
class Plane(_Boundary):
    """An infinite rigid plane through ``point`` with unit ``normal`` pointing to the
    side where the particles are (other fields: :class:`_Boundary`)."""

    point: Any = None
    normal: Any = None
    kind = "plane"

    def validate(self, path):
        super().validate(path)
        _vec3(f"{path}.point", self.point)
        _vec3(f"{path}.normal", self.normal, unit=True)


@dataclass
class Box(_Boundary):
    """A finite rigid axis-aligned box (a plate, a blade, a support) centred at
    ``center`` with half edge lengths ``half_size``; particles stay outside it
    (other fields: :class:`_Boundary`)."""

    center: Any = None
    half_size: Any = None
    kind = "box"

    def validate(self, path):
        super().validate(path)
        _vec3(f"{path}.center", self.center)
        h = _vec3(f"{path}.half_size", self.half_size)
        for k in range(3):
            if h[k] <= 0:
                raise SceneError(f"{path}.half_size[{k}]", float(h[k]), "a half edge length > 0")


@dataclass
class Load:
    """A prescribed constant force [N] on a body, shared among its particles in
    proportion to their mass (a uniform acceleration of the body)."""

    body: str
    force: Any

    def validate(self, path, bodies):
        if self.body not in bodies:
            raise SceneError(f"{path}.body", self.body, "the name of a body: " + ", ".join(bodies))
        _vec3(f"{path}.force", self.force)


@dataclass
class Group:
    """A set of particles with a constraint and/or a load (LAMMPS ``group`` + ``fix``,
    YADE's blocked DOFs), chosen by a box region or an index list.

    Selection (one of the two): ``region = {lo = [..], hi = [..]}`` [m], the particles
    whose centre lies in the box (its faces included, to 1e-6 of the smallest radius),
    of ``body`` only if given; ``indices = [..]``, particle numbers: with ``body`` the
    rows of that body's input (its ``positions`` rows, or its lattice's rows: z, then y,
    then x), without it the scene's particle numbers (bodies in order, as in the result
    file's ``/particles``).

    Constraint (none, or one of): ``fix = "clamped"``: every component held, the
    particles stay exactly where they started (v = 0); ``velocity = [vx, vy, vz]``
    [m/s]: a constant prescribed velocity, a component given as nan (None in Python)
    left free; ``motion``: a table ``[[t, vx, vy, vz], ...]`` as a boundary's
    (:mod:`jaxdem.motion`, nan columns free). A held component's velocity is set in the
    leapfrog (Eq. 11) and its displacement is the exact integral of the prescribed
    velocity; its body's initial ``velocity`` is overridden. The force the constraint
    takes (the support reaction: the particles' force on the support, sum of F_i - m_i
    a_i over the held components, as a boundary's reaction) is recorded under
    ``/groups/<name>``. A particle is in one constrained group at most.

    Load: ``force = [fx, fy, fz]`` [N], the total force on the group, shared equally
    among its particles (LAMMPS ``fix addforce`` is per particle: multiply by the
    count), constant in time, booked as external work. It may act only on free
    components (a held one would pass it straight to the support reaction).
    """

    name: str
    body: str | None = None
    region: Any = None
    indices: Any = None
    fix: str = "free"
    velocity: Any = None
    motion: Any = None
    force: Any = None

    @property
    def constrained(self) -> bool:
        return self.fix == "clamped" or self.velocity is not None or self.motion is not None

    def table(self) -> np.ndarray:
        """The prescribed motion as a table (K, 4), nan in the free components; zeros
        for a clamp."""
        if self.fix == "clamped":
            return np.zeros((1, 4))
        if self.motion is not None:
            return np.asarray(self.motion, dtype=np.float64).reshape(-1, 4)
        return np.asarray([[0.0, *np.asarray(self.velocity, dtype=np.float64)]])

    def held(self) -> np.ndarray:
        """Which components (x, y, z) the constraint holds."""
        if not self.constrained:
            return np.zeros(3, bool)
        return ~np.isnan(self.table()[0, 1:])

    def validate(self, path, bodies) -> None:
        _name(f"{path}.name", self.name)
        if self.body is not None and self.body not in bodies:
            raise SceneError(f"{path}.body", self.body, "the name of a body: " + ", ".join(bodies))
        if (self.region is None) == (self.indices is None):
            raise SceneError(f"{path}.region", self.region, "a selection: either region = {lo = [x, y, z], "
                             "hi = [x, y, z]} or indices = [...] (one of the two)")
        if self.region is not None:
            r = self.region
            if not isinstance(r, dict) or set(r) != {"lo", "hi"}:
                raise SceneError(f"{path}.region", r, "a table {lo = [x, y, z], hi = [x, y, z]} [m]")
            lo, hi = _vec3(f"{path}.region.lo", r["lo"]), _vec3(f"{path}.region.hi", r["hi"])
            for k in range(3):
                if hi[k] < lo[k]:
                    raise SceneError(f"{path}.region.hi[{k}]", float(hi[k]), f"at least region.lo[{k}] = {lo[k]:g}")
        else:
            v = self.indices
            bad = isinstance(v, (str, bytes, dict, bool)) or not hasattr(v, "__len__") or len(v) == 0
            if bad:
                raise SceneError(f"{path}.indices", v, "a non-empty list of particle numbers (integers >= 0)")
            seen = set()
            for k, i in enumerate(v):
                if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or i < 0:
                    raise SceneError(f"{path}.indices[{k}]", i, "a particle number (an integer >= 0)")
                if int(i) in seen:
                    raise SceneError(f"{path}.indices[{k}]", i, "a particle listed once")
                seen.add(int(i))
        _choice(f"{path}.fix", self.fix, ("free", "clamped"))
        given = [k for k in ("velocity", "motion") if getattr(self, k) is not None]
        if self.fix == "clamped" and given:
            raise SceneError(f"{path}.{given[0]}", getattr(self, given[0]),
                             "no prescribed velocity on a clamped group (fix = \"clamped\" holds it at rest)")
        if len(given) == 2:
            raise SceneError(f"{path}.motion", self.motion, "no motion table with a velocity (one of the two)")
        if self.velocity is not None:
            a = _array(f"{path}.velocity", self.velocity, "a list of 3 numbers (nan: a free component)")
            if a.shape != (3,):
                raise SceneError(f"{path}.velocity", self.velocity, "a list of 3 numbers (nan: a free component)")
            for k in range(3):
                if math.isinf(a[k]):
                    raise SceneError(f"{path}.velocity[{k}]", float(a[k]), "a finite number or nan (free)")
            if np.isnan(a).all():
                raise SceneError(f"{path}.velocity", self.velocity, "at least one component that is not nan")
        if self.motion is not None:
            a = motion_table(f"{path}.motion", self.motion, free=True)
            if np.isnan(a[0, 1:]).all():
                raise SceneError(f"{path}.motion", self.motion, "at least one velocity column that is not nan")
        if self.force is not None:
            f = _vec3(f"{path}.force", self.force)
            held = self.held()
            for k in range(3):
                if held[k] and f[k] != 0:
                    what = "a clamped group" if self.fix == "clamped" else f"component {k}, which the constraint holds"
                    raise SceneError(f"{path}.force[{k}]", float(f[k]),
                                     f"0 on {what}: the support would take the load (load a free "
                                     "component, or another group)")
        if not self.constrained and self.force is None:
            raise SceneError(f"{path}.fix", self.fix, "a group that does something: fix = \"clamped\", "
                             "a velocity, a motion table or a force")

    def select(self, path, bodies, parts, offsets, tol) -> np.ndarray:
        """The scene's numbers of the particles this group selects (sorted), from every
        body's particles ``parts`` (:meth:`Body.particles`) and the number of each
        body's first particle ``offsets``; an empty selection is a SceneError."""
        names = [b.name for b in bodies]
        if self.indices is not None:
            idx = np.asarray([int(i) for i in self.indices])
            if self.body is not None:
                b = names.index(self.body)
                src = parts[b]["source_index"]
                n = len(src)
                if idx.max() >= n:
                    k = int(np.argmax(idx >= n))
                    raise SceneError(f"{path}.indices[{k}]", int(idx[k]),
                                     f"a particle of body {self.body!r}: 0 to {n - 1}")
                where = np.empty(n, int)
                where[src] = np.arange(n)
                return np.sort(offsets[b] + where[idx])
            n = offsets[-1]
            if idx.max() >= n:
                k = int(np.argmax(idx >= n))
                raise SceneError(f"{path}.indices[{k}]", int(idx[k]), f"a particle of the scene: 0 to {n - 1}")
            return np.sort(idx)
        lo = np.asarray(self.region["lo"], np.float64) - tol
        hi = np.asarray(self.region["hi"], np.float64) + tol
        out = []
        for b, p in enumerate(parts):
            if self.body is not None and names[b] != self.body:
                continue
            x = p["position"]
            inside = np.all((x >= lo) & (x <= hi), axis=1)
            out.append(offsets[b] + np.flatnonzero(inside))
        sel = np.concatenate(out) if out else np.zeros(0, int)
        if not len(sel):
            where = f" of body {self.body!r}" if self.body is not None else ""
            raise SceneError(f"{path}.region", self.region, f"a box that holds the centre of at least one "
                             f"particle{where}")
        return np.sort(sel)


def select_groups(scene, parts) -> list[np.ndarray]:
    """Every group's particles (scene numbers, :meth:`Group.select`); a particle in two
    constrained groups is a SceneError."""
    offsets = np.concatenate([[0], np.cumsum([len(p["radius"]) for p in parts])]).astype(int)
    rmin = min(float(np.min(p["radius"])) for p in parts if len(p["radius"]))
    owner = np.full(int(offsets[-1]), -1)
    out = []
    for k, g in enumerate(scene.groups):
        path = f"groups[{k}]"
        sel = g.select(path, scene.bodies, parts, offsets, 1e-6 * rmin)
        if g.constrained:
            taken = owner[sel] >= 0
            if taken.any():
                i = int(sel[np.argmax(taken)])
                key = "region" if g.region is not None else "indices"
                raise SceneError(f"{path}.{key}", getattr(g, key),
                                 f"particles of no other constrained group: particle {i} is in "
                                 f"{scene.groups[owner[i]].name!r} too (one constraint per particle)")
            owner[sel] = k
        out.append(sel)
    return out


@dataclass
class Run:
    """Run settings.

    t_end: simulated time [s]. dt: time step [s], or None for the smaller of dt_safety x
    the estimated stability limit and the step that resolves every contact kind with
    contact_steps steps per collision, shrunk to divide the reaction interval (the
    frame interval where it is longer) into whole steps, so that the last frame is at
    t_end (jaxdem.build.fit_dt); a dt above the stability limit is refused unless
    force_dt, one that under-resolves a contact kind is warned about
    (jaxdem.errors.AccuracyWarning), one that does not divide frame_interval is refused.
    contact_steps: steps per binary collision (its duration over dt) the time step must
    give every unbonded contact kind (grain-grain per material pair, grain-wall per
    boundary): "auto" (default) 8 + 400 zeta for a kind of damping ratio zeta, which
    holds the restitution of one collision within 1 % of the model's
    (docs/speed-accuracy.md, "Steps per contact"); a number N >= 1: N for every kind; 0:
    no requirement (the stability rule alone: fastest, restitution errors of 10-50 %).
    frame_interval / reaction_interval: output spacing [s] of particle frames and of
    boundary reactions (default: 50 frames per run, 10 reaction samples per frame; a
    reaction interval is rounded to divide the frame interval, jaxdem.build.reaction_samples).
    global_damping: gamma [1/s] of an extra viscous force -gamma m v (quasi-static runs).
    contact_coordination: number of contacts per particle assumed by the time-step
    estimate. neighbor_skin: skin of the contact neighbour list [m] (default R_min);
    neighbor_capacity_multiplier: room allocated in the list per pair found.
    bond_tolerance: relative tolerance of the influence-radius test.
    surface_correction: give the bonds of a lattice body's surface particles the
        stiffness of their missing neighbours (:func:`jaxdem.bonds.bond_completion`), so
        that a member a few particles across is as stiff as the periodic tensor its
        material was calibrated on (docs/calibration.md, "Members"); false: every bond
        a (r_e / 2 rbar)^p A0, soft skins.
    chunk_steps: steps per compiled chunk between overflow checks and file writes.
    max_memory: bytes the run may use (default: the memory available); a scene whose
    estimated need is larger is refused before anything is allocated (jaxdem.checks).
    tangential: the tangential contact force: "eq5" (default, the paper's Eq. 5, a
    function of the sliding velocity only) or "history" (a Cundall-Strack spring whose
    tangential displacement each contact remembers, capped at mu |F_n|: static
    friction; :mod:`jaxdem.granular`).
    rotations: give grains angular velocities (moment of inertia 2/5 m R^2) driven by
    the torques of the tangential and rolling forces; default false (the paper's
    particles do not rotate).
    health: what the runner does when a chunk fails a health check (:mod:`jaxdem.health`:
    the energy balance, particles through a boundary or outside the scene's extent,
    pairs past the barrier's minimum distance): "stop" (default: a
    :class:`jaxdem.runner.HealthError` naming the step, the particle or boundary and the
    quantity, every good frame kept), "warn" (a :class:`jaxdem.health.HealthWarning`,
    the run goes on) or "off".
    energy_tolerance: the largest energy-balance error allowed, relative to the run's
    energy scale (the largest magnitude any term of the balance has reached).
    """

    t_end: float = 0.01
    dt: float | None = None
    dt_safety: float = 0.5
    force_dt: bool = False
    frame_interval: float | None = None
    reaction_interval: float | None = None
    gravity: Any = (0.0, 0.0, 0.0)
    global_damping: float = 0.0
    contact_coordination: int = 6
    neighbor_skin: float | None = None
    neighbor_capacity_multiplier: float = 1.25
    bond_tolerance: float = 1e-6
    surface_correction: bool = True
    chunk_steps: int = 2000
    precision: str = "float32"
    max_memory: float | None = None
    tangential: str = "eq5"
    rotations: bool = False
    health: str = "stop"
    energy_tolerance: float = 0.1
    contact_steps: Any = "auto"
    log_interval: int = 0

    def validate(self, path="run"):
        _num(f"{path}.t_end", self.t_end, lo=0, lo_open=True)
        if self.dt is not None:
            _num(f"{path}.dt", self.dt, lo=0, lo_open=True)
        _num(f"{path}.dt_safety", self.dt_safety, lo=0, lo_open=True, hi=1.0)
        if not isinstance(self.force_dt, bool):
            raise SceneError(f"{path}.force_dt", self.force_dt, "true or false")
        for k in ("frame_interval", "reaction_interval", "neighbor_skin"):
            if getattr(self, k) is not None:
                _num(f"{path}.{k}", getattr(self, k), lo=0, lo_open=True)
        _vec3(f"{path}.gravity", self.gravity)
        _num(f"{path}.global_damping", self.global_damping, lo=0)
        _num(f"{path}.neighbor_capacity_multiplier", self.neighbor_capacity_multiplier, lo=1.0)
        for k, lo in (("contact_coordination", 0), ("chunk_steps", 1)):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise SceneError(f"{path}.{k}", v, f"an integer >= {lo}")
        _num(f"{path}.bond_tolerance", self.bond_tolerance, lo=0, hi=0.1)
        if not isinstance(self.surface_correction, bool):
            raise SceneError(f"{path}.surface_correction", self.surface_correction, "true or false")
        _choice(f"{path}.precision", self.precision, ("float32", "float64"))
        if self.max_memory is not None:
            _num(f"{path}.max_memory", self.max_memory, lo=0, lo_open=True)
        _choice(f"{path}.tangential", self.tangential, ("eq5", "history"))
        if self.contact_steps != "auto":
            if isinstance(self.contact_steps, str):
                raise SceneError(f"{path}.contact_steps", self.contact_steps,
                                 "\"auto\" or a number of steps per contact >= 0 (0: no requirement)")
            _num(f"{path}.contact_steps", self.contact_steps, lo=0, hi=1e6)
        if not isinstance(self.rotations, bool):
            raise SceneError(f"{path}.rotations", self.rotations, "true or false")
        _choice(f"{path}.health", self.health, ("stop", "warn", "off"))
        if isinstance(self.log_interval, bool) or not isinstance(self.log_interval, int) or self.log_interval < 0:
            raise SceneError(f"{path}.log_interval", self.log_interval,
                             "a whole number of steps >= 0 between thermo lines (0: none)")
        _num(f"{path}.energy_tolerance", self.energy_tolerance, lo=0, lo_open=True)


@dataclass
class Scene:
    """Everything a run needs. Build it in Python or read it with
    :func:`jaxdem.config.load_scene`."""

    materials: list[Material]
    bodies: list[Body]
    boundaries: list = field(default_factory=list)
    loads: list[Load] = field(default_factory=list)
    run: Run = field(default_factory=Run)
    name: str = "scene"
    groups: list = field(default_factory=list)

    def material_map(self) -> dict[str, Material]:
        return {m.name: m for m in self.materials}

    def validate(self) -> None:
        """Check every field; raise :class:`SceneError` on the first bad one."""
        self._check_types()
        self._check_parts()
        self.run.validate()
        self._check_combinations()
        self._check_particles()

    def _check_types(self) -> None:
        """The scene's lists hold what they name: materials and bodies (at least one
        of each), boundaries, loads; run a Run, name a string."""
        if not isinstance(self.materials, list) or not self.materials:
            raise SceneError("materials", self.materials, "at least one material")
        if not isinstance(self.bodies, list) or not self.bodies:
            raise SceneError("bodies", self.bodies, "at least one body")
        for key, cls in (("materials", Material), ("bodies", Body)):
            for k, x in enumerate(getattr(self, key)):
                if not isinstance(x, cls):
                    raise SceneError(f"{key}[{k}]", x, f"a {cls.__name__}")
        if not isinstance(self.boundaries, list):
            raise SceneError("boundaries", self.boundaries, "a list of Plane and Box")
        if not isinstance(self.loads, list) or not all(isinstance(x, Load) for x in self.loads):
            raise SceneError("loads", self.loads, "a list of Load")
        if not isinstance(self.run, Run):
            raise SceneError("run", self.run, "a Run")
        if not isinstance(self.name, str):
            raise SceneError("name", self.name, "a string")

    def _check_parts(self) -> None:
        """Each material, body, boundary, load and group valid, and named once
        (bodies, boundaries and groups share names)."""
        seen = set()
        for k, m in enumerate(self.materials):
            m.validate(f"materials.{getattr(m, 'name', k)}")
            if m.name in seen:
                raise SceneError(f"materials.{m.name}.name", m.name, "a name used once")
            seen.add(m.name)
        mats = self.material_map()
        names = set()
        for k, b in enumerate(self.bodies):
            b.validate(f"bodies[{k}]", mats)
            if b.name in names:
                raise SceneError(f"bodies[{k}].name", b.name, "a name used once")
            names.add(b.name)
        for k, b in enumerate(self.boundaries):
            if not isinstance(b, (Plane, Box)):
                raise SceneError(f"boundaries[{k}]", b, "a Plane or a Box")
            b.validate(f"boundaries[{k}]")
            if b.name in names:
                raise SceneError(f"boundaries[{k}].name", b.name, "a name used once (bodies and boundaries share names)")
            names.add(b.name)
        body_names = [b.name for b in self.bodies]
        for k, ld in enumerate(self.loads):
            ld.validate(f"loads[{k}]", body_names)
        if not isinstance(self.groups, list) or not all(isinstance(g, Group) for g in self.groups):
            raise SceneError("groups", self.groups, "a list of Group")
        for k, g in enumerate(self.groups):
            g.validate(f"groups[{k}]", body_names)
            if g.name in names:
                raise SceneError(f"groups[{k}].name", g.name,
                                 "a name used once (bodies, boundaries and groups share names)")
            names.add(g.name)

    def _check_combinations(self) -> None:
        """Settings that go together: rolling friction and initial spins only where the
        grains rotate (run.rotations); the cell mass model only for lattice bodies."""
        if not self.run.rotations:
            for m in self.materials:
                if m.rolling_friction > 0:
                    raise SceneError(f"materials.{m.name}.rolling_friction", m.rolling_friction,
                                     "0 unless run.rotations = true (a rolling torque needs rotating grains)")
            for k, b in enumerate(self.bodies):
                if np.any(np.asarray(b.angular_velocity, float) != 0):
                    raise SceneError(f"bodies[{k}].angular_velocity", list(b.angular_velocity),
                                     "(0, 0, 0) unless run.rotations = true")
        for k, b in enumerate(self.bodies):
            if b.lattice in ("explicit", "random") and b.mass_model == "cell":
                raise SceneError(f"bodies[{k}].mass_model", "cell",
                                 f"'sphere' or 'auto' for an {b.lattice} body (it has no lattice cell)")

    def _check_particles(self) -> None:
        """Every body has particles, the scene fits in memory (counted, not made: a
        scene too large is refused before allocation), its geometry is sound and its
        groups select particles."""
        mats = self.material_map()
        from .checks import check_geometry, check_memory, particle_counts
        counts = particle_counts(self)
        for k, b in enumerate(self.bodies):
            if counts[k] == 0:
                raise SceneError(f"bodies[{k}]", b.name, "a body with at least one particle")
        check_memory(self, counts, n_frames=1, frames_per_chunk=1)   # frames: after build
        parts = [b.particles(mats[b.material], f"bodies[{k}]") for k, b in enumerate(self.bodies)]
        check_geometry(self, parts)
        if self.groups:
            select_groups(self, parts)

    def replace(self, **kw) -> "Scene":
        return dataclasses.replace(self, **kw)
