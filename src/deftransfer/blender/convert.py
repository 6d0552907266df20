"""What the add-on does to Blender's data on arrays: axes, the check of a mesh against a
correspondence, marker pairs and regions from vertex groups, the option values from the panel.

This module needs numpy only (no ``bpy``): the operators read Blender's data into arrays
(:mod:`deftransfer.blender.scene`) and hand them here, so each rule is tested without Blender.

Axes
----
Blender's scenes are Z-up. Its importers turn a Y-up file (OBJ, glTF, FBX exported Y-up) into Z-up
by the rotation of +90° about X, ``(x, y, z)_file → (x, −z, y)_blender``. A correspondence computed
on the files therefore meets the imported meshes turned by that rotation. :func:`match_mesh` names
the case, and :data:`AXES` converts: ``"Y_UP"`` maps Blender's coordinates into a Y-up
correspondence's frame and back (exactly: the rotation only permutes and negates coordinates).

Examples
--------
>>> import numpy as np
>>> V = np.array([[1.0, 2.0, 3.0]])
>>> to_file(V, "Y_UP").tolist(), from_file(to_file(V, "Y_UP"), "Y_UP").tolist()
([[1.0, 3.0, -2.0]], [[1.0, 2.0, 3.0]])
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..options import Regions, TransferOptions

__all__ = [
    "AXES",
    "to_file",
    "from_file",
    "float32_tolerance",
    "match_mesh",
    "MeshMatch",
    "marker_pairs_from_groups",
    "GROUP_MARKERS",
    "parse_markers_property",
    "regions_from_groups",
    "transfer_options",
]

#: Axis conversions between Blender's object space and a correspondence's frame: name →
#: (3, 3) matrix ``R`` with ``p_file = R p_blender``, and how to say it in a message.
AXES = {
    "NONE": (np.eye(3), "as they are"),
    "Y_UP": (np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]).T, "turned from Y-up to Z-up"),
    "Z_UP": (np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]), "turned from Z-up to Y-up"),
}


def to_file(V: np.ndarray, axes: str) -> np.ndarray:
    """Blender object-space positions (..., 3) in the correspondence's frame."""
    R = AXES[axes][0]
    return np.ascontiguousarray(V @ R.T) if axes != "NONE" else np.ascontiguousarray(V, dtype=np.float64)


def from_file(V: np.ndarray, axes: str) -> np.ndarray:
    """Positions (..., 3) in the correspondence's frame back in Blender's object space."""
    R = AXES[axes][0]
    return np.ascontiguousarray(V @ R) if axes != "NONE" else np.ascontiguousarray(V, dtype=np.float64)


def float32_tolerance(V_ref: np.ndarray) -> float:
    """How far a float32 copy of ``V_ref`` may be from it: four float32 ulps of its largest coordinate
    (``4 · 2⁻²⁴ · max|V_ref|``), so a mesh read from a float64 file into Blender still matches it."""
    scale = float(np.abs(V_ref).max()) if V_ref.size else 0.0
    return 4.0 * 2.0**-24 * max(scale, np.finfo(np.float32).tiny)


@dataclass(frozen=True)
class MeshMatch:
    """The outcome of :func:`match_mesh`: the largest deviation and the tolerance it met."""

    max_deviation: float
    tolerance: float


def _deviation(V: np.ndarray, V_ref: np.ndarray) -> float:
    return float(np.abs(V - V_ref).max()) if V.size else 0.0


