"""Independent checks of written files: the Khronos glTF validator (node) and USD's own validators."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GLTF_VALIDATOR = ROOT / ".node" / "node_modules" / "gltf-validator"
GLTF_SCRIPT = Path(__file__).with_name("gltf_validate.js")
NODE_PIN = Path(__file__).with_name("node") / "package.json"


def _gltf_validator() -> Path:
    """The validator's folder, as installed at set-up (``make gltf-validator``, part of ``make test``) at
    the version pinned in ``tests/node``; nothing is installed or fetched here. Skips only without node or
    npm; with them, a missing or different validator is a failed set-up and fails the test."""
    missing = [tool for tool in ("node", "npm") if shutil.which(tool) is None]
    if missing:
        pytest.skip(f"{' and '.join(missing)} not installed: the Khronos glTF validator cannot run")
    pinned = json.loads(NODE_PIN.read_text())["dependencies"]["gltf-validator"]
    installed = GLTF_VALIDATOR / "package.json"
    if not installed.is_file():
        pytest.fail(
            f"the Khronos glTF validator {pinned} is not installed in .node: run `make gltf-validator`"
        )
    version = json.loads(installed.read_text())["version"]
    if version != pinned:
        pytest.fail(f"the glTF validator in .node is {version}, pinned {pinned}: run `make gltf-validator`")
    return GLTF_VALIDATOR


def gltf_reports(*paths) -> list[dict]:
    """One validator report (``issues``) per file."""
    out = subprocess.run(
        ["node", str(GLTF_SCRIPT), str(_gltf_validator()), *map(str, paths)],
        check=True,
        capture_output=True,
        text=True,
        timeout=120,
    )
    return [r["issues"] for r in json.loads(out.stdout)]


def usd_errors(path) -> list[str]:
    """Errors of ``pxr.UsdUtils.ComplianceChecker`` where this usd-core has it, else of every
    registered ``UsdValidation`` validator (its successor, which ``usdchecker`` runs)."""
    from pxr import Usd, UsdUtils

    if hasattr(UsdUtils, "ComplianceChecker"):
        checker = UsdUtils.ComplianceChecker(rootPackageOnly=False, skipVariants=False)
        checker.CheckCompliance(str(path))
        return list(checker.GetErrors()) + list(checker.GetFailedChecks())
    from pxr import UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert len(validators) > 10  # the geometry, skeleton and stage-metadata checks are among them
    found = UsdValidation.ValidationContext(validators).Validate(Usd.Stage.Open(str(path)))
    return [
        f"{e.GetName()}: {e.GetMessage()}"
        for e in found
        if e.GetType() == UsdValidation.ValidationErrorType.Error
    ]
