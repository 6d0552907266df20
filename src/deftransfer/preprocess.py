"""Preprocessing with pymeshlab: clean a mesh, resample it for the correspondence, and carry the
correspondence back to the user's own meshes.

Three tools, each a function of its own:

1. :func:`clean_mesh` runs MeshLab's cleaning filters (duplicate vertices and faces, zero-area faces,
   non-manifold edges and vertices, unreferenced vertices, optionally small holes, coherent
   orientation) and returns, with the cleaned mesh, the *vertex map* (the original vertex each cleaned
   vertex comes from, positions bit-identical) and the *face map* (the original face each cleaned face
   comes from, -1 for a face that closes a hole), so that markers, poses and correspondences can be
   moved between the original and the cleaned mesh (:func:`remap_markers`, :meth:`CleanResult.apply`).
2. :func:`remesh` resamples a mesh for the correspondence: isotropic remeshing to a target edge length,
   or quadric decimation of a dense mesh.
3. :func:`carry_pairs_back` carries a triangle correspondence computed on remeshed copies back to the
   original meshes, and :func:`snap_markers` moves markers onto a copy, so that the transfer always
   runs on the user's own target topology. Running the correspondence on the copies is the workflow
   layer's job (:func:`deftransfer.pipeline.correspond_resampled`); this module knows nothing of it.

This is the only module that imports pymeshlab, and it does so inside the functions that need it, so
the rest of the toolkit neither loads it nor needs it.

References
----------
.. [1] R. W. Sumner and J. Popović, "Deformation Transfer for Triangle Meshes", ACM Transactions on
   Graphics 23(3) (SIGGRAPH 2004), §5.
.. [2] P. Cignoni, M. Callieri, M. Corsini, M. Dellepiane, F. Ganovelli and G. Ranzuglia, "MeshLab: an
   Open-Source Mesh Processing Tool", Eurographics Italian Chapter Conference 2008; A. Muntoni and
   P. Cignoni, PyMeshLab (2021), doi:10.5281/zenodo.4438750.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from . import geometry as geo
from ._checks import as_mesh, whole_numbers
from .errors import InputError, MissingDependencyError, missing_extra
from .markers import validate_markers

__all__ = [
    "CLEAN_FILTERS",
    "REMESH_METHODS",
    "CARRY_METHODS",
    "MissingDependencyError",
    "CleanResult",
    "RemeshResult",
    "clean_mesh",
    "remap_markers",
    "remesh",
    "carry_pairs_back",
    "snap_markers",
]

#: ``"isotropic"``: MeshLab's isotropic explicit remeshing to the target edge length;
#: ``"decimate"``: quadric edge collapse down to the face count of that edge length (never refines).
REMESH_METHODS = ("isotropic", "decimate")
#: How :func:`deftransfer.pipeline.correspond_resampled` brings the pairs back to the original meshes: ``"pairs"`` hops
#: through nearest compatible triangles (:func:`carry_pairs_back`); ``"deformation"`` interpolates the
#: deformed remeshed source onto the original source and matches it with the original target.
CARRY_METHODS = ("pairs", "deformation")

_INT32_MAX = 2**31 - 1


def _pymeshlab():
    """Import pymeshlab on first use (it takes ~0.2 s and is needed only here)."""
    try:
        import pymeshlab
    except ImportError as exc:  # pragma: no cover - pymeshlab is a dependency of the package
        raise missing_extra("pymeshlab", "cleaning and remeshing") from exc
    return pymeshlab


def _meshset(
    V: np.ndarray, F: np.ndarray, v_tags: np.ndarray | None = None, f_tags: np.ndarray | None = None
):
    """A pymeshlab MeshSet holding one mesh; ``v_tags`` / ``f_tags`` become the vertex / face quality."""
    pml = _pymeshlab()
    if V.shape[0] > _INT32_MAX or F.shape[0] > _INT32_MAX:
        raise InputError(
            f"pymeshlab takes at most {_INT32_MAX} vertices and faces, got {V.shape[0]}, {F.shape[0]}"
        )
    kw: dict[str, Any] = {}
    if v_tags is not None:
        kw["v_scalar_array"] = np.ascontiguousarray(v_tags, dtype=np.float64)
    if f_tags is not None:
        kw["f_scalar_array"] = np.ascontiguousarray(f_tags, dtype=np.float64)
    ms = pml.MeshSet()
    ms.add_mesh(pml.Mesh(vertex_matrix=V, face_matrix=np.ascontiguousarray(F, dtype=np.int32), **kw))
    return ms


def _counts(ms) -> tuple[int, int]:
    m = ms.current_mesh()
    return int(m.vertex_number()), int(m.face_number())


def _apply(ms, name: str, **kw) -> dict:
    """Apply a pymeshlab filter; return its output dict (ints), turn its failures into InputError."""
    pml = _pymeshlab()
    try:
        out = ms.apply_filter(name, **kw)
    except pml.PyMeshLabException as exc:
        msg = " ".join(str(exc).split())
        if name == "meshing_re_orient_faces_coherently" and "manifold" in msg:
            raise InputError(
                "cannot orient the faces coherently: the mesh has non-manifold edges or vertices "
                "(clean with repair_nonmanifold=True, or pass orient=False / --no-orient)"
            ) from None
        raise InputError(f"pymeshlab filter {name} failed: {msg}") from None
    return {k: (int(v) if isinstance(v, (int, np.integer)) else v) for k, v in (out or {}).items()}


def _read(ms) -> tuple[np.ndarray, np.ndarray]:
    m = ms.current_mesh()
    V = np.ascontiguousarray(m.vertex_matrix(), dtype=np.float64)
    F = np.ascontiguousarray(m.face_matrix(), dtype=np.int64).reshape(-1, 3)
    return V, F


def _is_whole(x) -> bool:
    """An integer (numpy too) or a float that is one; not a bool, not a string."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, (int, float, np.integer, np.floating)):
        return False
    if isinstance(x, (int, np.integer)):
        return True
    return bool(np.isfinite(x) and int(x) == x)


