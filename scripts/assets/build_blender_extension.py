"""Build the Blender extension: one zip per platform holding the add-on and the wheels it imports.

    python scripts/assets/build_blender_extension.py --out dist/blender [--platforms linux-x64 windows-x64 ...]
    python scripts/assets/build_blender_extension.py --download-only --wheels .blender-wheels

The extension is a folder with ``blender_manifest.toml`` (Blender 4.2+'s extension manifest) and an
``__init__.py`` that hands ``register`` / ``unregister`` over to :mod:`deftransfer.blender`. The
manifest's ``wheels`` are what Blender installs into the extension's site-packages when the extension
is installed:

- deftransfer itself, as a pure-Python wheel built here from ``src/`` (the zip format of PEP 427;
  no build back end or network is needed);
- what the add-on imports of its core dependencies — scipy, libigl, cholespy, PyYAML, threadpoolctl
  — for each platform, downloaded from the package registry by ``pip download`` (binary wheels for
  CPython 3.11, the Python of Blender 4.2 to 5.0). numpy is Blender's own and is not bundled. scipy
  is pinned to a release whose wheels work with the numpy 1.x that Blender ships.

The zips are built and validated by ``blender_ext.py``, the extension tool that the ``bpy`` wheel
ships (it runs with plain Python); ``--split-platforms`` gives one zip per platform holding only that
platform's wheels. Which wheels are needed is checked by tests/test_blender_package.py, which installs
the zip into a Blender session and compares what the add-on imports with what the zip holds.
"""

from __future__ import annotations

import argparse
import base64
import csv
import hashlib
import io
import json
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import tomllib

ROOT = Path(__file__).resolve().parents[2]  # the checkout
SRC = ROOT / "src" / "deftransfer"

#: The core dependencies the add-on imports, pinned (scipy for Blender's numpy 1.x).
BUNDLED = ["scipy==1.13.1", "libigl==2.6.3", "cholespy==2.2.0", "PyYAML==6.0.5", "threadpoolctl==3.8.0"]
#: Blender's platforms → the wheel platform tags pip may take for it (CPython 3.11).
PLATFORMS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": ["macosx_14_0_arm64", "macosx_12_0_arm64", "macosx_11_0_arm64"],
    "macos-x64": ["macosx_10_15_x86_64", "macosx_10_14_x86_64", "macosx_10_9_x86_64"],
}
#: (sys.platform, machine) → this machine's Blender platform.
HOSTS = {
    ("linux", "x86_64"): "linux-x64",
    ("win32", "AMD64"): "windows-x64",
    ("darwin", "arm64"): "macos-arm64",
    ("darwin", "x86_64"): "macos-x64",
}
EXTENSION_INIT = '''"""Deformation transfer (Sumner & Popovic 2004) in Blender: see deftransfer.blender."""

from deftransfer.blender import register, unregister

__all__ = ["register", "unregister"]
'''


def host_platform() -> str | None:
    """This machine's Blender platform, or None where the extension has no wheels for it."""
    import platform

    return HOSTS.get((sys.platform, platform.machine()))


def version() -> str:
    text = (SRC / "__init__.py").read_text()
    for line in text.splitlines():
        if line.startswith("__version__"):
            return line.split("=", 1)[1].strip().strip("\"'")
    raise SystemExit("no __version__ in src/deftransfer/__init__.py")


def _record_line(name: str, data: bytes) -> list[str]:
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    return [name, f"sha256={digest}", str(len(data))]


def build_own_wheel(out: Path) -> Path:
    """deftransfer as a pure-Python wheel (``py3-none-any``) from ``src/``: its modules, ``py.typed``
    and ``_native.c``, with the dist-info's METADATA, WHEEL and RECORD."""
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    ver = version()
    files = sorted(
        p
        for p in SRC.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and p.suffix in (".py", ".c", ".typed")
    )
    info = f"deftransfer-{ver}.dist-info"
    metadata = "\n".join(
        ["Metadata-Version: 2.1", "Name: deftransfer", f"Version: {ver}", f"Summary: {meta['description']}"]
        + [f"Requires-Python: {meta['requires-python']}"]
        + [f"Requires-Dist: {d}" for d in meta["dependencies"]]
    )
    wheel = "Wheel-Version: 1.0\nGenerator: deftransfer build_blender_extension\nRoot-Is-Purelib: true\nTag: py3-none-any\n"
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"deftransfer-{ver}-py3-none-any.whl"
    rows = []
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        entries = [(f"deftransfer/{p.relative_to(SRC).as_posix()}", p.read_bytes()) for p in files]
        entries += [(f"{info}/METADATA", (metadata + "\n").encode()), (f"{info}/WHEEL", wheel.encode())]
        for name, data in entries:
            z.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), data)
            rows.append(_record_line(name, data))
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows([*rows, [f"{info}/RECORD", "", ""]])
        z.writestr(zipfile.ZipInfo(f"{info}/RECORD", date_time=(1980, 1, 1, 0, 0, 0)), buf.getvalue())
    return path


