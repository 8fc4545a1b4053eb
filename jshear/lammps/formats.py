"""Frames of a DEM sweep as files other tools read: LAMMPS text dumps and extended XYZ
(OVITO reads both, ASE the XYZ), and LAMMPS text dumps read back. Nothing here needs
LAMMPS.

Axes: jshear's (x, z) plane is the files' (x, y) plane, jshear's omega their omega_z.
Particles keep jshear's order, with the atom types of the LAMMPS scene
(`jshear.lammps`): bulk grains are atoms 1..n (type BULK), then the bottom wall's grains
(BOTTOM) and the top wall's (TOP). Numbers are written in full precision (%.17g), so a
dump reads back to the same doubles.
"""

from __future__ import annotations

import dataclasses as _dc
import os

import numpy as np

from jshear.dem.config import DemParams, scene_geometry

# Atom types of bulk grains, bottom-wall grains and top-wall grains.
BULK, BOTTOM, TOP = 1, 2, 3


def float_text(x) -> str:
    """A float as the shortest text that reads back to the same double."""
    return repr(float(x))


def frames_of(result, param_index: int = 0, seed_index: int = 0) -> dict:
    """One member's frames of a DEM Result (saved with frames=True), with what a dump
    needs besides.

    Args:
      result: a DEM `jshear.Result` with frames (`jshear.load` of its file works too).
      param_index, seed_index: the member (its vw and seed).

    Returns:
      dict: "time" `[F]`, "pos" `[F, N, 2]` (bulk then wall grains), "radius" `[F, N]`,
      "vel" `[F, n, 2]`, "omega" `[F, n]` (bulk), "type" `[N]` (BULK, BOTTOM, TOP),
      "lx", "box_z" (the scene's box) and "vw" (the member's wall speed).
    """
    if not result.frames:
        raise ValueError("this result has no frames (run the sweep with frames=True)")
    fr = result.frames
    pos = np.asarray(fr["pos"][param_index, seed_index])
    n = np.asarray(fr["vel"]).shape[-2]
    nw = (pos.shape[1] - n) // 2
    params = result.params
    names = {f.name for f in _dc.fields(DemParams)}
    kw = {k: params[k] for k in names if k in params and k != "packings"}
    box_z = scene_geometry(DemParams(**kw).scene())[2]
    omega = np.asarray(fr["omega"][param_index, seed_index])
    return dict(time=np.asarray(fr["time"]), pos=pos,
                radius=np.asarray(fr["radius"][param_index, seed_index]),
                vel=np.asarray(fr["vel"][param_index, seed_index]),
                omega=omega if omega.shape[-1] else np.zeros(pos.shape[:1] + (n,)),
                type=np.concatenate([np.full(n, BULK), np.full(nw, BOTTOM), np.full(nw, TOP)]),
                lx=float(params["lx"]), box_z=float(box_z),
                vw=float(result.param_values[param_index]))


def _all_velocities(frames: dict):
    """`[F, N, 2]` velocities and `[F, N]` spins of every particle: the bulk grains'
    own; wall grains (vw, 0) and (-vw, 0) (a frame keeps no wall z velocity), no spin."""
    types = np.asarray(frames["type"])
    F, N = np.asarray(frames["pos"]).shape[:2]
    vel = np.zeros((F, N, 2))
    omega = np.zeros((F, N))
    bulk = types == BULK
    vel[:, bulk] = frames["vel"]
    omega[:, bulk] = frames["omega"]
    vw = float(frames.get("vw", 0.0))
    vel[:, types == BOTTOM, 0] = vw
    vel[:, types == TOP, 0] = -vw
    return vel, omega


def write_dump(path, frames: dict, dt: float | None = None):
    """Frames (`frames_of`) as a LAMMPS text dump (OVITO reads it).

    Per frame: ITEM: TIME, TIMESTEP (time / dt, or the frame's index without dt), the box
    (x periodic, y bounded: jshear's z) and the columns id type x y z radius vx vy vz
    omegaz, in full precision (`read_dump` gives the same doubles back).
    """
    pos, radius = np.asarray(frames["pos"]), np.asarray(frames["radius"])
    vel, omega = _all_velocities(frames)
    types = np.asarray(frames["type"])
    times = np.asarray(frames["time"], float)
    F, N = pos.shape[:2]
    with open(path, "w") as f:
        for k in range(F):
            step = k if dt is None else int(round(times[k] / dt))
            f.write(f"ITEM: TIME\n{float_text(times[k])}\nITEM: TIMESTEP\n{step}\n"
                    f"ITEM: NUMBER OF ATOMS\n{N}\nITEM: BOX BOUNDS pp ff pp\n"
                    f"0.0 {float_text(frames['lx'])}\n0.0 {float_text(frames['box_z'])}\n"
                    "-0.5 0.5\nITEM: ATOMS id type x y z radius vx vy vz omegaz\n")
            for i in range(N):
                f.write(f"{i + 1} {types[i]} {pos[k, i, 0]:.17g} {pos[k, i, 1]:.17g} 0 "
                        f"{radius[k, i]:.17g} {vel[k, i, 0]:.17g} {vel[k, i, 1]:.17g} 0 "
                        f"{omega[k, i]:.17g}\n")