def _tags(values: np.ndarray, n: int, what: str) -> np.ndarray:
    """Decode 1-based tags carried in a float64 quality array: 0-based indices, -1 where untagged (0).

    float64 holds every integer up to 2**53 exactly, so the tags survive as long as a filter copies
    the quality rather than interpolating it; anything else is a broken invariant of this module.
    """
    t = np.asarray(values, dtype=np.float64)
    if not (whole_numbers(t).all() and t.min(initial=0) >= 0 and t.max(initial=0) <= n):
        raise RuntimeError(f"pymeshlab did not carry the {what} tags through the filters unchanged")
    return t.astype(np.int64) - 1


@dataclass(frozen=True, eq=False)
class CleanResult:
    """The result of :func:`clean_mesh`.

    Attributes
    ----------
    V : (n_clean, 3) float64
        Cleaned vertices; row i is bit-identical to ``V_original[vertex_map[i]]``.
    F : (m_clean, 3) int64
        Cleaned triangles. A face kept from the input lists its vertices starting with the copy of the
        original face's first vertex, in the original order unless its orientation was flipped (then
        ``[a, c, b]`` for the original ``[a, b, c]``). Kept faces are in their original order; faces
        that close holes come last.
    vertex_map : (n_clean,) int64
        Index of the original vertex each cleaned vertex comes from. A vertex split by the non-manifold
        repair appears more than once; a merged duplicate, an unreferenced vertex or a vertex of removed
        faces only does not appear.
    face_map : (m_clean,) int64
        Index of the original face each cleaned face comes from, -1 for a face added to close a hole.
    original_to_clean : (n_original,) int64
        For each original vertex, the cleaned vertex that stands for it: its own copy (the first one,
        if it was split), or for a merged duplicate the kept vertex at the same position; -1 for a
        vertex that was removed (unreferenced, or on removed faces only).
    report : dict
        ``filters``: one entry per filter applied, with ``vertices_before/after``,
        ``faces_before/after`` and whatever the filter itself reported (``closed_holes``, ...);
        ``flipped_faces``: kept faces whose orientation was reversed; with ``orient=True`` also
        ``orientable`` and ``orientation_clashes_before/after`` (edges two faces traverse the same
        way, in the input's orientation and in the result).
    n_vertices_before, n_faces_before : int
        Size of the input.
    time_s : float
        Wall time of the cleaning.
    """

    V: np.ndarray
    F: np.ndarray
    vertex_map: np.ndarray
    face_map: np.ndarray
    original_to_clean: np.ndarray
    report: dict
    n_vertices_before: int
    n_faces_before: int
    time_s: float = 0.0

    @property
    def changed(self) -> bool:
        """Whether cleaning changed anything (vertices, faces, their order or orientation)."""
        n, m = self.n_vertices_before, self.n_faces_before
        return not (
            self.V.shape[0] == n
            and self.F.shape[0] == m
            and np.array_equal(self.vertex_map, np.arange(n))
            and np.array_equal(self.face_map, np.arange(m))
            and self.report.get("flipped_faces", 0) == 0
        )

    def apply(self, V_pose) -> np.ndarray:
        """A pose of the original mesh, (n, 3) or (T, n, 3), as a pose of the cleaned mesh (faces ``F``).

        Returns ``V_pose[..., vertex_map, :]`` (a copy).
        """
        X = np.asarray(V_pose, dtype=np.float64)
        if X.ndim not in (2, 3) or X.shape[-2:] != (self.n_vertices_before, 3):
            raise InputError(
                f"V_pose should have shape ({self.n_vertices_before}, 3) or (T, {self.n_vertices_before}, 3) "
                f"(the original mesh's vertices), got {X.shape}"
            )
        return np.ascontiguousarray(X[..., self.vertex_map, :])

    def summary(self) -> str:
        """One line: sizes before → after and what changed."""
        r = self.report
        what = [
            f"{r[k]} {label}"
            for k, label in (
                ("merged_vertices", "duplicate vertices merged"),
                ("split_vertices", "non-manifold vertices split"),
                ("removed_vertices", "vertices removed"),
                ("removed_faces", "faces removed"),
                ("added_faces", "hole faces added"),
                ("flipped_faces", "faces flipped"),
            )
            if r.get(k)
        ]
        return (
            f"{self.n_vertices_before} → {self.V.shape[0]} vertices, {self.n_faces_before} → {self.F.shape[0]} "
            f"triangles ({', '.join(what) if what else 'nothing changed'}; {self.time_s:.2f} s)"
        )

    def to_json(self, *, maps: bool = True) -> dict:
        """A JSON-ready dict: the report, the counts and (``maps=True``) the three index maps."""
        out = {
            "vertices_before": self.n_vertices_before,
            "vertices_after": int(self.V.shape[0]),
            "faces_before": self.n_faces_before,
            "faces_after": int(self.F.shape[0]),
            "time_s": self.time_s,
            **self.report,
        }
        if maps:
            out["vertex_map"] = self.vertex_map.tolist()
            out["face_map"] = self.face_map.tolist()
            out["original_to_clean"] = self.original_to_clean.tolist()
        return out


