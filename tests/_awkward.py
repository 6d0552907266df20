"""Deliberately awkward meshes for the tests: degenerate and near-degenerate triangles, non-manifold
edges, unreferenced vertices, several parts, holes. Made here from the icosphere, nothing read from disk."""

from __future__ import annotations

import numpy as np

from _meshes import icosphere


def with_fin(V, F):
    """A third triangle on the edge of face 0: the edge becomes non-manifold."""
    a, b, c = F[0]
    apex = 0.5 * (V[a] + V[b]) + 0.7 * (0.5 * (V[a] + V[b]) - V[c])
    return np.r_[V, [apex]], np.r_[F, [[b, a, len(V)]]]


def with_degenerate_faces(V, F):
    """Extra faces of zero area: one with a repeated corner, one through three collinear points
    (a new vertex at the midpoint of an edge), and two slivers on another edge, one well below
    :data:`geometry.DEGENERATE_TOL` (left out) and one above it (kept)."""
    a, b, c = F[0]
    n = len(V)
    mid = 0.5 * (V[a] + V[b])
    p, q, r = F[5]
    e = V[q] - V[p]
    up = np.cross(e, V[r] - V[p])
    up /= np.linalg.norm(up)
    L = np.linalg.norm(e)
    m2 = 0.5 * (V[p] + V[q])
    extra_V = [mid, m2 + 1e-12 * L * up, m2 + 1e-4 * L * up]
    extra_F = [[a, a, b], [a, b, n], [p, q, n + 1], [q, p, n + 2]]
    return np.r_[V, extra_V], np.r_[F, extra_F]


def with_isolated_vertices(V, F, k=3):
    """``k`` vertices on no face, outside the mesh."""
    return np.r_[V, 2.0 + np.arange(3 * k, dtype=float).reshape(k, 3)], F.copy()


def with_second_part(V, F, shift=(3.0, 0.0, 0.0), scale=0.5):
    """A second, smaller copy beside the first (two connected components)."""
    return np.r_[V, scale * V + shift], np.r_[F, F + len(V)]


def with_hole(V, F, vertex=0):
    """The faces around ``vertex`` removed, and the vertex with them: a hole with a boundary."""
    keep = ~(F == vertex).any(axis=1)
    used = np.zeros(len(V), bool)
    used[F[keep].ravel()] = True
    new = np.cumsum(used) - 1
    return V[used], new[F[keep]]


def awkward_target(level=2):
    """All of the above at once, on one mesh."""
    V, F = icosphere(level, (1.1, 0.8, 0.6))
    V, F = with_hole(V, F, 3)
    V, F = with_fin(V, F)
    V, F = with_degenerate_faces(V, F)
    V, F = with_second_part(V, F)
    V, F = with_isolated_vertices(V, F)
    return V, F
