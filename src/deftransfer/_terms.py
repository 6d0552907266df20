"""The transfer's per-region terms: weights, rest masks, rigid parts, the stabilisation of source
poses, positional constraints and the robust source gradients (see
:class:`~deftransfer.options.Regions` and :class:`~deftransfer.options.TransferOptions`)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import _robust as rb
from . import geometry as geo
from ._checks import InputError


class RegionTerms(NamedTuple):
    """The region inputs checked against the meshes (:func:`region_terms`)."""

    face_weights: np.ndarray | None  # (m_t,) with the rigid parts' faces weighted up, or None
    rest_vertices: np.ndarray | None  # sorted unique target vertices, or None
    rigid_faces: list  # per rigid part, its faces
    stabilize: np.ndarray | None  # source vertices the rigid motion is fitted on, or None
    pins: np.ndarray  # sorted unique target vertices held by positional constraints


def region_terms(regions, F_tgt, n_s: int, n_t: int) -> RegionTerms:
    """Check :class:`~deftransfer.options.Regions` (arrays only) against the meshes."""
    files = regions.files()
    if files:
        name, path = next(iter(files.items()))
        raise InputError(
            f"regions.{name} is a file ({path}): read the region files with deftransfer.io.read_regions first"
        )
    weights = check_weights(regions.weights, n_t, F_tgt)
    rest = check_indices(regions.rest_mask, n_t, "regions.rest_mask")
    rigid, weights = rigid_faces(regions.rigid_masks, F_tgt, n_t, weights)
    pins = check_indices(regions.pin, n_t, "regions.pin")
    return RegionTerms(
        weights,
        rest,
        rigid,
        check_stabilize(regions.stabilize, n_s),
        np.zeros(0, np.int64) if pins is None else pins,
    )


#: Weight of the terms of a rigid part's triangles, relative to the others.
RIGID_WEIGHT = 1e4


def rigid_faces(rigid_parts, F_tgt, n_t, face_weights):
    """Per rigid part (a list of target vertex index arrays), its faces: those with all three
    vertices in the part; and the face weights with those faces' multiplied by ``RIGID_WEIGHT``."""
    if rigid_parts is None or len(rigid_parts) == 0:
        return [], face_weights
    w = np.ones(F_tgt.shape[0]) if face_weights is None else face_weights.copy()
    out = []
    for k, part in enumerate(rigid_parts):
        idx = check_indices(part, n_t, f"regions.rigid_masks[{k}]")
        inside = np.zeros(n_t, bool)
        inside[idx] = True
        faces = np.flatnonzero(inside[F_tgt].all(axis=1))
        if faces.size == 0:
            raise InputError(f"regions.rigid_masks[{k}]: no target triangle has all three vertices in it")
        w[faces] *= RIGID_WEIGHT
        out.append(faces)
    return out, w


class RigidSetup(NamedTuple):
    """Per rigid part: the rows of its pairs in the energy and their source faces (m_s for the
    identity); the source's rest frames; and which pairs belong to some part."""

    parts: list
    n_s: int
    F: np.ndarray
    Vinv: np.ndarray
    in_part: np.ndarray


def rigid_setup(V_src, F_src, Vinv_src, pairs, rigid_faces):
    if not rigid_faces:
        return None
    in_part = np.zeros(pairs.shape[0], bool)
    parts = []
    for faces in rigid_faces:
        rows = np.flatnonzero(np.isin(pairs[:, 1], faces))
        in_part[rows] = True
        parts.append((rows, pairs[rows, 0]))
    return RigidSetup(parts, V_src.shape[0], F_src, Vinv_src, in_part)


def rigid_correction(rs: RigidSetup, XE, AtW, R) -> None:
    """Add to R the change of the right-hand side when every pair of a rigid part targets the part's
    common rotation: per pose, the polar rotation of the mean of the targets its pairs would
    otherwise have (source gradients, the identity for identity pairs)."""
    T = XE.shape[2]
    m_s = rs.F.shape[0]
    for rows, ps in rs.parts:
        real = ps < m_s
        S = np.tile(np.eye(3), (T, rows.size, 1, 1))
        f = ps[real]
        if f.size:
            tt = np.repeat(np.arange(T), f.size)
            Fr = rb._frames(XE, rs.n_s, rs.F, np.tile(f, T), tt)
            S[:, real] = (Fr @ rs.Vinv[np.tile(f, T)]).reshape(T, f.size, 3, 3)
        Rot, _ = geo.polar_decomposition(S.mean(axis=1))  # (T, 3, 3)
        cols = (3 * rows[:, None] + np.arange(3)).ravel()
        A = AtW[:, cols]
        for t in range(T):
            D = (Rot[t][None] - S[t]).transpose(0, 2, 1).reshape(-1, 3)
            R[:, t::T] += A @ D