def _clean_steps(
    close_holes: int | None, orient: bool, repair_nonmanifold: bool, min_component_faces: int | None
) -> list[tuple[str, dict]]:
    steps: list[tuple[str, dict]] = [
        ("meshing_remove_duplicate_vertices", {}),
        ("meshing_remove_duplicate_faces", {}),
        ("meshing_remove_null_faces", {}),
    ]
    if repair_nonmanifold:
        steps += [
            ("meshing_repair_non_manifold_edges", {"method": "Remove Faces"}),
            ("meshing_repair_non_manifold_vertices", {"vertdispratio": 0.0}),
        ]
    steps.append(("meshing_remove_unreferenced_vertices", {}))
    if min_component_faces is not None:
        steps.append(
            (
                "meshing_remove_connected_component_by_face_number",
                {"mincomponentsize": int(min_component_faces), "removeunref": True},
            )
        )
    if close_holes is not None:
        steps.append(
            (
                "meshing_close_holes",
                # pymeshlab closes holes of *fewer* than maxholesize edges (measured): +1 for "at most".
                {"maxholesize": int(close_holes) + 1, "selfintersection": True, "refinehole": False},
            )
        )
    if orient:
        steps.append(("meshing_re_orient_faces_coherently", {}))
    return steps


#: The cleaning filters, in the order :func:`clean_mesh` applies them (pymeshlab names), every
#: optional one included: small components, hole closing and orientation run only when asked for.
CLEAN_FILTERS = tuple(name for name, _ in _clean_steps(0, True, True, 0))


def _position_keys(V: np.ndarray) -> np.ndarray:
    """One opaque key per row: equal keys ⇔ equal positions (``-0.0`` and ``0.0`` are the same)."""
    return np.ascontiguousarray(V + 0.0).view(np.dtype((np.void, 24))).ravel()


def _original_to_clean(V0: np.ndarray, Vc: np.ndarray, vertex_map: np.ndarray) -> np.ndarray:
    """For each original vertex its first cleaned copy, else the cleaned vertex at the same position."""
    n0, nc = V0.shape[0], Vc.shape[0]
    first = np.full(n0, nc, np.int64)
    np.minimum.at(first, vertex_map, np.arange(nc))
    o2c = np.where(first < nc, first, -1)
    rest = np.flatnonzero(o2c < 0)
    if rest.size:
        _, lab = np.unique(np.r_[_position_keys(Vc), _position_keys(V0[rest])], return_inverse=True)
        best = np.full(lab.max() + 1, nc, np.int64)
        np.minimum.at(best, lab[:nc], np.arange(nc))
        hit = best[lab[nc:]]
        o2c[rest] = np.where(hit < nc, hit, -1)
    return o2c


def _representatives(V0: np.ndarray) -> np.ndarray:
    """For each original vertex the lowest index with the same position (identifies merged copies)."""
    _, first, inv = np.unique(_position_keys(V0), return_index=True, return_inverse=True)
    return first[inv].astype(np.int64)


def _first_duplicates(face_map: np.ndarray, F0: np.ndarray, rep: np.ndarray) -> np.ndarray:
    """Let a kept face stand for the first of its duplicates in the input.

    ``meshing_remove_duplicate_faces`` may keep a later copy of a duplicated face (measured: it kept an
    appended copy and dropped the original). Faces with the same vertices (through ``rep``, in any
    order) are interchangeable, so the kept face is relabelled as the lowest-index copy that was
    removed; sorting by the face map then keeps the input's face order.
    """
    kept = face_map >= 0
    key = np.sort(rep[F0], axis=1)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    first = np.full(inv.max() + 1, F0.shape[0], np.int64)
    np.minimum.at(first, inv, np.arange(F0.shape[0]))
    out = face_map.copy()
    cand = first[inv[face_map[kept]]]
    taken = np.zeros(F0.shape[0], bool)
    taken[face_map[kept]] = True
    ok = ~taken[cand]  # the first copy was removed: this kept face can stand for it
    idx = np.flatnonzero(kept)[ok]
    out[idx] = cand[ok]
    return out


def _restore_faces(
    Fc: np.ndarray, face_map: np.ndarray, vertex_map: np.ndarray, F0: np.ndarray, rep: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Write each kept face in its original corner order; find which ones the filters flipped.

    pymeshlab's orientation filter reverses a face by permuting its corners, and may start it at any
    corner. Here each kept cleaned face is rotated so that its corners correspond to the original
    face's, in order (or ``[a, c, b]`` if it was reversed). Returns the faces, the face map (a face
    whose vertices are not its original's through the vertex map is counted as new, -1) and whether
    each face is reversed with respect to its original (False for new faces).
    """
    F = Fc.copy()
    face_map = face_map.copy()
    flipped = np.zeros(Fc.shape[0], bool)
    kept = np.flatnonzero(face_map >= 0)
    o = rep[vertex_map[Fc[kept]]]
    t = rep[F0[face_map[kept]]]
    done = np.zeros(kept.size, bool)
    for reverse in (False, True):
        src = Fc[kept][:, ::-1] if reverse else Fc[kept]
        oo = o[:, ::-1] if reverse else o
        for r in range(3):
            hit = ~done & (np.roll(oo, -r, axis=1) == t).all(axis=1)
            x = np.roll(src, -r, axis=1)[hit]  # corner j ↔ original corner j
            F[kept[hit]] = x[:, [0, 2, 1]] if reverse else x
            flipped[kept[hit]] = reverse
            done |= hit
    face_map[kept[~done]] = -1
    return F, face_map, flipped


def _keep_majority_orientation(
    F: np.ndarray, n_vertices: int, face_map: np.ndarray, flipped: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Per connected component, reverse every face if most kept faces were flipped by the filter.

    The coherent orientation of a component is defined up to reversing all of it; pymeshlab takes the
    one of the component's first face. The input's majority is the better guess of what the user meant
    (one flipped face among thousands should be corrected, not imposed on the others).
    """
    _, lab = geo.face_components(F, n_vertices)
    comp = lab[F[:, 0]]
    kept = face_map >= 0
    nc = comp.max() + 1
    n_flip = np.bincount(comp[kept & flipped], minlength=nc)
    n_same = np.bincount(comp[kept & ~flipped], minlength=nc)
    invert = (n_flip > n_same)[comp]
    if invert.any():
        F = F.copy()
        F[invert] = F[invert][:, [0, 2, 1]]
        flipped = flipped ^ (invert & kept)
    return F, flipped


def _orientation_clashes(F: np.ndarray) -> int:
    """Edges that two faces traverse in the same direction (0 on a coherently oriented mesh)."""
    E = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]).astype(np.int64)
    _, counts = np.unique(E[:, 0] * (int(F.max()) + 1) + E[:, 1], return_counts=True)
    return int(np.sum(counts > 1))


