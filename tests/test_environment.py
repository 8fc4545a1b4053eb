"""jshear in a user's JAX environment: importing it and running sweeps changes none of
jax's settings nor the user's default dtypes; the compilation cache is an opt-in; the
package is installable beside other JAX packages (ranges, not pins) and ships its
licence and type marker."""

import json
import os
import subprocess
import sys
import tomllib
from importlib import resources

import jax
import pytest
from conftest import DEM_SMALL

import jshear
from jshear.run import compilation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Run in a fresh process, as a user's script: jax's config before and after `import
# jshear`, then after a float64 DEM sweep and a float32 meso sweep, with the user's own
# float32 code in between.
USER_SCRIPT = r"""
import json, sys
import jax, jax.numpy as jnp

def config():
    return {k: repr(v) for k, v in sorted(jax.config.values.items())}

before = config()
mine = jnp.linspace(0.0, 1.0, 5)            # the user's float32 array
import jshear
after_import = config()
dem = jshear.sweep("dem", vw=[0.5], seeds=[0], packings=sys.argv[1], **json.loads(sys.argv[2]))
between = (str(jnp.ones(2).dtype), str((mine * 2).dtype))
meso = jshear.sweep("meso", delta=[0.2], seeds=2, L=12, steps=200, burn_in=20, n_blocks=2,
                    progress=False)
after = config()
print(json.dumps(dict(
    import_changed=sorted(k for k in before if before[k] != after_import[k]),
    sweeps_changed=sorted(k for k in before if before[k] != after[k]),
    dem_dtype=str(dem.data["stress"].dtype), meso_dtype=str(meso.data["stress"].dtype),
    dem_params_dtype=dem.params["dtype"], between=between,
    after=(str(jnp.arange(3).dtype), str(jnp.ones(2).dtype), str((mine + 1).dtype)),
    cache_dir=jax.config.jax_compilation_cache_dir)))
"""


def _user_env(tmp_path, **extra) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("JSHEAR_COMPILATION_CACHE", "JSHEAR_CPU_DEVICES", "JAX_ENABLE_X64")}
    env.update(HOME=str(tmp_path / "home"), XDG_CACHE_HOME="", **extra)
    os.makedirs(env["HOME"], exist_ok=True)
    return env


