"""The Blender add-on: deformation transfer inside Blender (4.2 and later, as an extension).

``register()`` adds the panel (View3D ▸ Sidebar ▸ Deformation Transfer), its settings
(``scene.deftransfer``) and three operators:

- ``bpy.ops.deftransfer.correspond(source="", target="", markers="", correspondence="")``
- ``bpy.ops.deftransfer.transfer_shape_keys(source="", target="", correspondence="")``
- ``bpy.ops.deftransfer.transfer_animation(source="", target="", correspondence="", frame_start=…, frame_end=…)``

The modules that import ``bpy`` (``scene``, ``operators``, ``properties``, ``panel``) are imported by
``register()``; ``convert`` and ``pointcache`` hold the rules on arrays and need numpy only. See
docs/blender.md.
"""

from __future__ import annotations

from ..errors import missing_extra

__all__ = ["register", "unregister"]


def _classes() -> tuple:
    try:
        import bpy  # noqa: F401
    except ImportError:
        raise missing_extra("bpy", "the Blender add-on") from None
    from . import operators, panel, properties

    return (*properties.CLASSES, *operators.CLASSES, *panel.CLASSES)


def register() -> None:
    """Register the add-on's classes and the scene's settings with Blender (once: calling it again
    while registered changes nothing)."""
    import bpy

    from . import properties

    for cls in _classes():
        if not cls.is_registered:
            bpy.utils.register_class(cls)
    if not hasattr(bpy.types.Scene, "deftransfer"):
        properties.register_settings()


def unregister() -> None:
    """Undo :func:`register`."""
    import bpy

    from . import properties

    properties.unregister_settings()
    for cls in reversed(_classes()):
        bpy.utils.unregister_class(cls)