def _orient_or_keep(F: np.ndarray, flipped: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Keep pymeshlab's coherent orientation only where it is one.

    On a non-orientable mesh (the bundled camel, after its non-manifold faces are removed, is one)
    the filter's propagation leaves a seam wherever it happens to close, and can reverse a large
    region: measured on the camel, 3311 faces flipped and 171 clashing edges, against 4 clashing
    edges as given. Then the input's own orientation is kept.
    """
    as_given = F.copy()
    as_given[flipped] = as_given[flipped][:, [0, 2, 1]]
    after, before = _orientation_clashes(F), _orientation_clashes(as_given)
    info = {
        "orientation_clashes_before": before,
        "orientation_clashes_after": after,
        "orientable": after == 0,
    }
    if after > 0 and before <= after:
        info["orientation_clashes_after"] = before
        return as_given, np.zeros_like(flipped), info
    return F, flipped, info


def _filter_row(name: str, before: tuple[int, int], after: tuple[int, int], **out) -> dict:
    """One row of the cleaning report: a filter and the vertex / face counts around it."""
    return {
        "filter": name,
        "vertices_before": before[0],
        "vertices_after": after[0],
        "faces_before": before[1],
        "faces_after": after[1],
        **out,
    }


def _run_clean_filters(V: np.ndarray, F: np.ndarray, degenerate: bool, steps) -> tuple[Any, list[dict]]:
    """Drop degenerate faces (numpy), then run the pymeshlab ``steps`` on the tagged mesh.

    Returns the MeshSet after the last filter and the report's per-filter rows.
    """
    n0, m0 = V.shape[0], F.shape[0]
    filters = []
    keep = ~geo.degenerate_faces(V, F) if degenerate else np.ones(m0, bool)
    if degenerate:
        filters.append(_filter_row("remove_degenerate_faces", (n0, m0), (n0, int(keep.sum()))))
        if not keep.any():
            raise InputError(
                f"nothing is left of the mesh: all its {m0} faces are degenerate (almost zero area)"
            )
    ms = _meshset(V, F[keep], np.arange(1, n0 + 1), np.flatnonzero(keep) + 1)
    for name, kw in steps:
        before = _counts(ms)
        out = _apply(ms, name, **kw)
        after = _counts(ms)
        filters.append(_filter_row(name, before, after, **out))
        if after[1] == 0:
            raise InputError(f"nothing is left of the mesh after {name} (it had {m0} faces)")
    return ms, filters


def _read_tagged(ms, V: np.ndarray, n0: int, m0: int):
    """The cleaned mesh and its vertex and face maps, read back from the tags; positions checked."""
    Vc, Fc = _read(ms)
    m = ms.current_mesh()
    vertex_map = _tags(m.vertex_scalar_array(), n0, "vertex")
    face_map = _tags(m.face_scalar_array(), m0, "face")
    if (vertex_map < 0).any():
        raise RuntimeError("a pymeshlab filter created a vertex; the vertex map cannot hold it")
    if not np.array_equal(Vc.view(np.int64), V[vertex_map].view(np.int64)):
        raise RuntimeError("pymeshlab moved a vertex: cleaned positions differ from the original ones")
    return Vc, Fc, vertex_map, face_map


def _clean_report(filters, vertex_map, face_map, o2c, flipped, orientation: dict, n0: int, m0: int) -> dict:
    """The JSON-ready report of :func:`clean_mesh`: per-filter rows and what happened to vertices and faces."""
    n_copies = np.bincount(vertex_map, minlength=n0)
    merged = (n_copies == 0) & (o2c >= 0)
    return {
        "filters": filters,
        "merged_vertices": int(merged.sum()),
        "split_vertices": int(np.sum(n_copies > 1)),
        "removed_vertices": int(np.sum(o2c < 0)),
        "removed_faces": int(m0 - np.unique(face_map[face_map >= 0]).size),
        "added_faces": int(np.sum(face_map < 0)),
        "flipped_faces": int(flipped.sum()),
        **orientation,
    }


def clean_mesh(
    V,
    F,
    *,
    close_holes: int | None = None,
    orient: bool = True,
    repair_nonmanifold: bool = True,
    degenerate: bool = True,
    min_component_faces: int | None = None,
) -> CleanResult:
    """Clean a triangle mesh with MeshLab's filters, keeping track of where every vertex and face came from.

    Parameters
    ----------
    V : (n, 3) array_like of float
        Vertex positions.
    F : (m, 3) array_like of int
        Triangles.
    close_holes : int, optional
        Close holes whose boundary has at most this many edges (``meshing_close_holes`` with
        ``maxholesize = close_holes + 1``: pymeshlab's bound is exclusive; no new vertices). Default:
        leave holes open (the paper's horse has a 3-edge and a 16-edge hole of its own).
    orient : bool
        Orient the faces coherently (``meshing_re_orient_faces_coherently``); per connected component
        the orientation of the majority of the input faces is kept. A mesh that cannot be oriented
        coherently (non-orientable) keeps the input's orientation (the report says so).
    repair_nonmanifold : bool
        Remove faces on non-manifold edges (the smallest ones, until two are left per edge) and split
        non-manifold vertices (the copies stay at the same position).
    degenerate : bool
        Also remove the faces that :func:`deftransfer.geometry.degenerate_faces` flags (almost zero
        area: needles and caps as well as exact zeros), which the correspondence solve refuses. With
        False only faces of exactly zero area go (``meshing_remove_null_faces``).
    min_component_faces : int, optional
        Remove connected components of fewer faces than this
        (``meshing_remove_connected_component_by_face_number``), e.g. floating debris without a marker.

    Returns
    -------
    CleanResult
        The cleaned mesh, the vertex and face maps and a per-filter report. ``V`` and ``F`` are not
        modified.

    Raises
    ------
    InputError
        If ``V``, ``F`` is not a valid mesh, ``close_holes`` is not an integer ≥ 3, the mesh cannot be
        oriented (non-manifold and ``repair_nonmanifold=False``) or nothing is left after cleaning.

    Notes
    -----
    First, with ``degenerate=True``, the faces with ``|e1 × e2| ≤ 10⁻⁸ · (longest edge)²`` are dropped
    (numpy, before pymeshlab: the filters never move a vertex, so whether a face is degenerate does
    not depend on when it is tested). Then the filters, in order (pymeshlab names):
    ``meshing_remove_duplicate_vertices`` (vertices at exactly the
    same position are merged into one; faces that become degenerate go too),
    ``meshing_remove_duplicate_faces`` (same three vertices, in any order),
    ``meshing_remove_null_faces`` (area exactly 0), ``meshing_repair_non_manifold_edges`` (method
    "Remove Faces"), ``meshing_repair_non_manifold_vertices`` (``vertdispratio=0``),
    ``meshing_remove_unreferenced_vertices``, then optionally
    ``meshing_remove_connected_component_by_face_number``, ``meshing_close_holes`` and
    ``meshing_re_orient_faces_coherently``.

    The vertex map is carried through the filters as the vertex quality (a float64 per vertex, which
    holds every integer below 2⁵³ exactly): vertex i enters with the tag i + 1, and every filter here
    either keeps, deletes or (the non-manifold vertex repair) copies a vertex with its quality, so the
    tags read back give the map. Faces are tagged the same way; a hole-closing face carries tag 0 (→ -1).
    Both are checked on the way out: each cleaned vertex's position is bit-identical to its original's,
    and each kept face has its original's vertices.

    Kept faces come back in their input order and corner order (``meshing_remove_duplicate_faces``
    may keep a later copy; it is relabelled as the first one), so cleaning is idempotent and a mesh
    that only needed merging comes back as the very same arrays. pymeshlab orients each component
    like its first face; the majority of the input's faces decides here instead, and on a
    non-orientable mesh (the filter then leaves clashing edges) the input's orientation is kept.

    A fin (an extra triangle hanging on an edge that already has two) is repaired by removing the
    smallest faces on that edge; a fin larger than its neighbours therefore costs a neighbour instead,
    and leaves a hole next to a flap. With ``degenerate=False``, near-degenerate faces of non-zero
    area are left in place (the transfer leaves them out of its energy; the correspondence refuses
    them).

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0]])  # vertex 4 = vertex 1
    >>> F = np.array([[0, 2, 1], [0, 4, 3], [0, 3, 2], [1, 2, 3]])
    >>> c = clean_mesh(V, F)
    >>> c.V.shape, c.vertex_map.tolist(), c.original_to_clean.tolist()
    ((4, 3), [0, 1, 2, 3], [0, 1, 2, 3, 1])
    >>> c.F.tolist()  # face 1 now uses vertex 1, the kept copy
    [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]
    """
    t0 = time.perf_counter()
    V, F = as_mesh(V, F, "mesh")
    if close_holes is not None and (not _is_whole(close_holes) or close_holes < 3):
        raise InputError(
            f"close_holes should be the largest hole to close, in boundary edges (an integer ≥ 3), got {close_holes!r}"
        )
    if close_holes is not None and close_holes > _INT32_MAX - 1:
        raise InputError(
            f"close_holes should be at most {_INT32_MAX - 1} (pymeshlab's limit), got {close_holes!r}"
        )
    if min_component_faces is not None and (not _is_whole(min_component_faces) or min_component_faces < 1):
        raise InputError(f"min_component_faces should be a whole number ≥ 1, got {min_component_faces!r}")
    if min_component_faces is not None and min_component_faces > _INT32_MAX:
        raise InputError(
            f"min_component_faces should be at most {_INT32_MAX} (pymeshlab's limit), got {min_component_faces!r}"
        )
    n0, m0 = V.shape[0], F.shape[0]
    steps = _clean_steps(close_holes, orient, repair_nonmanifold, min_component_faces)
    ms, filters = _run_clean_filters(V, F, degenerate, steps)
    Vc, Fc, vertex_map, face_map = _read_tagged(ms, V, n0, m0)
    rep = _representatives(V)
    face_map = _first_duplicates(face_map, F, rep)
    Fc, face_map, flipped = _restore_faces(Fc, face_map, vertex_map, F, rep)
    orientation: dict = {}
    if orient:
        Fc, flipped = _keep_majority_orientation(Fc, Vc.shape[0], face_map, flipped)
        Fc, flipped, orientation = _orient_or_keep(Fc, flipped)
    # Kept faces in the input's order, new (hole) faces last in pymeshlab's order.
    order = np.argsort(np.where(face_map >= 0, face_map, F.shape[0]), kind="stable")
    Fc, face_map, flipped = Fc[order], face_map[order], flipped[order]
    o2c = _original_to_clean(V, Vc, vertex_map)
    report = _clean_report(filters, vertex_map, face_map, o2c, flipped, orientation, n0, m0)
    return CleanResult(
        V=Vc,
        F=np.ascontiguousarray(Fc),
        vertex_map=vertex_map,
        face_map=face_map,
        original_to_clean=o2c,
        report=report,
        n_vertices_before=n0,
        n_faces_before=m0,
        time_s=time.perf_counter() - t0,
    )


def remap_markers(
    markers, source: CleanResult | None = None, target: CleanResult | None = None
) -> np.ndarray:
    """Markers on the original meshes → markers on the cleaned meshes.

    Parameters
    ----------
    markers : (l, 2) array_like of int
        (source vertex, target vertex) pairs on the original meshes.
    source, target : CleanResult, optional
        The cleaning of the source / target mesh (None: that side was not cleaned).

    Returns
    -------
    (l, 2) int64
        The same markers on the cleaned meshes, through ``original_to_clean``: a marker on a merged
        duplicate lands on the kept copy (the same position), a marker on a split vertex on its first
        copy.

    Raises
    ------
    InputError
        If a marker is out of range, refers to a vertex that cleaning removed, or two markers land on
        the same cleaned vertex (they were on copies of one vertex).
    """
    n_s = source.n_vertices_before if source is not None else None
    n_t = target.n_vertices_before if target is not None else None
    M = validate_markers(markers, n_s, n_t)
    out = M.copy()
    for col, role, c in ((0, "source", source), (1, "target", target)):
        if c is None:
            continue
        new = c.original_to_clean[M[:, col]]
        bad = np.flatnonzero(new < 0)
        if bad.size:
            r = int(bad[0])
            raise InputError(
                f"marker {r} refers to {role} vertex {int(M[r, col])}, which cleaning removed (it was "
                f"unreferenced or only on removed faces); {bad.size} marker(s) affected"
            )
        _, first, counts = np.unique(new, return_index=True, return_counts=True)
        if (counts > 1).any():
            v = np.flatnonzero(counts > 1)[0]
            rows = np.flatnonzero(new == new[first[v]])[:2]
            raise InputError(
                f"markers {int(rows[0])} and {int(rows[1])} refer to {role} vertices {int(M[rows[0], col])} and "
                f"{int(M[rows[1], col])}, which are copies of one vertex (merged by cleaning)"
            )
        out[:, col] = new
    return out


@dataclass(frozen=True, eq=False)
class RemeshResult:
    """The result of :func:`remesh`.

    Attributes
    ----------
    V, F : (n, 3) float64, (m, 3) int64
        The resampled mesh (cleaned: manifold and coherently oriented).
    method : str
        ``"isotropic"`` or ``"decimate"``.
    edge_length : float
        The requested edge length ÷ the input's bounding-box diagonal.
    mean_edge_length : float
        The resulting mean edge length ÷ the input's bounding-box diagonal.
    n_vertices_before, n_faces_before : int
        Size of the input.
    time_s : float
        Wall time, cleaning included.
    clean_before : CleanResult or None
        The cleaning of the input (isotropic remeshing keeps non-manifold configurations).
    """

    V: np.ndarray
    F: np.ndarray
    method: str
    edge_length: float
    mean_edge_length: float
    n_vertices_before: int
    n_faces_before: int
    time_s: float
    clean_before: CleanResult | None = None

    def stats(self) -> dict:
        """A JSON-ready summary."""
        return {
            "method": self.method,
            "edge_length": self.edge_length,
            "mean_edge_length": self.mean_edge_length,
            "vertices_before": self.n_vertices_before,
            "faces_before": self.n_faces_before,
            "vertices_after": int(self.V.shape[0]),
            "faces_after": int(self.F.shape[0]),
            "time_s": self.time_s,
        }


def _check_edge_length(edge_length) -> float:
    try:
        e = float(edge_length)
    except (TypeError, ValueError):
        raise InputError(f"edge_length should be a number, got {edge_length!r}") from None
    if not (np.isfinite(e) and 0 < e <= 0.5):
        raise InputError(
            f"edge_length should be a fraction of the bounding-box diagonal in (0, 0.5] (e.g. 0.01), got {edge_length!r}"
        )
    return e


def _mean_edge(V: np.ndarray, F: np.ndarray) -> float:
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    E = np.unique(E, axis=0)
    return float(np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1).mean())


#: Isotropic remeshing refuses edge lengths below this fraction of the mesh's mean edge (a 4× finer
#: edge already means about 16× the triangles; a typo such as 1e-300 would never finish).
MIN_REFINEMENT_EDGE = 0.25


def _check_refinement(V: np.ndarray, F: np.ndarray, L: float, diag: float) -> None:
    """Refuse an isotropic target edge length L far below the mesh's own mean edge."""
    mean = _mean_edge(V, F)
    if L < MIN_REFINEMENT_EDGE * mean:
        with np.errstate(over="ignore", divide="ignore"):
            est = F.shape[0] * np.square(np.float64(mean) / np.float64(L))
        raise InputError(
            f"edge_length {L / diag:.3g} is below {MIN_REFINEMENT_EDGE:g} of the mesh's mean edge "
            f"({mean / diag:.3g} of the diagonal): remeshing would make about {est:.3g} triangles instead of "
            f"{F.shape[0]}; "
            f"use at least {MIN_REFINEMENT_EDGE * mean / diag:.3g}"
        )