def write_xyz(path, frames: dict):
    """Frames (`frames_of`) as extended XYZ (OVITO, ASE).

    Per frame: the particle count, a comment line with Lattice (lx, box_z, 1),
    pbc="T F F", Time and Properties, then one line per particle: species (bulk, bottom,
    top), position (x, y = jshear's z, 0), radius, velocity (3), omega (about z), type.
    """
    pos, radius = np.asarray(frames["pos"]), np.asarray(frames["radius"])
    vel, omega = _all_velocities(frames)
    types = np.asarray(frames["type"])
    species = {BULK: "bulk", BOTTOM: "bottom", TOP: "top"}
    props = "species:S:1:pos:R:3:radius:R:1:velo:R:3:omega:R:1:type:I:1"
    with open(path, "w") as f:
        for k in range(pos.shape[0]):
            f.write(f"{pos.shape[1]}\nLattice=\"{float_text(frames['lx'])} 0.0 0.0 0.0 "
                    f"{float_text(frames['box_z'])} 0.0 0.0 0.0 1.0\" Properties={props} "
                    f"Time={float(frames['time'][k])!r} pbc=\"T F F\"\n")
            for i in range(pos.shape[1]):
                f.write(f"{species[int(types[i])]} {pos[k, i, 0]:.17g} {pos[k, i, 1]:.17g} 0 "
                        f"{radius[k, i]:.17g} {vel[k, i, 0]:.17g} {vel[k, i, 1]:.17g} 0 "
                        f"{omega[k, i]:.17g} {types[i]}\n")


def read_dump(path, dt: float | None = None) -> dict:
    """A LAMMPS text dump (`write_dump`'s, or LAMMPS's own `dump custom` with at least
    id, type, x, y) back into frames, atoms sorted by id.

    Args:
      path: the dump. dt: time step, for the times of a dump without ITEM: TIME.

    Returns:
      dict: "step" `[F]`, "time" `[F]` (ITEM: TIME, else step * dt, else absent), "pos"
      `[F, N, 2]`, "type" `[N]`, and where the dump has them "radius" `[F, N]`, "vel"
      `[F, n, 2]` and "omega" `[F, n]` of the bulk grains (type BULK), "lx", "box_z".

    Raises:
      ValueError: the file is not a LAMMPS text dump, or holds no frames.
    """
    steps, times, frames = [], [], []
    bounds = None
    count = 0
    with open(path) as f:
        lines = f.read().splitlines()
    i = 0
    while i < len(lines):
        item = lines[i].strip()
        if item == "ITEM: TIME":
            times.append(float(lines[i + 1]))
            i += 2
        elif item == "ITEM: TIMESTEP":
            steps.append(int(lines[i + 1]))
            i += 2
        elif item == "ITEM: NUMBER OF ATOMS":
            count = int(lines[i + 1])
            i += 2
        elif item.startswith("ITEM: BOX BOUNDS"):
            bounds = np.array([lines[i + 1 + k].split()[:2] for k in range(3)], float)
            i += 4
        elif item.startswith("ITEM: ATOMS"):
            columns = item.split()[2:]
            table = np.array([lines[i + 1 + k].split() for k in range(count)], float)
            frames.append(dict(zip(columns, table.T)))
            i += 1 + count
        else:
            raise ValueError(f"{os.fspath(path)!r} line {i + 1}: not a LAMMPS text dump "
                             f"item: {lines[i]!r}")
    if not frames:
        raise ValueError(f"{os.fspath(path)!r} holds no frames")
    order = [np.argsort(fr["id"]) for fr in frames]
    col = {name: np.stack([fr[name][o] for fr, o in zip(frames, order)])
           for name in frames[0]}
    types = col["type"][0].astype(int)
    bulk = types == BULK
    out = dict(step=np.array(steps), pos=np.stack([col["x"], col["y"]], axis=-1),
               type=types)
    if len(times) == len(steps):
        out["time"] = np.array(times)
    elif dt is not None:
        out["time"] = np.array(steps) * dt
    if "radius" in col:
        out["radius"] = col["radius"]
    elif "diameter" in col:
        out["radius"] = 0.5 * col["diameter"]
    if "vx" in col:
        out["vel"] = np.stack([col["vx"], col["vy"]], axis=-1)[:, bulk]
    if "omegaz" in col:
        out["omega"] = col["omegaz"][:, bulk]
    if bounds is not None:
        out["lx"], out["box_z"] = float(bounds[0, 1] - bounds[0, 0]), float(bounds[1, 1])
    return out