def match_mesh(V, F, V_ref, F_ref, *, axes: str, name: str, role: str, where: str) -> MeshMatch:
    """Check that a Blender mesh (object space, triangulated) is the correspondence's ``role`` mesh.

    Parameters
    ----------
    V : (n, 3) float64
        The object's rest positions in Blender's object space (float32 values).
    F : (m, 3) int64
        Its triangles (Blender's triangulation of its faces).
    V_ref, F_ref : arrays
        The correspondence's mesh.
    axes : {"NONE", "Y_UP", "Z_UP"}
        The conversion the user chose (:data:`AXES`).
    name, role, where : str
        The object's name, "source" or "target", and the correspondence file, for the message.

    Returns
    -------
    MeshMatch

    Raises
    ------
    InputError
        If the vertex or triangle counts differ, the triangles differ, or a vertex (converted by
        ``axes``) is farther than :func:`float32_tolerance` from the stored one; when another axis
        conversion would match, the message names it and the setting that converts.

    Notes
    -----
    Blender stores positions as float32, so the check is not the bit-exact hash of
    :func:`deftransfer.io.check_mesh_matches`: a vertex matches when ``|R v − v_ref|_∞ ≤ 4 · 2⁻²⁴ ·
    max|V_ref|``, ``R`` the conversion of ``axes``.
    """
    head = f"{role} '{name}' is not the {role} mesh of the correspondence {where}"
    if V.shape[0] != V_ref.shape[0]:
        raise InputError(
            f"{head}: it has {V.shape[0]} vertices, the correspondence's {role} {V_ref.shape[0]}"
        )
    if F.shape[0] != F_ref.shape[0]:
        raise InputError(
            f"{head}: it has {F.shape[0]} triangles (its faces triangulated), the correspondence's "
            f"{role} {F_ref.shape[0]}"
        )
    if (F != F_ref).any():
        i = int(np.argmax((F != F_ref).any(axis=1)))
        raise InputError(
            f"{head}: triangle {i} is {tuple(F[i].tolist())} here, {tuple(F_ref[i].tolist())} there "
            "(the faces were edited since)"
        )
    tol = float32_tolerance(V_ref)
    dev = _deviation(to_file(V, axes), V_ref)
    if dev <= tol:
        return MeshMatch(dev, tol)
    for other, (_, said) in AXES.items():
        if other != axes and _deviation(to_file(V, other), V_ref) <= tol:
            how = (
                "without conversion"
                if other == "NONE"
                else f"{said} (as Blender's importers turn such files)"
            )
            raise InputError(
                f"{role} '{name}' is the {role} mesh of the correspondence {where} {how}: set Axes to "
                f"'{other}' (scene.deftransfer.axes = '{other}')"
            )
    d = np.abs(to_file(V, axes) - V_ref).max(axis=1)
    raise InputError(
        f"{head}: {int((d > tol).sum())} vertices moved since, the most by {d.max():.3g} "
        f"(vertex {int(np.argmax(d))}); the mesh was edited since the correspondence"
    )


#: The prefix of the marker property that selects marker pairs from vertex groups.
GROUP_MARKERS = "groups:"


def parse_markers_property(markers: str) -> tuple[str, str]:
    """The correspond operator's ``markers``: ``""`` → ("auto", ""), ``"groups:PREFIX"`` →
    ("groups", PREFIX), anything else → ("file", path)."""
    if not markers.strip():
        return "auto", ""
    if markers.startswith(GROUP_MARKERS):
        return "groups", markers[len(GROUP_MARKERS) :]
    return "file", markers


def marker_pairs_from_groups(
    groups_src: Mapping[str, np.ndarray], groups_tgt: Mapping[str, np.ndarray], prefix: str, names=("", "")
) -> tuple[np.ndarray, list[str]]:
    """Marker pairs from vertex groups named alike on both meshes, one vertex each.

    Parameters
    ----------
    groups_src, groups_tgt : mapping of str → (k,) int64
        Each mesh's vertex groups: name → the vertices in it (with a weight above zero).
    prefix : str
        Only groups whose names start with it. With a prefix every such group must be on both
        meshes with one vertex on each; without one, the groups named alike that hold one vertex on
        both are the markers and the others (regions) are left alone.
    names : (str, str)
        The objects' names, for messages.

    Returns
    -------
    markers : (l, 2) int64
        (source vertex, target vertex), in the order of the source's groups.
    used : list of str
        The groups' names.

    Raises
    ------
    InputError
        Fewer than three pairs, or (with a prefix) a group missing on one side or holding more or
        fewer than one vertex.

    Examples
    --------
    >>> import numpy as np
    >>> src = {"nose": np.array([4]), "eye": np.array([7]), "chin": np.array([1]), "lips": np.arange(5)}
    >>> tgt = {"nose": np.array([40]), "eye": np.array([70]), "chin": np.array([10]), "lips": np.arange(9)}
    >>> marker_pairs_from_groups(src, tgt, "")[0].tolist()
    [[4, 40], [7, 70], [1, 10]]
    """
    pairs, used = [], []
    for g, verts in groups_src.items():
        if not g.startswith(prefix) or (not prefix and g not in groups_tgt):
            continue
        other = groups_tgt.get(g)
        if other is None:
            raise InputError(f"marker group '{g}' of '{names[0]}' has no group of that name on '{names[1]}'")
        counts = (len(verts), len(other))
        if counts != (1, 1):
            if not prefix:
                continue
            raise InputError(
                f"marker group '{g}' should hold one vertex on each mesh, it holds {counts[0]} on "
                f"'{names[0]}' and {counts[1]} on '{names[1]}'"
            )
        pairs.append((int(verts[0]), int(other[0])))
        used.append(g)
    if len(pairs) < 3:
        which = f"starting with '{prefix}'" if prefix else "named alike on both meshes with one vertex each"
        raise InputError(
            f"markers from vertex groups: {len(pairs)} groups {which}, the correspondence needs at least 3"
        )
    return np.array(pairs, dtype=np.int64).reshape(-1, 2), used


