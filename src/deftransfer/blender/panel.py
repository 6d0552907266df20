"""The sidebar panel: View3D ▸ Sidebar ▸ Deformation Transfer."""

import bpy

from .operators import CORRESPONDENCE_PROPERTY

__all__ = ["DEFTRANSFER_PT_panel", "CLASSES"]


def _object_call(layout, idname: str, s, text: str, icon: str):
    """A button for an operator with the panel's objects and correspondence file."""
    op = layout.operator(idname, text=text, icon=icon)
    op.source = s.source.name if s.source else ""
    op.target = s.target.name if s.target else ""
    op.correspondence = s.correspondence
    return op


class DEFTRANSFER_PT_panel(bpy.types.Panel):  # noqa: N801 (Blender's naming)
    """Deformation transfer between two meshes (Sumner & Popović 2004)"""

    bl_label = "Deformation Transfer"
    bl_idname = "DEFTRANSFER_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Deformation Transfer"

    def draw(self, context):
        s = context.scene.deftransfer
        layout = self.layout
        layout.use_property_split = True
        col = layout.column()
        col.prop(s, "source")
        col.prop(s, "target")
        self._draw_markers(layout, s)
        col = layout.column()
        col.prop(s, "correspondence")
        if s.target is not None and not s.correspondence and CORRESPONDENCE_PROPERTY in s.target:
            col.label(text=f"Target's: {s.target[CORRESPONDENCE_PROPERTY]}", icon="FILE")
        col.prop(s, "axes")
        self._draw_options(layout, s)
        self._draw_regions(layout, s)
        col = layout.column(align=True)
        _object_call(col, "deftransfer.transfer_shape_keys", s, "Transfer Shape Keys", "SHAPEKEY_DATA")
        op = _object_call(col, "deftransfer.transfer_animation", s, "Transfer Animation", "RENDER_ANIMATION")
        op.frame_start, op.frame_end = context.scene.frame_start, context.scene.frame_end

    @staticmethod
    def _draw_markers(layout, s):
        box = layout.box()
        box.prop(s, "marker_mode")
        if s.marker_mode == "FILE":
            box.prop(s, "marker_file")
        elif s.marker_mode == "GROUPS":
            box.prop(s, "marker_prefix")
        op = _object_call(box, "deftransfer.correspond", s, "Correspond", "MOD_MESHDEFORM")
        op.markers = {"AUTO": "", "FILE": s.marker_file, "GROUPS": "groups:" + s.marker_prefix}[s.marker_mode]

    @staticmethod
    def _draw_options(layout, s):
        box = layout.box()
        box.label(text="Transfer")
        for name in (
            "formulation",
            "weighting",
            "unmatched",
            "region_depth",
            "hold_regions",
            "robust",
            "backend",
        ):
            box.prop(s, name)

    @staticmethod
    def _draw_regions(layout, s):
        box = layout.box()
        box.label(text="Regions (target vertex groups)")
        for name in ("weights", "rest_mask", "pin"):
            if s.target is not None:
                box.prop_search(s, name, s.target, "vertex_groups")
            else:
                box.prop(s, name)
        box.prop(s, "rigid_prefix")
        box.prop(s, "stabilize")


CLASSES = (DEFTRANSFER_PT_panel,)
