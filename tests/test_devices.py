"""A sweep's members spread over the devices of one process (jshear.run.devices): with two
CPU devices the file is the one-device file bit for bit, resumed on either count, from
the library (JSHEAR_CPU_DEVICES) and from the command line (--devices); bad counts are
refused with the parameter named."""

import json
import os
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest
from conftest import DEM_SMALL

import jshear
from jshear.run import devices as jdevices

PREP3 = dict(DEM_SMALL, vw=[1.0], seeds=3, duration=0.6, n_blocks=2)
MESO3 = dict(delta=[0.05, 0.4, 1.0], seeds=1, L=16, steps=400, burn_in=40, n_blocks=4,
             progress=False)  # 3 members: the second device's shard is padded


def _datasets(path) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()])
                     if isinstance(obj, h5py.Dataset) else None)
    return out


def _assert_same_file(a, b, skip=()):
    da, db = _datasets(a), _datasets(b)
    assert sorted(da) == sorted(db)
    for name in da:
        if name.startswith(skip) or da[name].dtype.kind == "O":
            continue
        np.testing.assert_array_equal(da[name], db[name], err_msg=name)


def _python(code: str, env_devices: str | None, cwd):
    env = dict(os.environ)
    env.pop(jdevices.ENV, None)
    if env_devices is not None:
        env[jdevices.ENV] = env_devices
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.mark.heavy
def test_two_cpu_devices_give_the_one_device_files(tmp_path, dem_small_file):
    dem = dict(DEM_SMALL, vw=[0.3, 1.0, 3.0], seeds=1, packings=str(dem_small_file),
               frames=True, duration=2.0, n_blocks=4)
    code = f"""
        import json, jax, jshear
        meso, dem, prep = {MESO3!r}, {dem!r}, {PREP3!r}
        jshear.sweep("meso", out="meso2.h5", **meso)
        jshear.sweep("meso", out="meso1.h5", devices=1, **meso)
        jshear.sweep("dem", out="dem2.h5", **dem)
        jshear.sweep("dem", out="prep2.h5", **prep)  # 3 seeds prepared on 2 devices
        # Interrupted on two devices, resumed on one.
        jshear.sweep("dem", out="dem21.h5", max_chunks=2, **dem)
        r = jshear.sweep("dem", out="dem21.h5", devices=1, **dem)
        print(json.dumps(dict(devices=len(jax.devices()), complete=r.complete)))
        """
    report = json.loads(_python(code, "2", tmp_path).strip().splitlines()[-1])
    assert report == dict(devices=2, complete=True)
    _assert_same_file(tmp_path / "meso1.h5", tmp_path / "meso2.h5")
    one = tmp_path / "dem1.h5"
    jshear.sweep("dem", out=one, **dem)  # this process: one device
    _assert_same_file(one, tmp_path / "dem2.h5")
    jshear.sweep("dem", out=tmp_path / "prep1.h5", **PREP3)
    _assert_same_file(tmp_path / "prep1.h5", tmp_path / "prep2.h5")
    # The resume attached a fresh neighbour list: its pair order (and so the order of the
    # history) may differ, not the records.
    _assert_same_file(one, tmp_path / "dem21.h5", skip=("checkpoint/partner", "checkpoint/xi"))


@pytest.mark.heavy
def test_command_line_devices(tmp_path):
    code = """
        import sys
        from jshear import cli
        sys.exit(cli.main(["sweep", "meso", "--out", "cli.h5", "--no-progress", "--devices", "2",
                           "--delta", "0.05", "0.4", "1.0", "--seeds", "1", "--L", "16",
                           "--steps", "400", "--burn-in", "40", "--n-blocks", "4"]))
        """
    _python(code, None, tmp_path)
    jshear.sweep("meso", out=tmp_path / "lib.h5", **MESO3)
    _assert_same_file(tmp_path / "lib.h5", tmp_path / "cli.h5")


@pytest.mark.parametrize("devices,match", [
    (0, r"devices must be 'auto', an int >= 1 or a list of jax devices|devices must be "
        r"'auto' or an int >= 1, got 0"),
    ("many", r"devices must be 'auto' or an int >= 1, got 'many'"),
    (99, r"devices=99, but this process has \d+ cpu device\(s\) \(on a CPU: "
         r"jshear.use_cpu_devices\(99\)"),
    ([], r"devices must be 'auto', an int >= 1 or a list of jax devices"),
])
def test_bad_devices(devices, match):
    with pytest.raises(ValueError, match=match):
        jshear.sweep("meso", devices=devices, **MESO3)


def test_devices_with_workers_and_too_late():
    with pytest.raises(ValueError, match="devices applies to one process"):
        jshear.sweep("meso", devices=1, workers=2, **MESO3)
    jshear.sweep("meso", devices=1, **dict(MESO3, steps=50, burn_in=0))  # jax has started
    with pytest.raises(RuntimeError, match=r"jax already started with 1 CPU device\(s\); "
                                           r"use_cpu_devices\(3\) must be called before"):
        jshear.use_cpu_devices(3)
    assert jshear.use_cpu_devices(1) == 1  # what it has: fine
    with pytest.raises(ValueError, match=r"n must be 'auto' or an int >= 1, got -1"):
        jshear.use_cpu_devices(-1)


def test_bad_device_counts_from_the_command_line_and_the_environment(capsys, monkeypatch):
    from jshear import cli
    assert cli.main(["sweep", "meso", "--out", "x.h5", "--devices", "0"]) == 2
    assert "--devices must be 'auto' or an int >= 1, got 0" in capsys.readouterr().err
    monkeypatch.setenv(jdevices.ENV, "many")
    with pytest.warns(UserWarning, match=r"JSHEAR_CPU_DEVICES='many' ignored: "
                                         r"JSHEAR_CPU_DEVICES must be 'auto' or an int >= 1"):
        jdevices.from_env()
