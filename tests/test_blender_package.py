"""The Blender extension: its zip builds and validates (``blender_ext.py`` of the bpy wheel), installs
into a Blender session that sees only the standard library and Blender's own modules, and runs; it
bundles exactly what the add-on imports — every module the add-on loads outside Blender and the
standard library comes from a bundled wheel, and every bundled wheel is loaded.

The wheels come from the set-up (``make test`` downloads them into .blender-wheels); the test never
reaches the network.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
import tomllib

bpy = pytest.importorskip(
    "bpy",
    reason="Blender as a Python module (bpy) is not installed: pip install -e '.[blender]' (Python 3.11)",
)

ROOT = Path(__file__).resolve().parents[1]
WHEELS = ROOT / ".blender-wheels"
SCRIPT = ROOT / "scripts" / "assets" / "build_blender_extension.py"
#: What Blender provides to add-ons besides the standard library: bpy and numpy, and what bpy's wheel
#: brings for its own use.
PROVIDED = [
    "bpy",
    "numpy",
    "numpy.libs",
    "requests",
    "certifi",
    "urllib3",
    "idna",
    "charset_normalizer",
    "zstandard",
]

pytestmark = pytest.mark.slow


def _top_levels(wheel: zipfile.ZipFile) -> set[str]:
    names = {n.split("/")[0] for n in wheel.namelist()}
    return {n.removesuffix(".py") for n in names if not n.endswith((".dist-info", ".data", ".libs"))}


def _host() -> str | None:
    spec = importlib.util.spec_from_file_location("build_blender_extension", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.host_platform()


@pytest.fixture(scope="module")
def extension(tmp_path_factory):
    host = _host()
    if host is None:
        pytest.skip(f"the extension bundles no wheels for this machine ({sys.platform})")
    if not (WHEELS / host).is_dir():
        pytest.skip(
            "the extension's wheels are not downloaded: make .blender-wheels/.done (or make test) first"
        )
    out = tmp_path_factory.mktemp("ext")
    cmd = [sys.executable, str(SCRIPT), "--offline", "--host", "--wheels", str(WHEELS), "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    (zip_path,) = out.glob("*.zip")
    return zip_path


def test_the_zip_holds_the_manifest_the_add_on_and_its_wheels(extension):
    with zipfile.ZipFile(extension) as z:
        names = z.namelist()
        manifest = tomllib.loads(z.read("blender_manifest.toml").decode())
    assert manifest["id"] == "deftransfer" and manifest["blender_version_min"] == "4.2.0"
    assert manifest["platforms"] == [_host()]
    wheels = sorted(n for n in names if n.startswith("wheels/"))
    assert sorted(w.removeprefix("./") for w in manifest["wheels"]) == wheels
    assert not any("numpy" in w for w in wheels)  # Blender's own
    assert "__init__.py" in names


def test_installed_extension_runs_and_bundles_what_it_imports(extension, tmp_path):
    site = Path(sysconfig.get_paths()["purelib"])  # where pip put bpy and numpy
    provided = tmp_path / "provided"
    provided.mkdir()
    for name in PROVIDED:
        if (site / name).exists():
            (provided / name).symlink_to(site / name)
    out = tmp_path / "run.json"
    cmd = [
        sys.executable,
        "-I",
        "-S",
        str(ROOT / "tests" / "_blender_install.py"),
        str(extension),
        str(provided),
    ]
    res = subprocess.run(
        [*cmd, str(tmp_path / "user"), str(out)], capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    run = json.loads(out.read_text())
    assert run["install"] == ["FINISHED"] and run["ops"] == [["FINISHED"], ["FINISHED"]]
    assert run["keys"] == ["Basis", "stretch"]
    (ext_site,) = run["site"]
    assert run["deftransfer"].startswith(ext_site)  # the add-on ran from the extension, not from src/
    blender_files = [str((provided / n).resolve()) for n in PROVIDED if (provided / n).exists()]
    used, elsewhere = set(), []
    for name, where in run["imported"].items():
        if where == "bundled":
            continue
        if where == "python" or any(where.startswith(b) for b in blender_files) or name.startswith("bl_ext."):
            continue
        elsewhere.append((name, where))
    assert not elsewhere, elsewhere  # nothing the add-on imports is missing from the zip
    with zipfile.ZipFile(extension) as z:
        bundled = {}
        for w in (n for n in z.namelist() if n.endswith(".whl")):
            with zipfile.ZipFile(z.open(w)) as wz:
                bundled[w] = _top_levels(wz)
    imported_from_zip = {name.split(".")[0] for name, where in run["imported"].items() if where == "bundled"}
    for w, tops in bundled.items():
        if tops & imported_from_zip:
            used.add(w)
    assert used == set(bundled), f"bundled but never imported: {sorted(set(bundled) - used)}"