def _resample(Vi, Fi, L: float, dmax: float, method: str, iterations: int, feature_angle: float):
    """The pymeshlab resampling itself (isotropic remeshing or quadric decimation to edge length L)."""
    pml = _pymeshlab()
    ms = _meshset(Vi, Fi)
    if method == "isotropic":
        _apply(
            ms,
            "meshing_isotropic_explicit_remeshing",
            iterations=iterations,
            targetlen=pml.PureValue(L),
            featuredeg=feature_angle,
            checksurfdist=True,
            maxsurfdist=pml.PureValue(dmax),
        )
    else:
        area = 0.5 * float(geo.double_areas(Vi, Fi).sum())
        target = max(4, int(round(area / (np.sqrt(3.0) / 4.0 * L * L))))
        if target < Fi.shape[0]:
            _apply(
                ms,
                "meshing_decimation_quadric_edge_collapse",
                targetfacenum=target,
                qualitythr=0.3,
                preserveboundary=True,
                preservenormal=True,
                preservetopology=True,
                optimalplacement=True,
                planarquadric=True,
                autoclean=True,
            )
    return _read(ms)


def _child_main(conn, fn, args) -> None:
    """Run ``fn(*args)`` in the child process; send ``("ok", result)`` or ``("error", exception)``."""
    try:
        conn.send(("ok", fn(*args)))
    except BaseException as exc:  # the parent re-raises it
        conn.send(("error", exc))
    finally:
        conn.close()