def check_stabilize(stabilize, n_s):
    """``stabilize`` as the source vertex indices to fit on, or None."""
    if stabilize is None or stabilize is False:
        return None
    if isinstance(stabilize, str):
        if stabilize != "all":
            raise InputError(f"regions.stabilize should be 'all' or vertex indices, got {stabilize!r}")
        return np.arange(n_s)
    idx = check_indices(stabilize, n_s, "regions.stabilize")
    if idx.size < 3:
        raise InputError(f"regions.stabilize needs at least 3 vertices to fit a rotation, got {idx.size}")
    return idx


def stabilized(X, V, idx):
    """Poses X (T, n, 3) with each one's best rigid motion onto V over the vertices idx removed:
    ``x ↦ (x − c_x) R + c_V`` with R from the SVD of the cross-covariance (Kabsch, no reflection)."""
    cV = V[idx].mean(axis=0)
    out = np.empty_like(X)
    for t, x in enumerate(X):
        cx = x[idx].mean(axis=0)
        U, _, Wt = np.linalg.svd((x[idx] - cx).T @ (V[idx] - cV))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Wt))])
        out[t] = (x - cx) @ (U @ D @ Wt) + cV
    return out


def check_in_energy(vertices, label, name: str) -> None:
    """Rest-mask and pinned vertices must be in the energy (on a usable target triangle)."""
    if vertices is not None and np.any(label[vertices] < 0):
        bad = int(vertices[label[vertices] < 0][0])
        raise InputError(f"{name}: vertex {bad} lies on no usable target triangle")


def check_weights(w, n_t, F_tgt):
    """The weights as (m_t,) float64 per face (a per-vertex map averaged onto the faces), or None."""
    if w is None:
        return None
    try:
        w = np.asarray(w, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"regions.weights should be numbers, got {type(w).__name__}") from None
    m_t = F_tgt.shape[0]
    if w.ndim != 1 or w.size not in (n_t, m_t):
        raise InputError(
            f"regions.weights should have shape ({m_t},) per face or ({n_t},) per vertex, got {w.shape}"
        )
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise InputError("regions.weights should be finite and > 0 (hold a region at rest with a rest mask)")
    if w.size == n_t and n_t != m_t:
        w = w[F_tgt].mean(axis=1)
    return w


def check_indices(idx, n, name):
    """A set of vertex indices as a sorted unique (r,) int64 array, or None."""
    if idx is None:
        return None
    idx = np.asarray(idx)
    if idx.ndim != 1 or not (idx.size == 0 or np.issubdtype(idx.dtype, np.integer)):
        raise InputError(f"{name} should be a 1-D integer array, got shape {idx.shape}, dtype {idx.dtype}")
    idx = idx.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise InputError(f"{name}: index {int(idx[(idx < 0) | (idx >= n)][0])} out of range [0, {n})")
    return np.unique(idx)


class RobustSetup(NamedTuple):
    """What the robust gradients need, set up once: source faces, rest frames and areas, the
    neighbour table (built on first use), the thresholds."""

    n_s: int
    F: np.ndarray
    Vinv: np.ndarray
    da0: np.ndarray
    nb: rb.LazyRings
    params: rb.RobustParams
    border: tuple  # (band faces, face adjacency) of the border-patch rule; the band may be empty
    spikes: rb.LazySpikes


