"""Blender as a Python module in the test process: loaded first, or its modules left out.

``bpy`` and ``pymeshlab`` each bring a build of Embree; when pymeshlab's is loaded first, ``import
bpy`` fails with an undefined symbol. So when the Blender tests or the add-on's modules are part of
the run, ``bpy`` is imported here, before any test module imports pymeshlab. Where ``bpy`` cannot be
imported (it needs Python 3.11 and numpy < 2: ``pip install -e '.[blender]'``), the add-on's modules
that import it are not collected for their doctests, and the Blender tests skip with that reason.
"""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parent
#: The add-on's modules that import bpy at module level.
BPY_MODULES = [
    "src/deftransfer/blender/" + m for m in ("scene.py", "operators.py", "properties.py", "panel.py")
]

try:
    import bpy  # noqa: F401

    BPY_ERROR = None
except ImportError as exc:
    BPY_ERROR = f"bpy (Blender as a Python module) cannot be imported: {exc}; pip install -e '.[blender]'"

# tests/_blender_install.py is a script that tests/test_blender_package.py runs in a Blender of its own.
collect_ignore = ["tests/_blender_install.py", *([*BPY_MODULES, "tests/_blender.py"] if BPY_ERROR else [])]