def _interruptible(fn, *args):
    """``fn(*args)`` in a forked child process, so that Ctrl-C and SIGTERM end it at once.

    A native call (a pymeshlab filter) does not return to the interpreter until it is done, so a
    signal would wait for it; here the parent waits in short polls, and on KeyboardInterrupt (the
    CLI raises it for SIGTERM as well) kills the child and re-raises. The result comes back through
    a pipe from the child this process forked, never from a file.
    """
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(child, fn, args), daemon=True)
    proc.start()
    child.close()
    try:
        while not parent.poll(0.1):
            if not proc.is_alive() and not parent.poll(0):
                raise RuntimeError(
                    f"the resampling process ended without a result (exit code {proc.exitcode})"
                )
        status, value = parent.recv()
    except BaseException:
        proc.kill()
        raise
    finally:
        proc.join(1.0)
        parent.close()
    if status == "error":
        raise value
    return value


def remesh(
    V,
    F,
    *,
    edge_length: float,
    iterations: int = 10,
    method: str = "isotropic",
    feature_angle: float = 30.0,
    max_surface_distance: float | None = None,
    clean: bool = True,
) -> RemeshResult:
    """Resample a mesh to a target edge length, for the correspondence.

    Parameters
    ----------
    V, F : (n, 3) float, (m, 3) int
        The mesh.
    edge_length : float
        Target edge length as a fraction of the mesh's bounding-box diagonal (e.g. 0.01).
    iterations : int
        Iterations of the isotropic remeshing (split, collapse, flip, smooth, reproject).
    method : {"isotropic", "decimate"}
        ``"isotropic"``: ``meshing_isotropic_explicit_remeshing`` with ``targetlen`` the absolute edge
        length; ``"decimate"``:
        ``meshing_decimation_quadric_edge_collapse`` down to the face count of an equilateral mesh
        with that edge length (boundary, normals and topology preserved); a mesh that is coarser
        already is left as it is.
    feature_angle : float
        Edges with a dihedral angle above this (degrees) are kept as features (isotropic only).
    max_surface_distance : float, optional
        Isotropic only: an edge operation that would move the surface farther than this from the
        input (``checksurfdist`` / ``maxsurfdist``, a fraction of the diagonal) is not done. Default
        ``edge_length / 4`` (on the paper's camel at 0.01 the input's vertices then lie within 0.0034 of
        the diagonal from the result, against 0.011 with ``edge_length``, at the same cost).
    clean : bool
        Clean the input first (:func:`clean_mesh` with its defaults). The result is always cleaned:
        remeshing can pinch non-manifold vertices (measured on the paper's camel).

    Returns
    -------
    RemeshResult

    Raises
    ------
    InputError
        If the mesh is invalid, ``edge_length`` is not in (0, 0.5], ``method`` is unknown or
        ``iterations`` < 1.

    Notes
    -----
    pymeshlab's ``PercentageValue`` is also relative to the bounding-box diagonal; an absolute
    ``PureValue`` is passed so that the length is the one documented here whatever pymeshlab does.
    The decimation target is ``round(A / (√3/4 · ℓ²))`` faces for surface area ``A`` and edge length ℓ.
    Remeshed vertices are new: there is no vertex map; :func:`carry_pairs_back` relates the meshes
    geometrically.

    Examples
    --------
    >>> import numpy as np
    >>> t = np.linspace(0, 1, 11)
    >>> X, Y = np.meshgrid(t, t)
    >>> V = np.c_[X.ravel(), Y.ravel(), np.zeros(121)]
    >>> q = (np.arange(10)[:, None] * 11 + np.arange(10)).ravel()
    >>> F = np.r_[np.c_[q, q + 1, q + 12], np.c_[q, q + 12, q + 11]]
    >>> r = remesh(V, F, edge_length=0.2, method="decimate")
    >>> r.F.shape[0] < F.shape[0], r.V.shape[1]
    (True, 3)
    """
    t0 = time.perf_counter()
    if method not in REMESH_METHODS:
        raise InputError(f"method should be one of {REMESH_METHODS}, got {method!r}")
    if not _is_whole(iterations) or iterations < 1:
        raise InputError(f"iterations should be a whole number ≥ 1, got {iterations!r}")
    e = _check_edge_length(edge_length)
    dmax = e / 4 if max_surface_distance is None else _check_edge_length(max_surface_distance)
    V, F = as_mesh(V, F, "mesh")
    diag = geo.bounding_box_diagonal(V)
    if not diag > 0:
        raise InputError("the mesh has no extent (all its vertices coincide): cannot remesh it")
    c0 = clean_mesh(V, F) if clean else None
    Vi, Fi = (c0.V, c0.F) if c0 is not None else (V, F)
    L = e * diag
    if method == "isotropic":
        _check_refinement(Vi, Fi, L, diag)
    Vr, Fr = _interruptible(_resample, Vi, Fi, L, dmax * diag, method, int(iterations), float(feature_angle))
    c1 = clean_mesh(Vr, Fr)
    return RemeshResult(
        V=c1.V,
        F=c1.F,
        method=method,
        edge_length=e,
        mean_edge_length=_mean_edge(c1.V, c1.F) / diag,
        n_vertices_before=int(V.shape[0]),
        n_faces_before=int(F.shape[0]),
        time_s=time.perf_counter() - t0,
        clean_before=c0,
    )