def robust_setup(V_src, F_src, deg_s, Vinv_src, params) -> RobustSetup:
    da0 = geo.double_areas(V_src, F_src)
    da0 = np.where(deg_s, np.nan, da0)  # a degenerate rest face is never a candidate (it is left out)
    nb = rb.LazyRings(F_src, V_src.shape[0])  # built when a pose first has a candidate face
    params = params or rb.RobustParams()
    band = rb.border_band(V_src, F_src, params)
    adj = geo.face_adjacency(F_src, V_src.shape[0]) if band.size else np.zeros((0, 2), np.int64)
    spikes = rb.LazySpikes(V_src, F_src)  # built when a pose first has a candidate face
    return RobustSetup(V_src.shape[0], F_src, Vinv_src, da0, nb, params, (band, adj), spikes)


def robust_correction(setup: RobustSetup, XE, pairs, AtW, R, skip=None, ratio=None) -> np.ndarray:
    """Add to R (free rows, columns c·T + t) the change of the right-hand side when each pose's
    flagged source gradients S are replaced by R' (:func:`_robust.robust_poses`): ``AᵀW Δc`` with
    ``Δc`` the rows of the pairs of the flagged faces, their blocks ``(R' − S)ᵀ``; pairs marked in
    ``skip`` (those of rigid parts, which get their own target) are left alone; ``ratio``: the
    area ratios of :meth:`DeformationTransfer._stacked`, if it has them; ``AtW()`` returns
    AᵀW on the free rows (CSC), called only for a pose with a flagged face. Returns the count per
    pose."""
    T = XE.shape[2]
    counts = np.zeros(T, np.int64)
    m_s = setup.F.shape[0]
    found = rb.robust_poses(
        XE,
        setup.n_s,
        setup.F,
        setup.Vinv,
        setup.da0,
        setup.nb,
        setup.params,
        setup.border,
        ratio,
        setup.spikes,
    )
    for t, hit in enumerate(found):
        if hit is None:
            continue
        faces, S, Rep = hit
        counts[t] = faces.size
        where = np.full(m_s + 1, -1, np.int64)
        where[faces] = np.arange(faces.size)
        sel = np.flatnonzero((where[pairs[:, 0]] >= 0) & (True if skip is None else ~skip))
        if sel.size == 0:
            continue
        rows = (3 * sel[:, None] + np.arange(3)).ravel()
        D = (Rep - S)[where[pairs[sel, 0]]]
        R[:, t::T] += AtW()[:, rows] @ D.transpose(0, 2, 1).reshape(-1, 3)
    return counts


def check_constraints(constraints, T: int, n_t: int, label: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positional constraints ``(idx, pos)`` as sorted indices (c,) and positions (T, c, 3)."""
    try:
        idx, pos = constraints
    except (TypeError, ValueError):
        raise InputError(
            "constraints should be a pair (vertex indices (c,), positions (c, 3) or (T, c, 3))"
        ) from None
    idx = np.asarray(idx)
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
        raise InputError(
            f"constraint indices should be a 1-D integer array, got shape {idx.shape}, dtype {idx.dtype}"
        )
    idx = idx.astype(np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n_t):
        raise InputError(f"constraint index out of range: the target has {n_t} vertices")
    if np.unique(idx).size != idx.size:
        raise InputError("constraint indices contain duplicates")
    if idx.size and np.any(label[idx] < 0):
        raise InputError(f"constrained vertex {int(idx[label[idx] < 0][0])} is not part of the energy")
    pos = np.asarray(pos, dtype=np.float64)
    if pos.shape == (idx.size, 3):
        pos = np.broadcast_to(pos, (T, idx.size, 3))
    if pos.shape != (T, idx.size, 3):
        raise InputError(
            f"constraint positions should have shape ({idx.size}, 3) or ({T}, {idx.size}, 3), got {pos.shape}"
        )
    if not np.all(np.isfinite(pos)):
        raise InputError("constraint positions contain NaN or Inf")
    order = np.argsort(idx)
    return idx[order], np.ascontiguousarray(pos[:, order])


def with_held(held: np.ndarray, V_tgt: np.ndarray, idx: np.ndarray, pos, T: int):
    """The constraints with the held vertices (at rest) added where not constrained already."""
    held = held[~np.isin(held, idx)]
    if held.size == 0:
        return idx, pos
    hp = np.broadcast_to(V_tgt[held], (T, held.size, 3))
    all_idx = np.r_[idx, held]
    all_pos = hp if pos is None else np.concatenate([pos, hp], axis=1)
    order = np.argsort(all_idx)
    return all_idx[order], np.ascontiguousarray(all_pos[:, order])
