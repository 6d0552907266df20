"""Is a correspondence to be trusted? Measures of what a wrong one shows, and the refusals they justify.

A marker file whose target column is shuffled, or whose indices are off by one (one-based read as
zero-based), gives a correspondence and a transfer that run to the end and mean nothing. What gives
them away:

- **The markers' fit** (:func:`marker_fit`). The best similarity (rotation, scale, translation) that
  takes the source's marker vertices to the target's leaves a residual ``r`` (÷ the target's
  bounding-box diagonal). Shapes differ, so ``r`` is never zero; what matters is ``r`` against the
  residual of *random* pairs of the same vertices, ``r_0`` (the median over the target column
  permuted a few times, seeded): the ratio ``ρ = r / r_0`` is about 0.1–0.2 for the markers people
  place (horse → camel 0.16, 0.12 with 17 markers; face → head 0.08), 1 for shuffled markers, and
  0.35–0.45 for markers off by one, whose shift back gives the good value again. It is scale free and
  costs a few small SVDs.
- **Coverage** of both meshes by the matched triangles, and **the share of the target held at rest**
  (target triangles in unmatched regions, which the transfer keeps at rest, by area).

:func:`check_markers` names a problem before any solving ("markers look shuffled …", "markers look
one-based …", "… fit the other order"); :func:`assess` gathers every measure after it, with the
problems found. The workflows report the measures and refuse a correspondence with a problem unless
forced. The thresholds (:data:`SHUFFLED_RATIO`, :data:`SHIFT_GAIN`, :data:`MIN_COVERAGE`) leave
every correspondence of the paper's data alone by a wide margin (docs/correspondence.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import geometry as geo

__all__ = [
    "SHUFFLED_RATIO",
    "SHIFT_GAIN",
    "MIN_COVERAGE",
    "MarkerFit",
    "Plausibility",
    "marker_fit",
    "check_markers",
    "held_at_rest_share",
    "assess",
]

#: ``ρ`` above this: the markers fit the shapes hardly better than random pairs ("shuffled").
SHUFFLED_RATIO = 0.6
#: An alternative reading (indices shifted by one, columns swapped) whose ``ρ`` is below this
#: fraction of the given markers' ``ρ`` (and below half of :data:`SHUFFLED_RATIO`) is taken as the
#: meant one.
SHIFT_GAIN = 0.5
#: Both meshes covered less than this (share of triangles in some pair): the correspondence matched
#: almost nothing.
MIN_COVERAGE = 0.1
_N_RANDOM = 16


@dataclass(frozen=True)
class MarkerFit:
    """How well marker pairs fit the two shapes (:func:`marker_fit`).

    Attributes
    ----------
    residual : float
        RMS distance, ÷ the target's bounding-box diagonal, of the similarity-aligned source marker
        vertices from their target vertices.
    random_residual : float
        The same for the target column permuted at random (median of a few seeded permutations).
    ratio : float
        ``residual / random_residual`` (``ρ``): about 0.1–0.2 for good markers, 1 for random ones.
    """

    residual: float
    random_residual: float
    ratio: float


def _similarity_residual(P: np.ndarray, Q: np.ndarray) -> float:
    """RMS of ``s R p + t − q`` for the best similarity (Umeyama), without the checks of
    :func:`correspondence.fit_similarity` (random pairs may be degenerate)."""
    mp, mq = P.mean(axis=0), Q.mean(axis=0)
    Pc, Qc = P - mp, Q - mq
    var_p = float(np.mean(np.sum(Pc**2, axis=1)))
    if var_p <= 0:
        return float(np.sqrt(np.mean(np.sum(Qc**2, axis=1))))
    U, D, Wt = np.linalg.svd(Qc.T @ Pc / P.shape[0])
    d = np.ones(3)
    d[2] = -1.0 if np.linalg.det(U @ Wt) < 0 else 1.0
    s = max(float(np.sum(D * d) / var_p), 0.0)
    fit = s * Pc @ (U @ np.diag(d) @ Wt).T
    return float(np.sqrt(np.mean(np.sum((fit - Qc) ** 2, axis=1))))


def marker_fit(V_src: np.ndarray, V_tgt: np.ndarray, M: np.ndarray, seed: int = 0) -> MarkerFit:
    """The fit of marker pairs ``M`` (l, 2) between the rest shapes, against random pairs.

    Notes
    -----
    With ``r(M) = min_{s,R,t} sqrt(mean_i |s R p_i + t − q_i|²)`` over the marker vertices
    ``p_i = V_src[M_i0]``, ``q_i = V_tgt[M_i1]`` (Umeyama's closed form),
    ``ρ = r(M) / median_k r(M_k)`` with ``M_k`` the target column permuted at random (seeded).

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(1)
    >>> V = rng.normal(size=(200, 3))
    >>> M = np.c_[np.arange(0, 200, 5), np.arange(0, 200, 5)]
    >>> marker_fit(V, 2.0 * V + 1.0, M).ratio < 1e-9
    True
    """
    M = np.asarray(M, dtype=np.int64)
    diag = geo.bounding_box_diagonal(V_tgt)
    P, Q = V_src[M[:, 0]], V_tgt[M[:, 1]]
    r = _similarity_residual(P, Q) / diag
    rng = np.random.default_rng(seed)
    null = [_similarity_residual(P, Q[rng.permutation(len(Q))]) / diag for _ in range(_N_RANDOM)]
    r0 = float(np.median(null))
    return MarkerFit(r, r0, r / r0 if r0 > 0 else 1.0)


def _fits_in(M: np.ndarray, n_src: int, n_tgt: int) -> bool:
    return bool(M.size) and bool(((M >= 0) & (M < np.array([n_src, n_tgt]))).all())


#: The other readings of a marker file that :func:`check_markers` tries: a shift of the indices, or
#: the columns swapped; with what it means, for a file read zero-based / one-based.
_READINGS = (
    (-1, "one-based but were read as zero-based (pass --one-based)", "off by one (each index one too high)"),
    (+1, "off by one (each index one too low)", "zero-based but were read as one-based (drop --one-based)"),
)
_SWAPPED = (
    "pairs of target and source vertices: the source and target meshes look swapped (give the source first)"
)


def _alternatives(M: np.ndarray, n_src: int, n_tgt: int, one_based: bool) -> list[tuple[str, np.ndarray]]:
    """Other readings of a marker file that fit the meshes: indices one lower or higher, the
    columns swapped."""
    out = [(one if one_based else zero, M + d) for d, zero, one in _READINGS]
    out.append((_SWAPPED, M[:, ::-1]))
    return [(why, A) for why, A in out if _fits_in(A, n_src, n_tgt)]


def check_markers(
    V_src: np.ndarray, V_tgt: np.ndarray, M: np.ndarray, one_based: bool = False
) -> tuple[MarkerFit, list[str]]:
    """The markers' fit and the problems it shows (empty when none).

    A problem is one line naming the measure and the likely cause, e.g. ``"markers look shuffled:
    they fit the shapes no better than random pairs (alignment residual 0.313 of the diagonal, 1.00
    of random pairs')"``.
    """
    fit = marker_fit(V_src, V_tgt, M)
    n_s, n_t = len(V_src), len(V_tgt)
    for why, A in _alternatives(np.asarray(M, np.int64), n_s, n_t, one_based):
        alt = marker_fit(V_src, V_tgt, A)
        if alt.ratio < SHIFT_GAIN * fit.ratio and alt.ratio < SHIFT_GAIN * SHUFFLED_RATIO:
            numbers = (
                f"an alignment residual of {alt.residual:.3g} of the diagonal instead of {fit.residual:.3g} "
                f"({alt.ratio:.2f} instead of {fit.ratio:.2f} of random pairs')"
            )
            if why == _SWAPPED:
                return fit, [
                    f"the markers fit the meshes the other way round ({numbers}): the source and target "
                    "meshes look swapped; give the source mesh first"
                ]
            return fit, [f"markers look {why}: read so, they fit the shapes with {numbers}"]
    if fit.ratio > SHUFFLED_RATIO:
        return fit, [
            "markers look shuffled: they fit the shapes no better than random pairs (alignment residual "
            f"{fit.residual:.3g} of the diagonal, {fit.ratio:.2f} of random pairs'); check that each line "
            "pairs a source vertex with its target vertex"
        ]
    return fit, []


def swapped_markers_fit(V_src: np.ndarray, V_tgt: np.ndarray, M: np.ndarray) -> MarkerFit | None:
    """The fit of ``M`` read with the columns swapped (source and target exchanged), when the swapped
    indices fit the meshes and fit them well; else None."""
    S = np.asarray(M, np.int64)[:, ::-1]
    if not _fits_in(S, len(V_src), len(V_tgt)):
        return None
    fit = marker_fit(V_src, V_tgt, S)
    return fit if fit.ratio < SHIFT_GAIN * SHUFFLED_RATIO else None


def held_at_rest_share(V_tgt: np.ndarray, F_tgt: np.ndarray, pairs: np.ndarray, m_src: int) -> float:
    """The share of the target's area that a transfer with the defaults would hold at rest: the
    unmatched regions (``unmatched="auto"``), by area."""
    from . import _assembly as asm

    deg_t = geo.degenerate_faces(V_tgt, F_tgt)
    P = geo.unique_pairs(pairs[~deg_t[pairs[:, 1]]], F_tgt.shape[0])
    if P.shape[0] == 0:
        return 1.0
    energy, _ = asm.energy_pairs(V_tgt, F_tgt, P, deg_t, m_src, "auto", 0.05)
    ident = np.zeros(F_tgt.shape[0], bool)
    ident[energy[energy[:, 0] == m_src, 1]] = True
    ident[deg_t] = False
    area = geo.double_areas(V_tgt, F_tgt)
    return float(area[ident].sum() / max(area.sum(), 1e-300))


@dataclass(frozen=True)
class Plausibility:
    """The measures of a correspondence and the problems they show.

    Attributes
    ----------
    measures : dict
        ``coverage_source``, ``coverage_target``, ``held_at_rest`` (share of the target's area), and
        with markers ``marker_residual``, ``marker_random_residual``, ``marker_ratio`` and
        ``marker_rms_deformed`` (the markers' residual on the deformed source, ÷ the diagonal).
    problems : list of str
        One line each; empty when the correspondence looks plausible.
    """

    measures: dict = field(default_factory=dict)
    problems: list = field(default_factory=list)

    def summary(self) -> str:
        m = self.measures
        parts = [
            f"coverage {100 * m['coverage_source']:.1f}% source, {100 * m['coverage_target']:.1f}% target"
        ]
        parts.append(f"{100 * m['held_at_rest']:.1f}% of the target held at rest")
        if "marker_ratio" in m:
            parts.append(f"marker fit {m['marker_residual']:.3g} ({m['marker_ratio']:.2f} of random pairs')")
        return "plausibility: " + ", ".join(parts)


def assess(
    meshes: tuple,
    pairs: np.ndarray,
    coverage: tuple[float, float],
    marker_check=None,
    marker_rms_deformed=None,
) -> Plausibility:
    """Every measure of a computed correspondence, and its problems.

    Parameters
    ----------
    meshes : (V_src, F_src, V_tgt, F_tgt)
    pairs : (k, 2) int64
    coverage : (float, float)
        Shares of the source's and the target's triangles in some pair.
    marker_check : (MarkerFit, list of str), optional
        :func:`check_markers` of the markers the correspondence was computed from.
    marker_rms_deformed : float, optional
    """
    V_src, F_src, V_tgt, F_tgt = meshes
    measures = {
        "coverage_source": float(coverage[0]),
        "coverage_target": float(coverage[1]),
        "held_at_rest": held_at_rest_share(V_tgt, F_tgt, pairs, F_src.shape[0]),
    }
    problems = []
    if marker_check is not None:
        fit, found = marker_check
        measures.update(
            marker_residual=fit.residual, marker_random_residual=fit.random_residual, marker_ratio=fit.ratio
        )
        problems += found
    if marker_rms_deformed is not None:
        measures["marker_rms_deformed"] = float(marker_rms_deformed)
    if max(coverage) < MIN_COVERAGE:
        problems.append(
            f"the correspondence matched almost nothing: {100 * coverage[0]:.1f}% of the source's and "
            f"{100 * coverage[1]:.1f}% of the target's triangles (markers shuffled, or meshes that do not correspond?)"
        )
    return Plausibility(measures, problems)
