"""For the validation scripts: a procedural human body, its reshaped copies and its poses
(``scripts/validation/validate_proportions.py --family body``).

The adult (Y up, facing +Z, 1.75 units tall, arms down at about 40°) is the zero set of a smooth
union of rounded cones and ellipsoids hung on a skeleton of 22 joints (head with a nose, neck, chest,
belly, pelvis, shoulders, upper arms, forearms, mitten hands with a thumb, thighs, shins, feet),
meshed by marching cubes (libigl) and remeshed isotropically (:func:`deftransfer.preprocess.remesh`).
Everything is deterministic; no data is read.

Each vertex v hangs on the bones with the weights ``w_b(v) ∝ exp(−d_b(v)/τ)`` (``d_b`` the signed
distance to bone b's primitives, τ = 0.02), and every map of the body is a blend of per-bone maps
``v ↦ Σ_b w_b(v) T_b(v)``:

* a **reshape** (:func:`reshape`, a child, a baby): ``T_b(v) = J'_a + S_b (v − J_a)``, J_a the bone's
  first joint and J'_a its place in the new skeleton (each bone's offset from its parent scaled by its
  length factor), ``S_b = ρ_b (I − u uᵀ) + λ_b u uᵀ`` (u the bone's direction, λ_b its length factor
  and ρ_b its thickness factor); the result is then scaled uniformly to a given height. A smooth map
  of the adult, so triangle i of the copy is triangle i of the adult.
* a **pose** (:func:`poses`): linear blend skinning, ``T_b(v) = G_b v`` with G_b the rigid motion of
  bone b by forward kinematics of joint rotations.
"""

from __future__ import annotations

import numpy as np

#: joint → (parent joint, position) of the adult; the bone of a joint runs from its parent to it.
JOINTS = {
    "pelvis": (None, (0.0, 0.98, 0.0)),
    "waist": ("pelvis", (0.0, 1.12, 0.0)),
    "neck": ("waist", (0.0, 1.45, -0.01)),
    "skull": ("neck", (0.0, 1.53, 0.0)),
    "crown": ("skull", (0.0, 1.75, 0.0)),
    **{
        f"{j}_{s}": (f"{p}_{s}" if p not in ("neck", "pelvis") else p, (x * (1 if s == "l" else -1), y, z))
        for s in ("l", "r")
        for j, p, x, y, z in (
            ("shoulder", "neck", 0.18, 1.42, -0.01),
            ("elbow", "shoulder", 0.35, 1.16, -0.02),
            ("wrist", "elbow", 0.50, 0.95, 0.01),
            ("fingers", "wrist", 0.57, 0.80, 0.02),
            ("hip", "pelvis", 0.09, 0.92, 0.0),
            ("knee", "hip", 0.10, 0.50, 0.02),
            ("ankle", "knee", 0.10, 0.09, -0.02),
            ("toes", "ankle", 0.11, 0.02, 0.15),
        )
    },
}

#: bone (its end joint) → primitives: ("cone", r_start, r_end) along the bone, or ("ellipsoid",
#: centre as a fraction along the bone, radii across, along, across), or ("blob", centre, radii) in the
#: adult's coordinates.
PRIMITIVES = {
    "waist": [("cone", 0.12, 0.12), ("blob", (0, 1.0, 0), (0.15, 0.13, 0.1))],
    "neck": [("cone", 0.12, 0.055), ("ellipsoid", 0.55, (0.17, 0.17, 0.11))],
    "skull": [("cone", 0.055, 0.06)],
    "crown": [("ellipsoid", 0.45, (0.085, 0.12, 0.1)), ("blob", (0, 1.63, 0.1), (0.015, 0.025, 0.02))],
    **{
        f"{b}_{s}": prims
        for s in ("l", "r")
        for b, prims in (
            ("shoulder", [("cone", 0.06, 0.05)]),
            ("elbow", [("cone", 0.048, 0.038)]),
            ("wrist", [("cone", 0.037, 0.028)]),
            ("fingers", [("ellipsoid", 0.5, (0.045, 0.085, 0.022)), ("thumb", 0.012)]),
            ("hip", [("cone", 0.11, 0.08)]),
            ("knee", [("cone", 0.078, 0.05)]),
            ("ankle", [("cone", 0.048, 0.032)]),
            ("toes", [("ellipsoid", 0.5, (0.03, 0.1, 0.045))]),
        )
    },
}

