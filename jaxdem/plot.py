"""Standard figures of any result (``jaxdem plot FILE.h5``) and animations.

Figures: energies against time, the reaction of every boundary (and the support
reaction of every constrained group) against time,
snapshots of the particles (projected on the plane of the two largest extents)
coloured by a chosen field, and the broken-bond fraction against time.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from .errors import SceneError
from .io import total_energy

FIELDS = ("displacement_x", "displacement_y", "displacement_z", "displacement", "speed",
          "broken_bonds", "stress_xx", "stress_yy", "stress_zz", "pressure")


def _mpl():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def field_values(res: dict, k: int, field: str) -> np.ndarray:
    """Per-particle values of ``field`` at frame k, and its label."""
    fr = res["frames"]
    if field not in FIELDS:
        raise SceneError("--field", field, "one of " + ", ".join(FIELDS))
    if field.startswith("displacement_"):
        return fr["displacement"][k][:, "xyz".index(field[-1])]
    if field == "displacement":
        return np.linalg.norm(fr["displacement"][k], axis=1)
    if field == "speed":
        return np.linalg.norm(fr["velocity"][k], axis=1)
    if field == "broken_bonds":
        return fr["broken_bonds"][k].astype(float)
    s = fr["stress"][k]
    if field == "pressure":
        return -np.trace(s, axis1=1, axis2=2) / 3
    a = "xyz".index(field[-2])
    return s[:, a, a]


UNITS = {"speed": "m/s", "broken_bonds": "", "pressure": "Pa"}


def _label(field):
    unit = UNITS.get(field, "m" if field.startswith("displacement") else "Pa")
    return f"{field} [{unit}]" if unit else field


def view_axes(res: dict):
    """The two axes of largest extent of the initial configuration (for a side view)."""
    x0 = res["particles"].get("initial_position", res["frames"]["position"][0])
    ext = np.ptp(x0, axis=0)
    a, b = sorted(np.argsort(ext)[-2:])
    if 2 in (a, b) and a != 2 and ext[2] > 0:   # keep z vertical when it is one of them
        return a, 2
    return a, b


def _limits(res, a, b):
    x = res["frames"]["position"]
    r = res["particles"]["radius"].max()
    lo = x[..., [a, b]].min(axis=(0, 1)) - 2 * r
    hi = x[..., [a, b]].max(axis=(0, 1)) + 2 * r
    return lo, hi


def snapshot(ax, res, k, field, vmin=None, vmax=None, cmap="viridis"):
    """Particles of frame k as circles of their true radius, side view."""
    from matplotlib.collections import EllipseCollection

    a, b = view_axes(res)
    x = res["frames"]["position"][k]
    c = field_values(res, k, field)
    order = np.argsort(x[:, 3 - a - b])   # draw back to front
    d = 2 * res["particles"]["radius"][order]
    coll = EllipseCollection(d, d, np.zeros_like(d), units="xy", offsets=x[order][:, [a, b]],
                             offset_transform=ax.transData, cmap=cmap, linewidths=0)
    coll.set_array(c[order])
    coll.set_clim(vmin, vmax)
    ax.add_collection(coll)
    lo, hi = _limits(res, a, b)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("xyz"[a] + " [m]")
    ax.set_ylabel("xyz"[b] + " [m]")
    ax.set_title(f"t = {res['frames']['time'][k]:.4g} s", fontsize=9)
    return coll


def snapshots_figure(res: dict, field: str = "displacement_x"):
    """Four frames (the first, a third, two thirds, the last) side views in one figure,
    one colour scale: a domain wider than tall gets them one above the other, a taller
    one side by side, each panel sized to the domain's aspect (stacked, a tall domain
    left most of each row empty)."""
    plt = _mpl()
    nf = len(res["frames"]["time"])
    picks = sorted(set([0, nf // 3, 2 * nf // 3, nf - 1]))
    vals = np.concatenate([field_values(res, k, field) for k in picks])
    vmin, vmax = np.percentile(vals, [1, 99]) if len(vals) else (0, 1)
    a, b = view_axes(res)
    lo, hi = _limits(res, a, b)
    aspect = (hi[1] - lo[1]) / max(hi[0] - lo[0], 1e-12)   # height / width of a panel
    n = len(picks)
    if aspect <= 1:   # wide: a column of panels 7 in wide
        fig, axes = plt.subplots(n, 1, figsize=(8, min(12, 1.0 + n * 7 * aspect + 0.6 * n)),
                                 squeeze=False, layout="constrained")
        axes = axes[:, 0]
    else:             # tall: a row of panels up to 6 in high
        h = min(6.0, 14.0 * aspect / n)
        fig, axes = plt.subplots(1, n, figsize=(1.6 + n * (h / aspect + 0.7), h + 0.9),
                                 squeeze=False, layout="constrained")
        axes = axes[0]
    for ax, k in zip(axes, picks):
        sc = snapshot(ax, res, k, field, vmin, vmax)
    fig.colorbar(sc, ax=axes.tolist(), label=_label(field))
    return fig


def standard_figures(res: dict, out_dir: Path, field: str = "displacement_x") -> list[Path]:
    """Write the standard figures of a result as PNG files; returns their paths."""
    plt = _mpl()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = res["path"].stem
    paths = []
    e = res["energy"]
    fig, ax = plt.subplots(figsize=(7, 4))
    for k in ("kinetic", "elastic", "gravity", "dissipated", "fracture", "boundary_work", "external_work"):
        if k in e and np.ptp(e[k]) > 0:
            ax.plot(e["time"], e[k], label=k)
    ax.plot(e["time"], total_energy(e), "k--", label="balance (constant)")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("energy [J]")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out_dir / f"{stem}_energy.png"))
    supports = {**res["boundaries"], **res.get("groups", {})}   # boundaries and constrained groups
    if supports:
        fig, ax = plt.subplots(figsize=(7, 4))
        for name, bd in supports.items():
            if len(bd["force"]):
                ax.plot(bd["time"], np.linalg.norm(bd["force"], axis=1), label=name)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("|reaction| [N]")
        ax.legend(fontsize=8)
        paths.append(_save(fig, out_dir / f"{stem}_reactions.png"))
    paths.append(_save(snapshots_figure(res, field), out_dir / f"{stem}_snapshots_{field}.png", tight=False))
    if len(res["bonds"].get("pairs", [])):
        fig, ax = plt.subplots(figsize=(7, 3.5))
        ax.plot(res["frames"]["time"], 1 - res["frames"]["bond_intact"].mean(axis=1))
        ax.set_xlabel("t [s]")
        ax.set_ylabel("broken bond fraction")
        paths.append(_save(fig, out_dir / f"{stem}_fracture.png"))
    return paths


def animate(res: dict, out: Path | None = None, field: str = "displacement_x", fps: int = 15) -> Path:
    """An animation of the run coloured by ``field``: MP4 where ffmpeg exists, else GIF."""
    plt = _mpl()
    from matplotlib import animation

    fr = res["frames"]
    nf = len(fr["time"])
    vals = np.concatenate([field_values(res, k, field) for k in range(nf)])
    vmin, vmax = np.percentile(vals, [1, 99])
    fig, ax = plt.subplots(figsize=(8, 4), layout="constrained")
    sc = snapshot(ax, res, 0, field, vmin, vmax)
    fig.colorbar(sc, ax=ax, label=_label(field))
    a, b = view_axes(res)

    def update(k):
        x = fr["position"][k]
        order = np.argsort(x[:, 3 - a - b])
        sc.set_offsets(x[order][:, [a, b]])
        sc.set_array(field_values(res, k, field)[order])
        ax.set_title(f"t = {fr['time'][k]:.4g} s")
        return (sc,)

    anim = animation.FuncAnimation(fig, update, frames=nf, blit=False)
    if shutil.which("ffmpeg"):
        out = Path(out) if out else res["path"].with_suffix(".mp4")
        anim.save(out, writer=animation.FFMpegWriter(fps=fps))
    else:
        out = Path(out) if out else res["path"].with_suffix(".gif")
        anim.save(out, writer=animation.PillowWriter(fps=fps))
    plt.close(fig)
    return out


def _save(fig, path, tight=True):
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt
    plt.close(fig)
    return path