# ----------------------------------------------------------------------------------------------------
# carrying a correspondence between two triangulations of the same surfaces
# ----------------------------------------------------------------------------------------------------


def _hop(V_from, F_from, V_to, F_to, radius: float, candidates: int) -> np.ndarray:
    """For every triangle of (V_from, F_from) its nearest compatible triangle of (V_to, F_to), -1 if none."""
    cf, ct = V_from[F_from].mean(axis=1), V_to[F_to].mean(axis=1)
    found, j = geo.nearest_compatible_faces(
        cf, geo.face_normals(V_from, F_from), cKDTree(ct), geo.face_normals(V_to, F_to), radius, candidates
    )
    return np.where(found, j, -1)


def _expand(key_of_query: np.ndarray, table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All (query, value) with (key_of_query[query], value) a row of ``table`` (k, 2); key -1 matches none."""
    order = np.argsort(table[:, 0], kind="stable")
    T = table[order]
    q = np.flatnonzero(key_of_query >= 0)
    keys = key_of_query[q]
    lo = np.searchsorted(T[:, 0], keys, "left")
    cnt = np.searchsorted(T[:, 0], keys, "right") - lo
    qq = np.repeat(q, cnt)
    offs = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    return qq, T[np.repeat(lo, cnt) + offs, 1]


def carry_pairs_back(
    pairs,
    V_src,
    F_src,
    V_src_r,
    F_src_r,
    V_tgt,
    F_tgt,
    V_tgt_r,
    F_tgt_r,
    *,
    threshold: float = 0.05,
    candidates: int = 64,
) -> tuple[np.ndarray, float, float]:
    """Carry a triangle correspondence between resampled meshes back to the original meshes.

    Parameters
    ----------
    pairs : (k, 2) int
        (resampled source face, resampled target face) pairs.
    V_src, F_src, V_tgt, F_tgt : arrays
        The original source and target meshes.
    V_src_r, F_src_r, V_tgt_r, F_tgt_r : arrays
        Their resampled copies (the same surfaces, other triangles).
    threshold : float
        Largest centroid distance of one hop between a mesh and its resampled copy, as a fraction of
        that mesh's bounding-box diagonal.
    candidates : int
        Nearest centroids examined for a compatible triangle.

    Returns
    -------
    pairs : (k', 2) int64
        Unique, sorted (original source face, original target face) pairs.
    coverage_source, coverage_target : float
        Share of the original source / target triangles in at least one pair.

    Notes
    -----
    A hop takes a triangle to the triangle of the other triangulation with the nearest centroid among
    those whose normal is within 90° of its own (:func:`~deftransfer.geometry.nearest_compatible_faces`).
    From the source side, original source triangle s hops to resampled source triangle r(s); each
    resampled target triangle matched with r(s) hops to an original target triangle t, giving (s, t).
    From the target side, original target triangle t hops to r(t); each resampled source triangle
    matched with r(t) hops to an original source triangle s, giving (s, t). The union, without
    duplicates, is the result, so that every original triangle on either side whose hop succeeds is
    covered.
    """
    V_src, F_src = as_mesh(V_src, F_src, "source")
    V_tgt, F_tgt = as_mesh(V_tgt, F_tgt, "target")
    V_src_r, F_src_r = as_mesh(V_src_r, F_src_r, "resampled source")
    V_tgt_r, F_tgt_r = as_mesh(V_tgt_r, F_tgt_r, "resampled target")
    P = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    rs = threshold * geo.bounding_box_diagonal(V_src)
    rt = threshold * geo.bounding_box_diagonal(V_tgt)
    s_to_r = _hop(V_src, F_src, V_src_r, F_src_r, rs, candidates)  # original src → resampled src
    rt_to_t = _hop(V_tgt_r, F_tgt_r, V_tgt, F_tgt, rt, candidates)  # resampled tgt → original tgt
    t_to_r = _hop(V_tgt, F_tgt, V_tgt_r, F_tgt_r, rt, candidates)  # original tgt → resampled tgt
    rs_to_s = _hop(V_src_r, F_src_r, V_src, F_src, rs, candidates)  # resampled src → original src
    s_a, rt_a = _expand(s_to_r, P)
    t_a = rt_to_t[rt_a]
    t_b, rs_b = _expand(t_to_r, P[:, ::-1])
    s_b = rs_to_s[rs_b]
    out = np.r_[np.c_[s_a, t_a], np.c_[s_b, t_b]]
    out = out[(out >= 0).all(axis=1)]
    out = geo.unique_pairs(out, F_tgt.shape[0])
    return (out, *geo.pair_coverage(out, F_src.shape[0], F_tgt.shape[0]))


def snap_markers(V: np.ndarray, idx: np.ndarray, V_r: np.ndarray, role: str) -> tuple[np.ndarray, float]:
    """Move marker vertices onto a resampled copy of their mesh.

    Parameters
    ----------
    V : (n, 3) float64
        The mesh the markers are on.
    idx : (l,) int64
        Marker vertices of V.
    V_r : (n_r, 3) float64
        Vertices of the resampled copy.
    role : str
        "source" or "target", for the error message.

    Returns
    -------
    idx_r : (l,) int64
        The nearest vertex of the copy to each marker vertex.
    shift : float
        The largest distance a marker moved, ÷ the bounding-box diagonal of V.

    Raises
    ------
    InputError
        Two markers land on one vertex of the copy.
    """
    d, j = cKDTree(V_r).query(V[idx])
    _, first, counts = np.unique(j, return_index=True, return_counts=True)
    if (counts > 1).any():
        v = int(j[first[np.flatnonzero(counts > 1)[0]]])
        rows = np.flatnonzero(j == v)[:2]
        raise InputError(
            f"markers {int(rows[0])} and {int(rows[1])} (on {role} vertices {int(idx[rows[0]])} and "
            f"{int(idx[rows[1]])}) both land on resampled {role} vertex {v}: use a smaller edge length"
        )
    return j.astype(np.int64), float(d.max() / geo.bounding_box_diagonal(V))
