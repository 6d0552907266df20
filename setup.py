"""The build of the compiled kernels (src/deftransfer/_native.c); everything else is in pyproject.toml.

The kernels are a plain shared library that ``deftransfer._native`` loads with ctypes (they use no
Python API, so the wheel is ``py3-none-<platform>``). A wheel runs on CPUs it was not built on, so
on x86-64 the one source is compiled once per instruction-set level of the x86-64 psABI that the
kernels gain from (the library for each level is ``_native_<level>.so``); at run time the loader
asks the baseline library which levels the CPU and the operating system support and loads the best.
Elsewhere one generic library is built. Each build is optional: where none compiles (no compiler)
the package installs without it and runs its numpy kernels, and says so.

The build writes ``_native_build.json`` beside the libraries: for each its level, file name, size and
SHA-256, and the SHA-256 of the source, which the loader checks before it loads a library
(a truncated, foreign or stale library is refused, never loaded).
"""

from __future__ import annotations

import hashlib
import json
import os
import sysconfig

from setuptools import Extension, setup
from setuptools.command.bdist_wheel import bdist_wheel
from setuptools.command.build_ext import build_ext
from setuptools.command.build_py import build_py

SOURCE = "src/deftransfer/_native.c"
MANIFEST = "_native_build.json"

# Kept off: fused multiply-adds the source does not write out (bit-identity with numpy), errno from
# libm, and CPython's -fwrapv (defined signed overflow blocks the loops' index widening).
_COMMON = ["-O3", "-std=c99", "-ffp-contract=off", "-fno-math-errno", "-fno-wrapv", "-g0"]

# The x86-64 psABI levels built: the baseline and x86-64-v3 (AVX2, FMA, ...), as feature flags (older
# compilers lack -march=x86-64-v3); a CPU of level 2 runs the baseline. Measured on the gallop
# (scripts/benchmarks/bench_levels.py, docs/performance.md): x86-64-v2's library (SSE4.2, POPCNT) runs as fast as
# the baseline's, not worth a library; x86-64-v4 (AVX-512) is not built: the kernels are bound by
# memory bandwidth, and it could not be tested on the machines this project is developed on.
_V2 = ["-mcx16", "-msahf", "-mpopcnt", "-msse3", "-mssse3", "-msse4.1", "-msse4.2"]
_V3 = [*_V2, "-mavx", "-mavx2", "-mbmi", "-mbmi2", "-mf16c", "-mfma", "-mlzcnt", "-mmovbe", "-mxsave"]
X86_64_LEVELS = {"x86_64": (1, []), "x86_64_v3": (3, _V3)}


def _extensions() -> list[Extension]:
    """One optional extension per level (x86-64), or one generic one; none on Windows, where the
    kernels' exports and MSVC's flags are not written yet (the numpy kernels run there)."""
    if os.name == "nt":
        return []
    x86 = sysconfig.get_platform().endswith(("x86_64", "amd64"))
    out = []
    for name, (rank, flags) in (X86_64_LEVELS if x86 else {"generic": (0, [])}).items():
        ext = Extension(
            f"deftransfer._native_{name}",
            [SOURCE],
            extra_compile_args=[*_COMMON, *flags, f"-DDT_BUILD_LEVEL={rank}"],
            libraries=["m"],
            optional=True,
        )
        ext.level, ext.rank = name.replace("_", "-"), rank
        out.append(ext)
    return out


def _sha256(path: str) -> str:
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


class BuildNative(build_ext):
    """build_ext for the kernels: each level in its own temporary folder (one source, several
    objects), plain ``.so`` names, no Python symbols required, and the manifest written beside the
    libraries (also in place, for an editable install)."""

    def get_ext_filename(self, fullname: str) -> str:
        return os.path.join(*fullname.split(".")) + (sysconfig.get_config_var("SHLIB_SUFFIX") or ".so")

    def get_export_symbols(self, ext: Extension) -> list[str]:
        return ext.export_symbols  # not a Python module: no PyInit_ function

    def build_extension(self, ext: Extension) -> None:
        saved = self.build_temp
        self.build_temp = os.path.join(saved, ext.name)
        try:
            super().build_extension(ext)
        finally:
            self.build_temp = saved

    def _manifest_path(self) -> str:
        return os.path.join(os.path.dirname(self.get_ext_fullpath(self.extensions[0].name)), MANIFEST)

    def run(self) -> None:
        super().run()
        libraries = []
        for ext in self.extensions:
            path = self.get_ext_fullpath(ext.name)
            if not os.path.isfile(path):  # an optional build that failed
                continue
            libraries.append(
                {
                    "level": ext.level,
                    "rank": ext.rank,
                    "file": os.path.basename(path),
                    "size": os.path.getsize(path),
                    "sha256": _sha256(path),
                }
            )
        manifest = {"source_sha256": _sha256(SOURCE), "libraries": libraries}
        out = self._manifest_path()
        os.makedirs(os.path.dirname(out), exist_ok=True)
        tmp = out + ".tmp"
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(manifest, fh, indent=1)
        os.replace(tmp, out)

    def get_outputs(self) -> list[str]:
        return [*super().get_outputs(), self._manifest_path()]


class WheelPy3None(bdist_wheel):
    """The wheel's tag: ``py3-none-<platform>`` (the libraries are not tied to a Python version)."""

    def get_tag(self) -> tuple[str, str, str]:
        _, _, plat = super().get_tag()
        return "py3", "none", plat


class BuildPyWithAssets(build_py):
    """build_py that also puts the repository's ``assets/`` (the bundled horse, camel and marker
    files that the demo and ``deftransfer.datasets`` read) into the built package as
    ``deftransfer/_assets``, so that an installed wheel has them; an editable install reads them from
    the checkout."""

    def run(self) -> None:
        super().run()
        if os.path.isdir("assets"):
            self.copy_tree("assets", os.path.join(self.build_lib, "deftransfer", "_assets"))


setup(
    ext_modules=_extensions(),
    cmdclass={"build_ext": BuildNative, "bdist_wheel": WheelPy3None, "build_py": BuildPyWithAssets},
)
