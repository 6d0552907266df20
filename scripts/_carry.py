"""Shared by the validation scripts that build meshes of their own: poses carried onto another surface.

Not a script itself (``python scripts/NAME.py`` finds it beside the script).

A mesh resampled from a rest surface (decimated, remeshed, cropped) has no poses of its own; each of
its vertices is given the closest point of the rest surface, as a triangle and barycentric
coordinates there, and every pose of the original surface is evaluated at those coordinates. Where
the original poses are the ground truth, the carried ones are too, up to the resampling.
"""

from __future__ import annotations

import numpy as np


def closest_barycentrics(V: np.ndarray, F: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The closest point of each P on the surface (V, F): its triangle (k,) and barycentric coordinates
    (k, 3) there (libigl's AABB and ``barycentric_coordinates``)."""
    import igl

    _, face, C = igl.point_mesh_squared_distance(np.ascontiguousarray(P, np.float64), V, F)
    A, B, Cc = (np.ascontiguousarray(V[F[face, k]]) for k in range(3))
    L = igl.barycentric_coordinates(np.ascontiguousarray(C), A, B, Cc)
    return face.astype(np.int64), np.clip(L, 0.0, 1.0) / np.clip(L, 0.0, 1.0).sum(axis=1, keepdims=True)


def carry(X: np.ndarray, F: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Poses X (T, n, 3) of the surface with triangles F, evaluated at ``(face, bary)``: (T, k, 3)."""
    corners = X[:, F[face]]  # (T, k, 3 corners, 3)
    return np.einsum("tkcd,kc->tkd", corners, bary)
