"""The DEM engine against LAMMPS gran/hooke/history (optional: needs the lammps extra)."""

import math

import numpy as np
import pytest

from conftest import PATHS
from jshear import dem
from jshear.dem import contact
from reference.lammps_ref import law_commands, open_lammps

pytestmark = pytest.mark.lammps


@pytest.fixture
def lmp():
    lmp = open_lammps()
    if lmp is None:
        pytest.skip("LAMMPS with GRANULAR is not installed (pip install -e '.[lammps]')")
    yield lmp
    lmp.close()


def _lammps_grains(lmp, pos, vel, omega, radius, law, dt, box=20.0):
    """Discs of jshear's mass (rho pi r^2, rho = 1) in LAMMPS's periodic 2D box, with the
    law's pair style and nve/sphere, after LAMMPS's setup (`run 0`)."""
    mass = math.pi * np.asarray(radius) ** 2
    for cmd in ["units lj", "dimension 2", "atom_style sphere", "boundary p p p",
                f"region box block 0 {box!r} 0 {box!r} -0.5 0.5", "create_box 1 box"]:
        lmp.command(cmd)
    for p in pos:
        lmp.command(f"create_atoms 1 single {float(p[0])!r} {float(p[1])!r} 0")
    lmp.command("neighbor 0.3 bin")
    lmp.command("neigh_modify delay 0 every 1 check yes")
    for i in range(len(pos)):
        lmp.command(f"set atom {i + 1} diameter {float(2 * radius[i])!r}")
        lmp.command(f"set atom {i + 1} mass {float(mass[i])!r}")
        lmp.command(f"set atom {i + 1} vx {float(vel[i, 0])!r} vy {float(vel[i, 1])!r}")
        lmp.command(f"set atom {i + 1} omega 0 0 {float(omega[i])!r}")
    for cmd in law_commands(law, dt):
        lmp.command(cmd)
    lmp.command("fix 1 all nve/sphere disc")
    lmp.command("fix 2 all enforce2d")
    lmp.command("run 0")


def _lammps_now(lmp):
    """Positions `[n, 2]`, velocities `[n, 2]`, spins `[n]`, forces `[n, 2]` and torques
    `[n]` of LAMMPS's atoms, in id order."""
    order = np.argsort(lmp.numpy.extract_atom("id"))
    get = lambda name: np.array(lmp.numpy.extract_atom(name))[order]  # noqa: E731
    return (get("x")[:, :2], get("v")[:, :2], get("omega")[:, 2], get("f")[:, :2],
            get("torque")[:, 2])


def _lammps_steps(lmp, steps):
    """`_lammps_now` after each of `steps` steps, stacked `[steps, n, ...]`."""
    out = []
    for _ in range(steps):
        lmp.command("run 1 pre no post no")
        out.append(_lammps_now(lmp))
    return tuple(np.array(a) for a in zip(*out))


def _law_and_dt():
    kn = 1e4
    meff = math.pi / 4 / 2
    gamma_n, t_c = contact.collision(kn, meff, 0.5, limit_damping=True)
    return contact.ContactLaw(kn, 2 / 7 * kn, gamma_n, 0.5 * gamma_n, 0.3, True), t_c / 50


@pytest.mark.heavy
@pytest.mark.parametrize("path", PATHS)
def test_oblique_frictional_collision_matches_lammps(lmp, path):
    law, dt = _law_and_dt()
    radius = np.array([0.5, 0.45])
    pos = np.array([[5.0, 5.0], [5.0 + 0.96, 5.3]])
    vel = np.array([[0.8, 0.1], [-0.6, -0.2]])
    omega = np.array([3.0, -1.0])
    steps = 400  # the contact and well past it

    run, carry = dem.free_grains(pos, vel, radius, omega=omega, law=law, dt=dt,
                                 box=(20.0, 20.0), dtype="float64", contact_kernel=path)
    _, traj = run(carry, steps)
    _lammps_grains(lmp, pos, vel, omega, radius, law, dt)
    ref_pos, ref_vel, ref_omega = _lammps_steps(lmp, steps)[:3]

    got_pos, got_vel = np.asarray(traj["pos"]), np.asarray(traj["vel"])
    got_omega = np.asarray(traj["omega"])
    # The collision happened, with sliding friction: spins and directions changed.
    assert abs(ref_omega[-1, 0] - omega[0]) > 0.1 and ref_vel[-1, 0, 0] < vel[0, 0]
    np.testing.assert_allclose(got_pos, ref_pos, rtol=0, atol=1e-10)
    np.testing.assert_allclose(got_vel, ref_vel, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got_omega, ref_omega, rtol=0, atol=1e-8)


@pytest.mark.heavy
@pytest.mark.parametrize("path", PATHS)
def test_grains_touching_at_the_start_match_lammps(lmp, path):
    """Two grains that overlap at the start and slide past each other: the forces before
    the first step are LAMMPS's setup forces (its pair style does not advance the
    tangential history during setup: no v_t dt increment), and the trajectory follows.
    With the increment (dt instead of 0 in the start's law) the start's tangential force
    is off by kt |v_t| dt, which the bound below shows is far above the tolerances."""
    law, dt = _law_and_dt()
    radius = np.array([0.5, 0.45])
    pos = np.array([[5.0, 5.0], [5.9, 5.02]])  # overlap 0.05
    vel = np.array([[0.3, 0.6], [-0.1, -0.5]])
    omega = np.array([2.0, -1.0])
    steps = 200  # they push apart within ~60 steps

    run, carry = dem.free_grains(pos, vel, radius, omega=omega, law=law, dt=dt,
                                 box=(20.0, 20.0), dtype="float64", contact_kernel=path)
    _, traj = run(carry, steps)
    _lammps_grains(lmp, pos, vel, omega, radius, law, dt)
    ref_pos0, _, _, ref_force0, ref_torque0 = _lammps_now(lmp)
    ref_pos, ref_vel, ref_omega, ref_force, ref_torque = _lammps_steps(lmp, steps)

    # The start is a sliding contact: touching, with a tangential relative velocity
    # whose history increment would change the first force by far more than rounding.
    d = pos[0] - pos[1]
    r = np.hypot(*d)
    assert r < radius.sum() - 0.04
    dv = vel[0] - vel[1]
    v_t = dv - (dv @ d) / r**2 * d + (radius @ omega) / r * np.array([d[1], -d[0]])
    assert law.kt * np.hypot(*v_t) * dt > 1e6 * 1e-9
    np.testing.assert_array_equal(ref_pos0, pos)
    # The setup's forces, then every step after it.
    state = carry.state
    assert np.max(np.abs(ref_force0)) > 100  # a real contact force
    np.testing.assert_allclose(np.asarray(state.force[0]), ref_force0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(state.torque[0]), ref_torque0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(traj["force"]), ref_force, rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(traj["torque"]), ref_torque, rtol=0, atol=1e-8)
    got_pos, got_vel = np.asarray(traj["pos"]), np.asarray(traj["vel"])
    got_omega = np.asarray(traj["omega"])
    assert np.hypot(*(ref_pos[-1, 1] - ref_pos[-1, 0])) > radius.sum()  # they parted
    np.testing.assert_allclose(got_pos, ref_pos, rtol=0, atol=1e-10)
    np.testing.assert_allclose(got_vel, ref_vel, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got_omega, ref_omega, rtol=0, atol=1e-8)