@pytest.mark.heavy
def test_import_and_sweeps_leave_jax_as_the_user_set_it(tmp_path, dem_small_file):
    kw = dict(DEM_SMALL, duration=0.4, n_blocks=2)
    out = subprocess.run([sys.executable, "-c", USER_SCRIPT, str(dem_small_file), json.dumps(kw)],
                         env=_user_env(tmp_path), capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["import_changed"] == [] and got["sweeps_changed"] == [], got
    assert got["dem_params_dtype"] == "float64" and got["dem_dtype"] == "float64"
    assert got["meso_dtype"] == "float32"
    assert got["between"] == ["float32", "float32"]
    assert got["after"] == ["int32", "float32", "float32"]
    assert got["cache_dir"] is None
    assert not os.path.exists(tmp_path / "home" / ".cache"), "wrote into the user's home cache"


@pytest.mark.heavy
def test_the_command_line_turns_the_cache_on_unless_told_off(tmp_path):
    args = [sys.executable, "-m", "jshear", "sweep", "meso", "--delta", "0.2", "--seeds", "2",
            "--L", "12", "--steps", "200", "--burn-in", "20", "--n-blocks", "2",
            "--no-progress"]
    on = subprocess.run(args + ["--out", str(tmp_path / "a.h5")], env=_user_env(tmp_path),
                        capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert on.returncode == 0, on.stderr[-3000:]
    cache = tmp_path / "home" / ".cache" / "jshear" / "jax"
    assert cache.is_dir() and any(cache.iterdir()), "the command line's default cache is empty"
    # Told off: the cache folder is never made. The folder is made where the command line
    # turns the cache on, before the sweep starts, so a sweep refused after that point
    # (max_chunks is checked when the sweep starts) tells as much as a whole run.
    off_home = tmp_path / "off"
    off = subprocess.run(args + ["--out", str(tmp_path / "b.h5"), "--max-chunks", "0"],
                         env=dict(_user_env(off_home), JSHEAR_COMPILATION_CACHE="off"),
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert off.returncode == 2 and "max_chunks" in off.stderr, off.stderr[-3000:]
    assert not os.path.exists(off_home / "home" / ".cache")
    on_again = subprocess.run(args + ["--out", str(tmp_path / "c.h5"), "--max-chunks", "0"],
                              env=_user_env(off_home), capture_output=True, text=True,
                              timeout=600, cwd=tmp_path)
    assert on_again.returncode == 2  # the same refused call, the cache on: the folder made
    assert (off_home / "home" / ".cache" / "jshear" / "jax").is_dir()


@pytest.mark.heavy
def test_enable_compilation_cache_is_the_users_opt_in(tmp_path):
    script = ("import jax, jshear, json; a = jax.config.jax_compilation_cache_dir; "
              "b = jshear.enable_compilation_cache(%r); "
              "print(json.dumps([a, b, jax.config.jax_compilation_cache_dir, "
              "jax.config.jax_persistent_cache_min_compile_time_secs]))")
    folder = str(tmp_path / "cache")
    out = subprocess.run([sys.executable, "-c", script % folder], env=_user_env(tmp_path),
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout) == [None, folder, folder, 0.0]
    # The environment variable is the same opt-in, read at import.
    script = "import jax, jshear; print(jax.config.jax_compilation_cache_dir)"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         env=_user_env(tmp_path, JSHEAR_COMPILATION_CACHE=folder), timeout=300)
    assert out.stdout.strip() == folder, out.stderr[-2000:]


def test_enable_compilation_cache_refuses_a_bad_path(tmp_path):
    script = ("import jshear\n"
              "for bad in (3, %r):\n"
              "    try:\n"
              "        jshear.enable_compilation_cache(bad)\n"
              "    except ValueError as err:\n"
              "        print(err)\n")
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = subprocess.run([sys.executable, "-c", script % str(blocker / "cache")],
                         env=_user_env(tmp_path), capture_output=True, text=True, timeout=300)
    lines = out.stdout.strip().splitlines()
    assert len(lines) == 2, (out.stdout, out.stderr[-2000:])
    assert lines[0].startswith("path must be a folder's path") and "got 3" in lines[0]
    assert lines[1].startswith("path=") and "can't make the cache folder" in lines[1]


def test_the_suite_keeps_out_of_the_users_home_cache():
    home = os.path.realpath(os.path.expanduser("~"))
    folder = jax.config.jax_compilation_cache_dir
    assert folder is None or not os.path.realpath(folder).startswith(
        os.path.join(home, ".cache")), folder
    assert compilation.cache_off("off") and not compilation.cache_off("/tmp/x")


def test_a_scoped_call_leaves_x64_as_it_was():
    before = jax.config.jax_enable_x64
    res = jshear.sweep("meso", delta=[0.2], seeds=2, L=12, steps=200, burn_in=20, n_blocks=2,
                       progress=False, dtype="float64")
    assert res.data["stress"].dtype == "float64"
    assert jax.config.jax_enable_x64 == before


def test_dependencies_are_ranges_and_the_package_ships_licence_and_types():
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        project = tomllib.load(f)
    deps = project["project"]["dependencies"] + project["build-system"]["requires"]
    for dep in deps:
        if dep.split("=")[0].split(">")[0].split("<")[0].strip() in ("jax", "jaxlib", "jax-md"):
            assert "==" not in dep, f"an exact pin clashes with other JAX packages: {dep}"
    assert os.path.isfile(os.path.join(ROOT, "LICENSE"))
    assert resources.files("jshear").joinpath("py.typed").is_file()
    assert "version" in project["project"]["dynamic"]
    assert jshear.__version__ == __import__("importlib.metadata").metadata.version("jshear")


def test_a_bad_dem_parameter_is_named_before_the_engine_is_imported():
    code = ("import sys, jshear\n"
            "try:\n"
            "    jshear.sweep('dem', vw=[1.0], seeds=1, kn=-1)\n"
            "except ValueError as err:\n"
            "    print(err)\n"
            "print('jax_md' in sys.modules, 'jshear.dem.step' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    message, imported = out.stdout.strip().splitlines()
    assert message.startswith("kn must be") and "got -1" in message
    assert imported == "False False"
