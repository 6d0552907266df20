"""The panel's settings, ``scene.deftransfer``: the objects, where the markers come from, the
correspondence file, the axis conversion, the transfer options and the regions' vertex groups.

The transfer options carry the field names and values of :class:`deftransfer.options.TransferOptions`
(``backend`` "AUTO" for its None), so the operators build that value from them unchanged
(:func:`deftransfer.blender.convert.transfer_options`); the region fields name vertex groups of the
target (:func:`deftransfer.blender.convert.regions_from_groups`).
"""

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, PointerProperty, StringProperty

from ..options import BACKENDS, REGION_DEPTH, TransferOptions

__all__ = ["DeftransferSettings", "CLASSES"]

_DEFAULTS = TransferOptions()

_AXES_ITEMS = [
    (
        "NONE",
        "As Is",
        "The correspondence's meshes are in Blender's object space (computed here, or Z-up files)",
    ),
    (
        "Y_UP",
        "Y-up File",
        "The correspondence was computed on Y-up files, which Blender's importers turn to Z-up",
    ),
    (
        "Z_UP",
        "Z-up File, Y-up Here",
        "The correspondence was computed on Z-up files, the objects were turned to Y-up",
    ),
]


def _is_mesh(_self, ob) -> bool:
    return ob.type == "MESH"


class DeftransferSettings(bpy.types.PropertyGroup):
    """The Deformation Transfer panel's settings (``scene.deftransfer``)."""

    source: PointerProperty(
        name="Source", type=bpy.types.Object, poll=_is_mesh, description="The source mesh"
    )
    target: PointerProperty(
        name="Target",
        type=bpy.types.Object,
        poll=_is_mesh,
        description="The target mesh, which receives the result",
    )
    marker_mode: EnumProperty(
        name="Markers",
        items=[
            ("AUTO", "Automatic", "Propose marker pairs automatically from the two shapes"),
            (
                "FILE",
                "File",
                "Read marker pairs from a file (0-based 'source target' lines, or any dialect read)",
            ),
            ("GROUPS", "Vertex Groups", "Vertex groups named alike on both meshes, each holding one vertex"),
        ],
        default="AUTO",
    )
    marker_file: StringProperty(name="Marker File", subtype="FILE_PATH", description="The marker file")
    marker_prefix: StringProperty(
        name="Group Prefix",
        description="Only vertex groups whose names start with this (empty: every group named alike on "
        "both meshes with one vertex on each)",
    )
    correspondence: StringProperty(
        name="Correspondence",
        subtype="FILE_PATH",
        description="The correspondence file; empty: the target's own (beside the .blend, or in a temporary "
        "folder for an unsaved file)",
    )
    axes: EnumProperty(
        name="Axes",
        items=_AXES_ITEMS,
        default="NONE",
        description="Convert the objects' axes to the correspondence's",
    )
    formulation: EnumProperty(
        name="Formulation",
        items=[
            ("gradient", "Gradient", "Vertices only (Botsch et al. 2006), faster"),
            ("paper", "Paper", "Vertices and fourth vertices (Sumner & Popović 2004, eq. 8)"),
        ],
        default=_DEFAULTS.formulation,
    )
    weighting: EnumProperty(
        name="Weighting",
        items=[
            ("uniform", "Uniform", "Every triangle pair weighs the same (the paper's energy)"),
            ("area", "Area", "Each pair weighted by its target triangle's area"),
        ],
        default=_DEFAULTS.weighting,
    )
    unmatched: EnumProperty(
        name="Unmatched",
        items=[
            ("auto", "Auto", "Small gaps take their neighbours' deformation, large regions stay at rest"),
            ("fill", "Fill", "Every unmatched triangle takes its nearest matched neighbour's deformation"),
            ("identity", "Rest", "Every unmatched triangle stays at rest"),
            ("none", "None", "No term for unmatched triangles"),
        ],
        default=_DEFAULTS.unmatched,
    )
    region_depth: FloatProperty(
        name="Region Depth",
        default=REGION_DEPTH,
        min=0.0,
        description="An unmatched set deeper than this times √(target area) is a region that stays at rest",
    )
    hold_regions: BoolProperty(
        name="Hold Regions",
        default=_DEFAULTS.hold_regions,
        description="Hold the vertices inside unmatched regions at rest",
    )
    robust: BoolProperty(
        name="Robust",
        default=_DEFAULTS.robust,
        description="Detect and replace implausible source gradients per pose",
    )
    backend: EnumProperty(
        name="Solver",
        items=[("AUTO", "Automatic", "The fastest sparse Cholesky available")]
        + [(b, b, f"The {b} sparse Cholesky") for b in BACKENDS],
        default="AUTO",
    )
    weights: StringProperty(
        name="Weights", description="Vertex group of per-vertex term weights (unassigned vertices weigh 1)"
    )
    rest_mask: StringProperty(name="Rest Mask", description="Vertex group of target vertices held at rest")
    pin: StringProperty(
        name="Pins", description="Vertex group of target vertices pinned at their rest positions"
    )
    rigid_prefix: StringProperty(
        name="Rigid Prefix",
        description="Every vertex group whose name starts with this moves as one rigid part",
    )
    stabilize: BoolProperty(
        name="Stabilize", default=False, description="Remove each source pose's global rigid motion first"
    )


CLASSES = (DeftransferSettings,)


def register_settings() -> None:
    bpy.types.Scene.deftransfer = PointerProperty(type=DeftransferSettings)


def unregister_settings() -> None:
    del bpy.types.Scene.deftransfer