#: Shapes: factors (head, torso length, torso width, arm length, leg length, limb thickness, hands and
#: feet) and the height; the head's share of the height is what a child's and a baby's look is made of.
SHAPES = {
    "child": dict(head=1.45, torso=1.0, width=1.0, arms=0.9, legs=0.85, limbs=1.05, ends=0.95, height=0.62),
    "baby": dict(head=1.75, torso=1.05, width=1.25, arms=0.62, legs=0.5, limbs=1.4, ends=0.85, height=1 / 3),
    "stylised": dict(head=1.8, torso=1.0, width=1.0, arms=1.0, legs=1.0, limbs=1.0, ends=1.0, height=1.0),
    # checks added after the development above, not tuned on: in between and beyond
    "toddler": dict(
        head=1.6, torso=1.05, width=1.15, arms=0.75, legs=0.65, limbs=1.25, ends=0.9, height=0.45
    ),
    "teen": dict(head=1.15, torso=1.0, width=0.95, arms=0.97, legs=1.0, limbs=0.95, ends=1.0, height=0.9),
    "infant": dict(head=2.0, torso=1.1, width=1.35, arms=0.55, legs=0.42, limbs=1.5, ends=0.8, height=0.28),
}

_TAU = 0.02
_ADULT_HEIGHT = 1.75


def _smin(a: np.ndarray, b: np.ndarray, k: float = 0.025) -> np.ndarray:
    """Polynomial smooth minimum (a blend of width k)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _frame(u: np.ndarray) -> np.ndarray:
    """Rows: two unit vectors across u (the first as near +X as possible), then u."""
    ref = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(u, ref)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(u, x), u])


def _side(name: str) -> float:
    return -1.0 if name.endswith("_r") else 1.0


def _primitive(P: np.ndarray, a: np.ndarray, b: np.ndarray, prim, side: float) -> np.ndarray:
    """Signed distance (approximate off the zero set) of points P (n, 3) to one primitive of bone a → b."""
    u = (b - a) / np.linalg.norm(b - a)
    L = float(np.linalg.norm(b - a))
    if prim[0] == "cone":
        t = np.clip((P - a) @ u / L, 0.0, 1.0)
        return np.linalg.norm(P - a - t[:, None] * (b - a), axis=1) - (prim[1] + t * (prim[2] - prim[1]))
    if prim[0] == "thumb":  # from the inner side of the palm, forward and down
        s0 = a + 0.2 * (b - a) + np.array([-0.02 * side, 0.0, 0.035])
        s1 = s0 + 0.06 * (0.5 * u + np.array([-0.3 * side, 0.0, 0.8]))
        t = np.clip((P - s0) @ (s1 - s0) / np.dot(s1 - s0, s1 - s0), 0.0, 1.0)
        return np.linalg.norm(P - s0 - t[:, None] * (s1 - s0), axis=1) - prim[1]
    if prim[0] == "ellipsoid":
        c, r, E = a + prim[1] * (b - a), np.asarray(prim[2]), _frame(u)
        r = r[[0, 2, 1]]
    else:
        c, r, E = np.asarray(prim[1], float) * [side, 1, 1], np.asarray(prim[2]), np.eye(3)
    q = ((P - c) @ E.T) / r
    return (np.linalg.norm(q, axis=1) - 1.0) * r.min()


def bone_distances(P: np.ndarray) -> tuple[list[str], np.ndarray]:
    """The bones (end joints) and the signed distances (n_bones, n) of P to each bone's primitives."""
    names = [j for j in JOINTS if JOINTS[j][0] is not None]
    out = []
    for j in names:
        a, b = np.asarray(JOINTS[JOINTS[j][0]][1]), np.asarray(JOINTS[j][1])
        out.append(np.min([_primitive(P, a, b, p, _side(j)) for p in PRIMITIVES[j]], axis=0))
    return names, np.asarray(out)


def weights(P: np.ndarray) -> tuple[list[str], np.ndarray]:
    """Bone weights (n_bones, n): ``exp(−d_b/τ)`` normalised."""
    names, D = bone_distances(P)
    W = np.exp(-(D - D.min(axis=0)) / _TAU)
    return names, W / W.sum(axis=0)


def adult(edge: float = 0.0075, cell: float = 0.008):
    """The adult's rest mesh: V (n, 3), F (m, 3); ``edge`` ÷ diagonal of the isotropic remeshing."""
    import igl

    from ..preprocess import remesh

    lo, hi = np.array([-0.75, -0.04, -0.2]), np.array([0.75, 1.8, 0.25])
    n = np.ceil((hi - lo) / cell).astype(int) + 1
    axes = [lo[k] + cell * np.arange(n[k]) for k in range(3)]
    Z, Y, X = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    G = np.c_[X.ravel(), Y.ravel(), Z.ravel()]
    _, D = bone_distances(G)
    S = D[0]
    for d in D[1:]:
        S = _smin(S, d)
    V, F, _ = igl.marching_cubes(S, G, int(n[0]), int(n[1]), int(n[2]), 0.0)
    r = remesh(V, F, edge_length=edge)
    return np.ascontiguousarray(r.V), np.ascontiguousarray(r.F)


