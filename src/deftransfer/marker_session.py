"""Marker editing: the state of an interactive marker-picking session, without any GL.

:class:`MarkerSession` holds the marker pairs being made, a half-made pair, proposed pairs waiting
for review (each with a confidence, e.g. from an automatic proposer) and an undo history, and saves
and loads them through :mod:`deftransfer.markers` (the canonical file format, with the confidences
of accepted proposals in the pairs' trailing comments). The clicking layer that drives it is
:class:`deftransfer.viz.MarkerPicker`; :func:`vertex_from_pick` turns a polyscope pick (a vertex, or
a face with barycentric coordinates, or a position) into a vertex.

Everything here is numpy only, so the editing logic is tested without a window.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .errors import InputError
from .markers import (
    check_confidences,
    read_marker_confidences,
    read_markers,
    validate_markers,
    write_markers,
)

__all__ = ["MarkerSession"]

_NO_CONFIDENCE = float("nan")


class MarkerSession:
    """State of an interactive marker-picking session: pairs, a half-made pair, proposals, undo.

    A pair is made by picking a source vertex and a target vertex, in either order:
    :meth:`add_source` then :meth:`add_target`, or the other way round. Picking a second vertex on the
    same side before the pair is complete replaces the first. Proposed pairs (:meth:`propose`,
    :meth:`load_proposals`) wait in a review list until they are accepted (:meth:`accept`,
    :meth:`accept_all`) or rejected (:meth:`reject`); an accepted proposal keeps its confidence, a
    pair picked by hand has none (NaN). Every change can be undone.

    Parameters
    ----------
    n_source, n_target : int
        Vertex counts of the source and target meshes (picked indices are checked against them).
    markers : (l, 2) int64, optional
        Pairs to start from (e.g. read from a file to continue).
    confidences : (l,) float, optional
        Their confidences (NaN: none).

    Attributes
    ----------
    pending_source, pending_target : int or None
        The picked vertex waiting for its partner (at most one of them is set).
    current : int
        The proposal under review (an index into :attr:`proposals`; 0 when there is none).
    dirty : bool
        Changes to the pairs since the last :meth:`save` or :meth:`load`.

    Examples
    --------
    >>> s = MarkerSession(100, 200)
    >>> s.add_source(3); s.add_target(150)
    (3, 150)
    >>> s.add_target(7); s.add_source(9)
    (9, 7)
    >>> s.markers.tolist()
    [[3, 150], [9, 7]]
    >>> s.undo(); s.markers.tolist(), s.pending_target
    True
    ([[3, 150]], 7)
    >>> s.propose([[10, 20], [11, 21]], confidences=[0.9, 0.2])
    2
    >>> s.accept(); s.reject()
    (10, 20)
    (11, 21)
    >>> s.markers.tolist(), s.confidences.tolist()
    ([[3, 150], [10, 20]], [nan, 0.9])
    """

    def __init__(self, n_source: int, n_target: int, markers: np.ndarray | None = None, confidences=None):
        self.n_source = int(n_source)
        self.n_target = int(n_target)
        self._pairs: list[tuple[int, int, float]] = []
        self._proposals: list[tuple[int, int, float]] = []
        if markers is not None and len(markers):
            self._pairs = _checked_triples(markers, confidences, self.n_source, self.n_target, "markers")
        self.pending_source: int | None = None
        self.pending_target: int | None = None
        self.current = 0
        self._history: list[tuple] = []
        self.dirty = False

    # -- state -----------------------------------------------------------------------------------
    @property
    def pairs(self) -> list[tuple[int, int]]:
        """The complete pairs (source vertex, target vertex), in the order they were made."""
        return [(s, t) for s, t, _ in self._pairs]

    @property
    def markers(self) -> np.ndarray:
        """The complete pairs as an (l, 2) int64 array (the format of :mod:`deftransfer.markers`)."""
        return np.array(self.pairs, dtype=np.int64).reshape(-1, 2)

    @property
    def confidences(self) -> np.ndarray:
        """(l,) float64: the confidence of each complete pair, NaN for a pair picked by hand."""
        return np.array([c for _, _, c in self._pairs], dtype=np.float64)

    @property
    def proposals(self) -> list[tuple[int, int, float]]:
        """The proposals waiting for review: (source vertex, target vertex, confidence)."""
        return list(self._proposals)

    def __len__(self) -> int:
        return len(self._pairs)

    def status(self) -> str:
        """One line saying what the session waits for."""
        if self.pending_source is not None:
            return f"source vertex {self.pending_source} picked: pick its partner on the target"
        if self.pending_target is not None:
            return f"target vertex {self.pending_target} picked: pick its partner on the source"
        todo = f", {len(self._proposals)} proposals to review" if self._proposals else ""
        return f"{len(self._pairs)} pairs{todo}; pick a vertex on the source or on the target"

    def _snapshot(self) -> None:
        state = (self.pending_source, self.pending_target, self.current, self.dirty)
        self._history.append((tuple(self._pairs), tuple(self._proposals), *state))

    def add_source(self, v: int) -> tuple[int, int] | None:
        """Pick a source vertex; returns the completed pair if a target vertex was waiting.

        Raises
        ------
        InputError
            If ``v`` is out of range or already in a pair.
        """
        v = _check_vertex(self._pairs, v, "source", self.n_source)
        self._snapshot()
        if self.pending_target is not None:
            pair = (v, self.pending_target)
            self._pairs.append((*pair, _NO_CONFIDENCE))
            self.pending_target = None
            self.dirty = True
            return pair
        self.pending_source = v
        return None

    def add_target(self, v: int) -> tuple[int, int] | None:
        """Pick a target vertex; returns the completed pair if a source vertex was waiting.

        Raises
        ------
        InputError
            If ``v`` is out of range or already in a pair.
        """
        v = _check_vertex(self._pairs, v, "target", self.n_target)
        self._snapshot()
        if self.pending_source is not None:
            pair = (self.pending_source, v)
            self._pairs.append((*pair, _NO_CONFIDENCE))
            self.pending_source = None
            self.dirty = True
            return pair
        self.pending_target = v
        return None

    def clear_pending(self) -> None:
        """Forget the half-made pair (undoable)."""
        if self.pending_source is None and self.pending_target is None:
            return
        self._snapshot()
        self.pending_source = self.pending_target = None

    def delete(self, i: int) -> tuple[int, int]:
        """Delete pair ``i`` (negative indices count from the end); returns it.

        Raises
        ------
        InputError
            If there is no pair ``i``.
        """
        n = len(self._pairs)
        if not -n <= int(i) < n:
            raise InputError(f"there is no pair {i}: the session has {n} pairs")
        self._snapshot()
        self.dirty = True
        s, t, _ = self._pairs.pop(int(i))
        return s, t

    def undo(self) -> bool:
        """Undo the last change (a pick, a deletion, a load, a review step); False if there is none."""
        if not self._history:
            return False
        pairs, props, self.pending_source, self.pending_target, self.current, self.dirty = self._history.pop()
        self._pairs, self._proposals = list(pairs), list(props)
        return True

    # -- proposals -------------------------------------------------------------------------------
    def propose(self, markers, confidences=None) -> int:
        """Put pairs up for review (replacing the proposals waiting); undoable. ``markers`` (k, 2):
        (source vertex, target vertex) in range of the meshes; ``confidences`` (k,) in ``[0, 1]``
        (NaN: unknown). Proposals equal to a pair already made are left out. Returns the number of
        proposals waiting."""
        triples = _checked_triples(markers, confidences, self.n_source, self.n_target, "proposals")
        made = set(self.pairs)
        self._snapshot()
        self._proposals = [p for p in triples if p[:2] not in made]
        self.current = 0
        return len(self._proposals)

    def load_proposals(self, path: str | os.PathLike, one_based: bool = False) -> int:
        """:meth:`propose` the pairs of a marker file, with the confidences of their comments.

        Raises
        ------
        InputError
            If the file cannot be read or does not fit the meshes.
        """
        A = read_markers(path, one_based=one_based, n_source=self.n_source, n_target=self.n_target)
        return self.propose(A, read_marker_confidences(path))

    def select(self, i: int) -> None:
        """Review proposal ``i`` next (wrapped into range)."""
        self.current = int(i) % len(self._proposals) if self._proposals else 0

    def _proposal_index(self, i: int | None) -> int:
        n = len(self._proposals)
        i = self.current if i is None else int(i)
        if not -n <= i < n:
            raise InputError(f"there is no proposal {i}: {n} proposals are waiting for review")
        return i % n

    def accept(self, i: int | None = None) -> tuple[int, int]:
        """Accept proposal ``i`` (default: :attr:`current`): it becomes a pair, with its confidence.

        Raises
        ------
        InputError
            If there is no such proposal, or one of its vertices is already in a pair.
        """
        i = self._proposal_index(i)
        s, t, c = self._proposals[i]
        _check_vertex(self._pairs, s, "source", self.n_source)
        _check_vertex(self._pairs, t, "target", self.n_target)
        self._snapshot()
        self._pairs.append(self._proposals.pop(i))
        self.select(i)
        self.dirty = True
        return s, t

    def reject(self, i: int | None = None) -> tuple[int, int]:
        """Reject proposal ``i`` (default: :attr:`current`): it is dropped from the review list.

        Raises
        ------
        InputError
            If there is no such proposal.
        """
        i = self._proposal_index(i)
        self._snapshot()
        s, t, _ = self._proposals.pop(i)
        self.select(i)
        return s, t

    def accept_all(self, min_confidence: float = 0.0) -> int:
        """Accept, in one undoable step, every proposal with a confidence ≥ ``min_confidence`` whose
        vertices are still free; the others wait. Returns the number accepted.

        Proposals without a confidence (NaN) count as accepted only for ``min_confidence <= 0``.
        """
        self._snapshot()
        taken, keep = _take_confident(self._pairs, self._proposals, min_confidence)
        self._pairs += taken
        n = len(taken)
        if n == 0:
            self._history.pop()
            return 0
        self._proposals = keep
        self.select(0)
        self.dirty = True
        return n

    # -- files -----------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, comment: str | None = None) -> Path:
        """Write the complete pairs with :func:`deftransfer.markers.write_markers` (canonical format),
        with the confidences of accepted proposals.

        A half-made pair and proposals not yet accepted are not written.

        Raises
        ------
        InputError
            If there is no complete pair, or the file cannot be written.
        """
        if not self._pairs:
            raise InputError("no marker pairs to save yet")
        C = self.confidences
        write_markers(path, self.markers, None if np.isnan(C).all() else C, comment)
        self.dirty = False
        return Path(path)

    def load(self, path: str | os.PathLike, one_based: bool = False) -> int:
        """Replace the pairs by those of a marker file (any format :func:`read_markers` reads), with
        their confidences; undoable.

        Returns
        -------
        int
            Number of pairs read.

        Raises
        ------
        InputError
            If the file cannot be read or does not fit the meshes.
        """
        A = read_markers(path, one_based=one_based, n_source=self.n_source, n_target=self.n_target)
        C = read_marker_confidences(path)
        self._snapshot()
        self._pairs = _checked_triples(A, C, self.n_source, self.n_target, str(path))
        self.pending_source = self.pending_target = None
        self.dirty = False
        return len(self._pairs)


def vertex_from_pick(
    F: np.ndarray, V: np.ndarray, element_type: str, index: int, bary=None, position=None
) -> int | None:
    """The vertex meant by a pick on a surface mesh: the vertex itself, the face corner with the largest
    barycentric coordinate, or else the vertex nearest to the picked position."""
    if element_type == "vertex":
        return int(index)
    if element_type == "face" and bary is not None and 0 <= index < F.shape[0]:
        return int(F[index][int(np.argmax(bary))])
    if position is not None:
        return int(np.argmin(np.sum((V - np.asarray(position)) ** 2, axis=1)))
    return None


def _checked_triples(markers, confidences, n_source: int, n_target: int, name: str) -> list:
    """Marker pairs and their confidences as (source, target, confidence) triples, checked."""
    A = validate_markers(markers, n_source, n_target, name)
    C = check_confidences(confidences, len(A))
    if C is None:
        C = np.full(len(A), _NO_CONFIDENCE)
    return [(int(s), int(t), float(c)) for (s, t), c in zip(A.tolist(), C.tolist())]


def _check_vertex(pairs: list, v, side: str, n: int) -> int:
    """A picked vertex of ``side`` as an int: in range and in no pair yet."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise InputError(f"{side} vertex should be an integer, got {v!r}")
    v = int(v)
    if not 0 <= v < n:
        raise InputError(f"{side} vertex {v} is out of range: the {side} has {n} vertices")
    col = 0 if side == "source" else 1
    for i, p in enumerate(pairs):
        if p[col] == v:
            raise InputError(f"{side} vertex {v} is already in pair {i} ({p[0]} ↔ {p[1]})")
    return v


def _take_confident(pairs: list, proposals: list, min_confidence: float) -> tuple[list, list]:
    """The proposals to accept (confidence ≥ ``min_confidence``, NaN only for ``min_confidence <= 0``,
    both vertices free, in order) and those left to review."""
    used_s, used_t = {s for s, _, _ in pairs}, {t for _, t, _ in pairs}
    taken, keep = [], []
    for s, t, c in proposals:
        ok = c >= min_confidence or (np.isnan(c) and min_confidence <= 0)
        if ok and s not in used_s and t not in used_t:
            taken.append((s, t, c))
            used_s.add(s)
            used_t.add(t)
        else:
            keep.append((s, t, c))
    return taken, keep