def download(wheels: Path, platform: str) -> list[Path]:
    """The pinned wheels of :data:`BUNDLED` for one Blender platform, fetched by ``pip download``
    into ``wheels/platform`` (kept there: a second call finds them)."""
    dest = wheels / platform
    dest.mkdir(parents=True, exist_ok=True)
    tags = [a for t in PLATFORMS[platform] for a in ("--platform", t)]
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--only-binary=:all:"]
    cmd += [*tags, "--python-version", "3.11", "--implementation", "cp", "-d", str(dest), *BUNDLED]
    subprocess.run(cmd, check=True)
    return sorted(dest.glob("*.whl"))


def wheels_for(wheels: Path, platform: str) -> list[Path]:
    """The wheels of one platform found in ``wheels/platform``, one per pinned requirement."""
    found = sorted((wheels / platform).glob("*.whl"))
    names = {w.name.split("-")[0].lower() for w in found}
    missing = [r for r in BUNDLED if r.split("==")[0].lower().replace("-", "_") not in names]
    if missing:
        raise SystemExit(
            f"{wheels / platform}: no wheel for {', '.join(missing)}; run with --download-only first"
        )
    return found


def manifest(wheel_names: list[str], platforms: list[str]) -> str:
    """The ``blender_manifest.toml`` of the extension."""
    lines = [
        'schema_version = "1.0.0"',
        'id = "deftransfer"',
        f'version = "{version()}"',
        'name = "Deformation Transfer"',
        'tagline = "Retarget shape keys and animation between different meshes"',
        'maintainer = "deftransfer developers"',
        'type = "add-on"',
        'tags = ["Animation", "Mesh"]',
        'blender_version_min = "4.2.0"',
        'blender_version_max = "5.1.0"',
        'license = ["SPDX:MIT"]',
        f"platforms = {json.dumps(platforms)}",
        "wheels = [" + ", ".join(json.dumps(f"./wheels/{w}") for w in wheel_names) + "]",
        "",
        "[permissions]",
        'files = "Read marker files, write correspondence files and point caches"',
        "",
    ]
    return "\n".join(lines)


def blender_ext() -> Path:
    """``blender_ext.py`` of the installed ``bpy`` wheel."""
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("bpy is not installed: pip install -e '.[blender]' (its wheel ships blender_ext.py)")
    found = sorted(
        Path(next(iter(spec.submodule_search_locations))).glob(
            "*/scripts/addons_core/bl_pkg/cli/blender_ext.py"
        )
    )
    if not found:
        raise SystemExit("the installed bpy has no blender_ext.py")
    return found[-1]


def run_blender_ext(*args: str) -> str:
    res = subprocess.run([sys.executable, str(blender_ext()), *args], capture_output=True, text=True)
    if res.returncode:
        raise SystemExit(f"blender_ext.py {args[0]} failed:\n{res.stdout}{res.stderr}")
    return res.stdout


def build(out: Path, wheels: Path, platforms: list[str]) -> list[Path]:
    """Stage the extension and build one validated zip per platform into ``out``."""
    with tempfile.TemporaryDirectory() as tmp:
        stage = Path(tmp) / "deftransfer"
        (stage / "wheels").mkdir(parents=True)
        (stage / "__init__.py").write_text(EXTENSION_INIT)
        names = [build_own_wheel(stage / "wheels").name]
        for platform in platforms:
            for w in wheels_for(wheels, platform):
                shutil.copy2(w, stage / "wheels" / w.name)
                names.append(w.name)
        names = sorted(set(names))
        (stage / "blender_manifest.toml").write_text(manifest(names, platforms))
        out.mkdir(parents=True, exist_ok=True)
        before = set(out.glob("*.zip"))
        run_blender_ext("build", "--source-dir", str(stage), "--output-dir", str(out), "--split-platforms")
    zips = sorted(set(out.glob("*.zip")) - before) or sorted(out.glob(f"deftransfer-{version()}-*.zip"))
    for z in zips:
        run_blender_ext("validate", str(z))
    return zips


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "dist" / "blender", help="folder for the zips")
    ap.add_argument(
        "--wheels", type=Path, default=ROOT / ".blender-wheels", help="the downloaded wheels' folder"
    )
    ap.add_argument("--platforms", nargs="+", choices=sorted(PLATFORMS), default=sorted(PLATFORMS))
    ap.add_argument("--host", action="store_true", help="only this machine's platform")
    ap.add_argument("--download-only", action="store_true", help="fetch the wheels, build nothing")
    ap.add_argument("--offline", action="store_true", help="use the wheels already downloaded")
    args = ap.parse_args(argv)
    if args.host:
        if host_platform() is None:
            raise SystemExit(f"the extension has no wheels for this machine ({sys.platform})")
        args.platforms = [host_platform()]
    if not args.offline:
        for platform in args.platforms:
            download(args.wheels, platform)
    if args.download_only:
        return
    for z in build(args.out, args.wheels, args.platforms):
        print(f"{z} ({z.stat().st_size / 2**20:.1f} MiB)")


if __name__ == "__main__":
    main()
