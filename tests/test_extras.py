"""The core and its extras: the core installs without the optional libraries and corresponds and
transfers without them; a command whose extra is missing ends with one ``error:`` line naming the
``pip install`` that brings it, exit 2, nothing written.

The optional libraries are made unimportable in a subprocess by a finder placed first on
``sys.meta_path`` (they are installed in the test environment), so the checks run the very code a
core-only installation runs.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tomllib

from _meshes import bend, icosphere
from deftransfer.io import load_correspondence, read_mesh, write_mesh
from deftransfer.markers import write_markers

ROOT = Path(__file__).resolve().parents[1]
#: Top-level modules of the optional libraries, by the extra that brings them.
OPTIONAL = {
    "clean": ["pymeshlab"],
    "view": ["polyscope"],
    "usd": ["pxr"],
    "gltf": ["pygltflib"],
    "batch": ["dask", "distributed"],
    "cholmod": ["cvxopt"],
}
BLOCKER = """
import importlib.abc, sys
class _Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {names!r}:
            raise ImportError(f"No module named {{name!r}} (blocked by the test)")
        return None
sys.meta_path.insert(0, _Block())
"""


def test_core_dependencies_hold_no_optional_library():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = {
        d.split(">")[0].split("<")[0].split("=")[0].split("[")[0].strip().lower()
        for d in meta["dependencies"]
    }
    forbidden = {"pymeshlab", "polyscope", "usd-core", "pygltflib", "dask", "distributed", "cvxopt", "bpy"}
    assert core and not core & forbidden, core & forbidden
    extras = meta["optional-dependencies"]
    assert set(OPTIONAL) | {"all", "blender", "test", "figures"} <= set(extras)
    assert extras["all"] == ["deftransfer[" + ",".join(OPTIONAL) + "]"]


def _run(tmp_path: Path, blocked: list[str], *argv) -> subprocess.CompletedProcess:
    (tmp_path / "_blocker.py").write_text(BLOCKER.format(names=set(blocked)))
    code = (
        "import sys; sys.path.insert(0, sys.argv.pop(1)); import _blocker; "
        "from deftransfer.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    return subprocess.run(
        [sys.executable, "-c", code, str(tmp_path), *map(str, argv)],
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.fixture
def small(tmp_path):
    Vs, Fs = icosphere(2, (1.0, 0.8, 0.6))
    Vt, Ft = icosphere(2, (1.1, 0.75, 0.6))
    write_mesh(tmp_path / "src.obj", Vs, Fs)
    write_mesh(tmp_path / "tgt.obj", Vt, Ft)
    write_mesh(tmp_path / "pose.obj", bend(Vs, 0.4), Fs)
    idx = np.arange(0, Vs.shape[0], 17)
    write_markers(tmp_path / "markers.txt", np.c_[idx, idx])
    return tmp_path


ALL_OPTIONAL = [m for mods in OPTIONAL.values() for m in mods]


def test_core_corresponds_and_transfers_without_any_extra(small):
    d = small
    r = _run(
        d,
        ALL_OPTIONAL,
        "correspond",
        d / "src.obj",
        d / "tgt.obj",
        "--markers",
        d / "markers.txt",
        "-o",
        d / "c.npz",
    )
    assert r.returncode == 0, r.stderr
    r = _run(
        d, ALL_OPTIONAL, "transfer", d / "c.npz", d / "pose.obj", "-o", d / "out", "--stats", d / "s.json"
    )
    assert r.returncode == 0, r.stderr
    Y, F = read_mesh(d / "out" / "pose.obj")
    corr = load_correspondence(d / "c.npz")
    assert F.shape == corr.F_tgt.shape and np.all(np.isfinite(Y))
    # Without cvxopt the default backend is still CHOLMOD's supernodal factorization, the copy cholespy links.
    assert json.loads((d / "s.json").read_text())["backend"] == "cholmod"


@pytest.mark.parametrize(
    "extra, argv, written",
    [
        ("clean", ["clean", "{d}/src.obj", "-o", "{d}/clean.obj"], "clean.obj"),
        (
            "clean",
            [
                "correspond",
                "{d}/src.obj",
                "{d}/tgt.obj",
                "--markers",
                "{d}/markers.txt",
                "--clean",
                "-o",
                "{d}/cc.npz",
            ],
            "cc.npz",
        ),
        ("usd", ["transfer", "{d}/c.npz", "{d}/pose.obj", "-o", "{d}/seq.usdc"], "seq.usdc"),
        ("gltf", ["blendshapes", "{d}/c.npz", "{d}/set", "-o", "{d}/set.glb"], "set.glb"),
        ("view", ["view", "matches", "{d}/c.npz", "--screenshot", "{d}/m.png"], "m.png"),
    ],
)
def test_a_missing_extra_is_named_in_one_line(small, extra, argv, written):
    d = small
    r = _run(
        d, [], "correspond", d / "src.obj", d / "tgt.obj", "--markers", d / "markers.txt", "-o", d / "c.npz"
    )
    assert r.returncode == 0, r.stderr
    (d / "set").mkdir()
    Vs, Fs = read_mesh(d / "src.obj")
    write_mesh(d / "set" / "neutral.obj", Vs, Fs)
    write_mesh(d / "set" / "smile.obj", bend(Vs, 0.2), Fs)
    r = _run(d, OPTIONAL[extra], *[a.format(d=d) for a in argv])
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr
    assert lines[-1].startswith("error: ") and f"pip install 'deftransfer[{extra}]'" in lines[-1], r.stderr
    assert "Traceback" not in r.stderr
    assert not (d / written).exists()


def test_batch_without_dask_runs_serially_or_names_the_extra(small):
    """Without dask a batch with workers is refused with the extra's name (serial runs need none)."""
    d = small
    r = _run(
        d, [], "correspond", d / "src.obj", d / "tgt.obj", "--markers", d / "markers.txt", "-o", d / "c.npz"
    )
    assert r.returncode == 0, r.stderr
    (d / "jobs.yaml").write_text(
        f"jobs:\n  - correspondence: {d / 'c.npz'}\n    poses: {d / 'pose.obj'}\n    output: w\n"
    )
    r = _run(d, OPTIONAL["batch"], "batch", d / "jobs.yaml", "-o", d / "b", "--workers", "2")
    assert r.returncode == 2 and "pip install 'deftransfer[batch]'" in r.stderr.strip().splitlines()[-1], (
        r.stderr
    )
    r = _run(d, OPTIONAL["batch"], "batch", d / "jobs.yaml", "-o", d / "b", "--workers", "0")
    assert r.returncode == 0, r.stderr
    assert (d / "b" / "w" / "pose.obj").is_file()