def _members(groups: Mapping[str, tuple[np.ndarray, np.ndarray]], name: str, target: str) -> tuple:
    if name not in groups:
        raise InputError(f"target '{target}' has no vertex group '{name}'")
    return groups[name]


def regions_from_groups(
    groups: Mapping[str, tuple[np.ndarray, np.ndarray]],
    n_vertices: int,
    settings: Mapping,
    target: str = "the target",
) -> Regions:
    """The :class:`~deftransfer.options.Regions` the panel names, from the target's vertex groups.

    Parameters
    ----------
    groups : mapping of str → ((k,) int64, (k,) float64)
        The target's vertex groups: name → (vertices, weights) of the vertices assigned to it.
    n_vertices : int
    settings : mapping
        ``weights``, ``rest_mask``, ``pin`` (a group's name or ""), ``rigid_prefix`` (every group
        whose name starts with it is one rigid part; "" for none), ``stabilize`` (bool).
    target : str
        The target's name, for messages.

    Returns
    -------
    Regions
        ``weights``: per-vertex, the group's weight where assigned and 1 elsewhere (a weight of 0 is
        refused: the term weights must be positive); ``rest_mask`` and ``pin``: the group's
        vertices of positive weight; ``rigid_masks``: one per rigid group; ``stabilize``: "all".

    Examples
    --------
    >>> import numpy as np
    >>> g = {"w": (np.array([0, 2]), np.array([0.5, 2.0])), "rigid.eye": (np.array([3, 4]), np.ones(2))}
    >>> r = regions_from_groups(g, 5, {"weights": "w", "rigid_prefix": "rigid"})
    >>> r.weights.tolist(), [m.tolist() for m in r.rigid_masks]
    ([0.5, 1.0, 2.0, 1.0, 1.0], [[3, 4]])
    """
    fields: dict = {}
    if settings.get("weights"):
        idx, w = _members(groups, settings["weights"], target)
        weights = np.ones(n_vertices)
        weights[idx] = w
        if (w <= 0).any():
            i = int(idx[np.argmax(w <= 0)])
            raise InputError(
                f"weights group '{settings['weights']}' of '{target}' gives vertex {i} the weight "
                f"{weights[i]:g}: the term weights must be positive (unassigned vertices keep 1)"
            )
        fields["weights"] = weights
    for key in ("rest_mask", "pin"):
        if settings.get(key):
            idx, w = _members(groups, settings[key], target)
            fields[key] = np.sort(idx[w > 0])
    prefix = settings.get("rigid_prefix") or ""
    if prefix:
        fields["rigid_masks"] = tuple(
            np.sort(idx[w > 0]) for name, (idx, w) in sorted(groups.items()) if name.startswith(prefix)
        )
    if settings.get("stabilize"):
        fields["stabilize"] = "all"
    return Regions(**fields)


def transfer_options(settings: Mapping) -> TransferOptions:
    """:class:`~deftransfer.options.TransferOptions` from the panel's fields of the same names
    (``backend`` "AUTO" → None); unknown fields refused by :meth:`TransferOptions.from_mapping`.

    >>> transfer_options({"formulation": "paper", "backend": "AUTO"}).formulation
    'paper'
    """
    raw = dict(settings)
    if raw.get("backend") == "AUTO":
        raw["backend"] = None
    return TransferOptions.from_mapping(raw, "the panel's transfer options")
