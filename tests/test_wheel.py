"""The wheel as a user gets it: built from the sources by the build backend, installed into a fresh
environment whose PATH has no compiler (and compilers that would say if they were called), with an
empty home and cache: it loads its own compiled kernels, compiles nothing, writes nothing outside
its outputs, and transfers the bundled horse onto the camel as the paper did; a truncated library in
the installed package is refused with one warning line, and the numpy kernels then give the paper's
result too.

The wheel is built once (``pip wheel --no-build-isolation``: the build dependencies of the running
environment, nothing fetched); the fresh environment gets the running environment's packages through
a ``.pth`` file, and its own deftransfer from the wheel.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import numpy as np
import pytest

import deftransfer._native as nat
from deftransfer import datasets
from deftransfer import geometry as geo
from deftransfer.transfer import DeformationTransfer

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
COMPILERS = ("cc", "gcc", "clang", "c99", "c89", "x86_64-linux-gnu-gcc", "ld", "as")


def _setuptools_ok() -> bool:
    try:
        import setuptools

        return int(setuptools.__version__.split(".")[0]) >= 77
    except ImportError:
        return False


needs_build_tools = pytest.mark.skipif(
    not _setuptools_ok() or sys.platform == "win32",
    reason="building the wheel needs setuptools>=77 where the tests run (make test installs it)",
)


def _dependency_paths() -> list[str]:
    """The folders of this environment's packages: its site-packages and the folders their ``.pth``
    files name, without any that holds a deftransfer (the source tree of an editable install)."""
    import site

    found = []
    for d in [*site.getsitepackages(), site.getusersitepackages()]:
        found.append(Path(d))
        for pth in sorted(Path(d).glob("*.pth")):
            lines = pth.read_text(errors="replace").splitlines()
            found += [
                Path(d, ln.strip()) for ln in lines if ln.strip() and not ln.startswith(("#", "import"))
            ]
    out = []
    for path in found:
        path = path.resolve()
        if path.is_dir() and not (path / "deftransfer").exists() and str(path) not in out:
            out.append(str(path))
    return out


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """``(python, env, site, wheel, called)``: a fresh environment with the wheel built from a copy of
    the sources installed, its environment variables (PATH: the environment's scripts and the
    compiler traps only), its site-packages, the wheel, and the file a compiler trap would write."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src-copy"
    ignore = shutil.ignore_patterns("__pycache__", "*.so", "*.dylib", nat._RECORD, "*.egg-info")
    shutil.copytree(ROOT / "src", src / "src", ignore=ignore)
    for name in ("pyproject.toml", "setup.py", "README.md", "MANIFEST.in"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "assets", src / "assets")
    dist = tmp / "dist"
    quiet = {**os.environ, "PIP_NO_INDEX": "1", "PIP_DISABLE_PIP_VERSION_CHECK": "1"}
    build = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-cache-dir"]
    ran = subprocess.run([*build, "-w", str(dist), str(src)], capture_output=True, text=True, env=quiet)
    assert ran.returncode == 0, ran.stdout[-2000:] + ran.stderr[-2000:]
    (wheel,) = dist.glob("deftransfer-*.whl")
    env_dir = tmp / "venv"
    venv.create(env_dir, with_pip=False)
    python = env_dir / "bin" / "python"
    install = [sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--no-cache-dir"]
    ran = subprocess.run([*install, str(wheel)], capture_output=True, text=True, env=quiet)
    assert ran.returncode == 0, ran.stdout[-2000:] + ran.stderr[-2000:]
    site = Path(
        subprocess.run(
            [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    )
    (site / "zz_test_dependencies.pth").write_text("".join(f"{p}\n" for p in _dependency_paths()))
    traps = tmp / "traps"
    traps.mkdir()
    called = tmp / "compiler-called"
    for name in COMPILERS:
        trap = traps / name
        trap.write_text(f'#!/bin/sh\necho "{name} $*" >> "{called}"\nexit 1\n')
        trap.chmod(0o755)
    home = tmp / "home"
    for d in ("home", "home/cache", "tmp"):
        (tmp / d).mkdir()
    keep = {k: v for k, v in os.environ.items() if k in ("LANG", "LC_ALL", "OMP_NUM_THREADS")}
    env = {
        **keep,
        "PATH": f"{env_dir / 'bin'}:{traps}",
        "HOME": str(home),
        "XDG_CACHE_HOME": str(home / "cache"),
        "TMPDIR": str(tmp / "tmp"),
        "MPLBACKEND": "Agg",
    }
    return python, env, site, wheel, called


_TRANSFER = """
import json, sys, time
import numpy as np
import deftransfer as dt
from deftransfer import _native, datasets, geometry
horse, camel = datasets.load_horse(), datasets.load_camel()
t = time.perf_counter()
solver = dt.DeformationTransfer(horse.V, horse.F, camel.V, camel.F, datasets.triangle_pairs_horse_camel())
setup_s = time.perf_counter() - t
out = solver.transfer(horse.poses)
np.save(sys.argv[1], out)
print(json.dumps({"module": dt.__file__, "native": _native.__file__, "level": _native.level,
                  "error": _native.load_error, "kernels": solver.report.kernels, "setup_s": setup_s,
                  "assets": str(datasets.assets_dir())}))
"""


@needs_build_tools
def test_the_wheel_runs_its_compiled_kernels_without_a_compiler(installed, tmp_path):
    """The wheel holds one library per level with the build's record and no C source; installed, it
    is the package imported, loads the level this process loads (the best the CPU runs), calls no
    compiler and writes no file in the home, cache or temporary folders; its horse → camel transfer
    equals this process's to round-off and the paper's camel within the bound of test_paper."""
    python, env, _, wheel, called = installed
    assert nat.load()  # the level this process runs, for comparison
    names = zipfile.ZipFile(wheel).namelist()
    record = json.loads(zipfile.ZipFile(wheel).read(f"deftransfer/{nat._RECORD}"))
    assert {f"deftransfer/{e['file']}" for e in record["libraries"]} <= set(names)
    assert "deftransfer/_native.c" not in names and wheel.name.endswith(".whl") and "-py3-none-" in wheel.name
    before = sorted(p for d in ("home", "tmp") for p in (wheel.parents[1] / d).rglob("*"))
    ran = subprocess.run(
        [str(python), "-c", _TRANSFER, str(tmp_path / "out.npy")],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert ran.returncode == 0, ran.stderr[-3000:]
    info = json.loads(ran.stdout.strip().splitlines()[-1])
    assert Path(info["module"]).is_relative_to(python.parents[1]) and info["native"].startswith(
        str(python.parents[1])
    )
    assert Path(info["assets"]).is_relative_to(python.parents[1])  # the wheel's own bundled data
    forced = os.environ.get(nat.LEVEL_ENV)
    assert info["kernels"] == "native" and info["error"] is None and (forced or info["level"] == nat.level)
    assert not called.exists(), called.read_text()
    after = sorted(p for d in ("home", "tmp") for p in (wheel.parents[1] / d).rglob("*"))
    assert after == before, [str(p) for p in after if p not in before]
    assert "warning" not in ran.stderr
    horse, camel = datasets.load_horse(), datasets.load_camel()
    ours = DeformationTransfer(horse.V, horse.F, camel.V, camel.F, datasets.triangle_pairs_horse_camel())
    got = np.load(tmp_path / "out.npy")
    diag = geo.bounding_box_diagonal(camel.V)
    assert np.abs(got - ours.transfer(horse.poses)).max() <= 1e-10 * diag
    rms, _ = geo.pose_errors(got, camel.poses)
    assert rms.mean() <= 0.022  # test_paper's bound for these triangle pairs (measured 0.0175)


@needs_build_tools
def test_a_truncated_installed_library_is_refused_with_one_warning(installed, tmp_path):
    """Every installed library truncated (as an interrupted copy leaves it): the command line's demo
    runs to the end, exit 0, with one ``warning:`` line naming the numpy kernels and their cost,
    reports the numpy kernels, and reproduces the paper's camel within the demo's bounds; no
    compiler is called."""
    python, env, site, _, called = installed
    record = nat.read_record(site / "deftransfer")
    saved = {}
    try:
        for e in record["libraries"]:
            lib = site / "deftransfer" / e["file"]
            saved[lib] = lib.read_bytes()
            lib.unlink()
            lib.write_bytes(saved[lib][: e["size"] // 3])
        ran = subprocess.run(
            [str(python), "-m", "deftransfer", "demo", "-q", "-o", str(tmp_path / "demo")],
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
    finally:
        for lib, data in saved.items():
            lib.unlink()
            lib.write_bytes(data)
    assert ran.returncode == 0, ran.stderr[-3000:]
    lines = ran.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("warning: the compiled kernels are not used"), lines
    assert re.search(r"has \d+ bytes, not the \d+ built \(truncated\?\)", lines[0]) and re.search(
        r"numpy kernels run, [0-9][-0-9]*x slower per pose$", lines[0]
    )
    summary = json.loads((tmp_path / "demo" / "summary.json").read_text())
    assert summary["kernels"] == "numpy"
    assert summary["mean_rms"] <= 0.010 and summary["mean_max"] <= 0.030  # as test_cli's demo
    assert not called.exists(), called.read_text()
