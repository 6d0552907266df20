"""Tiny analytic meshes for the tests (made here, nothing read from disk)."""

from __future__ import annotations

import numpy as np


def tetrahedron():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64)
    return V, F


def icosphere(level: int = 2, radii=(1.0, 0.8, 0.6)):
    """Midpoint-subdivided icosahedron projected to the unit sphere, then scaled per axis."""
    t = (1 + 5**0.5) / 2
    V = np.array(
        [
            [-1, t, 0],
            [1, t, 0],
            [-1, -t, 0],
            [1, -t, 0],
            [0, -1, t],
            [0, 1, t],
            [0, -1, -t],
            [0, 1, -t],
            [t, 0, -1],
            [t, 0, 1],
            [-t, 0, -1],
            [-t, 0, 1],
        ],
        float,
    )
    F = np.array(
        [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ],
        dtype=np.int64,
    )
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    for _ in range(level):
        E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(E, axis=0, return_inverse=True)
        mids = V[uniq].mean(axis=1)
        mids /= np.linalg.norm(mids, axis=1, keepdims=True)
        m = F.shape[0]
        idx = V.shape[0] + inv.reshape(3, m).T  # midpoints of edges (01, 12, 20)
        V = np.concatenate([V, mids])
        a, b, c = F[:, 0], F[:, 1], F[:, 2]
        ab, bc, ca = idx[:, 0], idx[:, 1], idx[:, 2]
        F = np.concatenate([np.c_[a, ab, ca], np.c_[b, bc, ab], np.c_[c, ca, bc], np.c_[ab, bc, ca]])
    return V * np.asarray(radii), F.astype(np.int64)


def random_rotation(rng):
    Q, R = np.linalg.qr(rng.normal(size=(3, 3)))
    Q *= np.sign(np.diag(R))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return Q


def bend(V, amount=0.6):
    """A smooth non-rigid deformation: bend around the z axis as a function of x, plus a twist."""
    x, y, z = V.T
    a = amount * x
    c, s = np.cos(a), np.sin(a)
    return np.c_[c * x - s * y, s * x + c * y, z + 0.1 * np.sin(2 * y)]


def crop(V, F, centre, radius):
    """The triangles with every corner within ``radius`` of ``centre``, reindexed: (V, F, kept vertices)."""
    keep = np.linalg.norm(V - centre, axis=1) <= radius
    Fk = F[np.all(keep[F], axis=1)]
    used = np.unique(Fk)
    new = np.full(len(V), -1, np.int64)
    new[used] = np.arange(len(used))
    return V[used], new[Fk], used