def _skeleton(shape: dict) -> tuple[dict, dict]:
    """The new skeleton's joints, and bone → (its first joint, that joint's new place, S_b)."""

    def factors(j: str) -> tuple[float, float]:
        if j in ("skull", "crown"):
            return shape["head"], shape["head"]
        if j in ("waist", "neck"):
            return shape["torso"], shape["width"]
        part = j.split("_")[0]
        if part in ("shoulder", "hip"):
            return shape["width"], shape["width"]
        if part in ("fingers", "toes"):
            return shape["ends"], shape["ends"]
        return shape["arms" if part in ("elbow", "wrist") else "legs"], shape["limbs"]

    new = {"pelvis": np.asarray(JOINTS["pelvis"][1])}
    maps = {}
    for j, (p, x) in JOINTS.items():
        if p is None:
            continue
        lam, rho = factors(j)
        a, b = np.asarray(JOINTS[p][1]), np.asarray(x)
        u = (b - a) / np.linalg.norm(b - a)
        new[j] = new[p] + lam * (b - a)
        maps[j] = (a, new[p], rho * np.eye(3) + (lam - rho) * np.outer(u, u))
    return new, maps


def reshape(V: np.ndarray, shape: dict) -> np.ndarray:
    """The adult's rest mesh reshaped (a smooth map: see the module's docstring), feet on the ground at
    the adult's, height ``shape["height"]`` × the adult's."""
    names, W = weights(V)
    _, maps = _skeleton(shape)
    out = np.zeros_like(V)
    for k, j in enumerate(names):
        a, a_new, S = maps[j]
        out += W[k][:, None] * (a_new + (V - a) @ S.T)
    out[:, 1] -= out[:, 1].min()
    out *= shape["height"] * (V[:, 1].max() - V[:, 1].min()) / (out[:, 1].max() - out[:, 1].min())
    return out + [0.0, V[:, 1].min(), 0.0]


def head_share(V: np.ndarray, shape: dict) -> float:
    """The head's share of the height of a reshaped body V: from the chin (0.02 below the skull joint
    on the adult, scaled with the head) to the crown."""
    new, _ = _skeleton(shape)
    top = new["crown"][1] + 0.0 * shape["head"]
    chin = new["skull"][1] - 0.02 * shape["head"]
    scale = (V[:, 1].max() - V[:, 1].min()) / (top - (new["toes_l"][1] - 0.02))
    return float((top - chin) * scale / (V[:, 1].max() - V[:, 1].min()))


def _rot(axis, deg: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    t = np.radians(deg)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


#: Ten poses: joint → (axis, degrees) rotations of the bones below it (about that joint).
POSES = [
    {"elbow_r": ((1, 0, 0), -90)},
    {"shoulder_l": ((1, 0, 0), -70), "shoulder_r": ((1, 0, 0), -70)},
    {"hip_l": ((1, 0, 0), -45), "knee_l": ((1, 0, 0), 60)},
    {
        "hip_l": ((1, 0, 0), -50),
        "hip_r": ((1, 0, 0), -50),
        "knee_l": ((1, 0, 0), 90),
        "knee_r": ((1, 0, 0), 90),
    },
    {"waist": ((1, 0, 0), 30)},
    {"neck": ((0, 1, 0), 40), "skull": ((0, 0, 1), 15)},
    {"shoulder_r": ((0, 0, 1), 80), "elbow_r": ((1, 0, 0), -60)},
    {
        "hip_r": ((1, 0, 0), 30),
        "knee_l": ((1, 0, 0), 40),
        "shoulder_l": ((1, 0, 0), 40),
        "shoulder_r": ((1, 0, 0), -40),
    },
    {"waist": ((0, 1, 0), 30), "elbow_l": ((1, 0, 0), -45)},
    {
        "hip_l": ((1, 0, 0), -80),
        "hip_r": ((1, 0, 0), -80),
        "knee_l": ((1, 0, 0), 80),
        "knee_r": ((1, 0, 0), 80),
    },
]


def _global_motions(pose: dict) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Bone (end joint) → rigid motion (R, t) by forward kinematics: each joint's rotation turns every
    bone below it about that joint's rest position."""
    motion = {}
    for j, (p, _) in JOINTS.items():
        R, t = (np.eye(3), np.zeros(3)) if p is None else motion[p]
        if j in pose:  # rotate about this joint's posed position
            c = R @ np.asarray(JOINTS[j][1]) + t
            Q = _rot(*pose[j])
            R, t = Q @ R, Q @ (t - c) + c
        motion[j] = (R, t)
    return motion


def poses(V: np.ndarray) -> np.ndarray:
    """The adult's ten poses (10, n, 3) by linear blend skinning. A bone is moved by its *first*
    joint's rotation (the thigh turns about the hip), so bone j takes the motion of its parent joint."""
    names, W = weights(V)
    out = []
    for pose in POSES:
        M = _global_motions(pose)
        X = np.zeros_like(V)
        for k, j in enumerate(names):
            R, t = M[JOINTS[j][0]]
            X += W[k][:, None] * (V @ R.T + t)
        out.append(X)
    return np.asarray(out)
