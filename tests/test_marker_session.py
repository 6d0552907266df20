"""The marker picker's editing logic (:mod:`deftransfer.marker_session`), without any GL."""

from __future__ import annotations

import numpy as np
import pytest

from _meshes import tetrahedron
from deftransfer.errors import InputError
from deftransfer.marker_session import MarkerSession, vertex_from_pick
from deftransfer.markers import CANONICAL_HEADER, read_marker_confidences, read_markers, write_markers

# ---------------------------------------------------------------------------------------------------
# marker session (no GL)
# ---------------------------------------------------------------------------------------------------


def test_marker_session_pairs_in_either_order():
    s = MarkerSession(10, 20)
    assert s.add_source(3) is None and s.pending_source == 3
    assert "partner on the target" in s.status()
    assert s.add_target(15) == (3, 15)
    assert s.add_target(4) is None and s.pending_target == 4
    assert "partner on the source" in s.status()
    assert s.add_source(5) == (5, 4)
    assert s.markers.tolist() == [[3, 15], [5, 4]] and s.markers.dtype == np.int64
    assert len(s) == 2 and s.dirty
    # a second pick on the same side replaces the first
    s.add_source(1)
    s.add_source(2)
    assert s.add_target(0) == (2, 0)


def test_marker_session_refuses_reused_and_out_of_range_vertices():
    s = MarkerSession(10, 20, markers=np.array([[1, 2]]))
    with pytest.raises(InputError, match=r"source vertex 1 is already in pair 0 \(1 ↔ 2\)"):
        s.add_source(1)
    with pytest.raises(InputError, match="target vertex 2 is already in pair 0"):
        s.add_target(2)
    with pytest.raises(InputError, match="target vertex 20 is out of range: the target has 20 vertices"):
        s.add_target(20)
    with pytest.raises(InputError, match="source vertex should be an integer"):
        s.add_source(1.5)
    with pytest.raises(InputError, match="marker 0: target vertex 30 is out of range"):
        MarkerSession(10, 20, markers=np.array([[1, 30]]))


def test_marker_session_undo_and_delete():
    s = MarkerSession(10, 20)
    assert not s.undo()
    s.add_source(1)
    s.add_target(2)
    s.add_source(3)
    s.add_target(4)
    assert s.delete(0) == (1, 2) and s.pairs == [(3, 4)]
    with pytest.raises(InputError, match="there is no pair 5: the session has 1 pairs"):
        s.delete(5)
    assert s.undo() and s.pairs == [(1, 2), (3, 4)]  # the deletion
    assert s.undo() and s.pairs == [(1, 2)] and s.pending_source == 3  # the pair 3-4
    s.clear_pending()
    assert s.pending_source is None
    assert s.undo() and s.pending_source == 3
    assert s.undo() and s.pending_source is None and s.pairs == [(1, 2)]
    assert s.undo() and s.undo() and s.pairs == [] and not s.dirty
    assert not s.undo()


def test_marker_session_save_load_round_trip(tmp_path):
    s = MarkerSession(100, 200)
    with pytest.raises(InputError, match="no marker pairs to save"):
        s.save(tmp_path / "m.txt")
    for a, b in [(5, 7), (9, 150), (0, 199)]:
        s.add_source(a)
        s.add_target(b)
    s.add_source(42)  # half-made: not saved
    path = s.save(tmp_path / "m.txt", comment="picked by hand")
    assert not s.dirty
    text = path.read_text()
    assert text.splitlines()[0] == CANONICAL_HEADER and "# picked by hand" in text
    assert read_markers(path).tolist() == [[5, 7], [9, 150], [0, 199]]
    t = MarkerSession(100, 200)
    t.add_source(1)
    assert t.load(path) == 3 and t.markers.tolist() == s.markers.tolist() and t.pending_source is None
    t.add_source(11)
    t.add_target(12)
    assert t.dirty and len(t) == 4
    assert t.undo() and t.undo() and t.undo()  # back to before the load
    assert t.pairs == [] and t.pending_source == 1
    small = MarkerSession(3, 3)
    with pytest.raises(InputError, match="source vertex 5 is out of range"):
        small.load(path)
    with pytest.raises(InputError, match="cannot read marker file"):
        small.load(tmp_path / "missing.txt")


def test_vertex_from_pick():
    V, F = tetrahedron()
    assert vertex_from_pick(F, V, "vertex", 2) == 2
    assert vertex_from_pick(F, V, "face", 1, bary=np.array([0.1, 0.2, 0.7])) == F[1, 2]
    assert vertex_from_pick(F, V, "edge", 0, position=(0.9, 0.05, 0.0)) == 1
    assert vertex_from_pick(F, V, "edge", 0) is None


# ---------------------------------------------------------------------------------------------------
# proposals: review, accept, reject, save with confidences
# ---------------------------------------------------------------------------------------------------


def test_proposals_accept_and_reject_keep_confidences(tmp_path):
    s = MarkerSession(10, 20)
    s.add_source(0)
    s.add_target(0)
    assert s.propose([[0, 0], [1, 5], [2, 6], [3, 7]], [0.99, 0.8, 0.3, np.nan]) == 3  # (0, 0) is made
    assert s.proposals == [(1, 5, 0.8), (2, 6, 0.3), (3, 7, s.proposals[2][2])]
    assert "3 proposals to review" in s.status()
    assert s.accept() == (1, 5) and s.current == 0  # the next one moves up
    assert s.reject() == (2, 6)
    assert s.accept(0) == (3, 7) and s.proposals == []
    assert s.pairs == [(0, 0), (1, 5), (3, 7)]
    C = s.confidences
    assert np.isnan(C[0]) and C[1] == 0.8 and np.isnan(C[2])  # picked by hand, accepted, unknown
    p = s.save(tmp_path / "m.txt")
    assert read_markers(p).tolist() == [[0, 0], [1, 5], [3, 7]]
    assert np.array_equal(read_marker_confidences(p), C, equal_nan=True)
    t = MarkerSession(10, 20)
    assert t.load(p) == 3 and np.array_equal(t.confidences, C, equal_nan=True)
    # every review step is undone in turn
    assert s.undo() and s.proposals == [(3, 7, s.proposals[0][2])]
    assert s.undo() and [q[:2] for q in s.proposals] == [(2, 6), (3, 7)]
    assert s.undo() and s.pairs == [(0, 0)] and len(s.proposals) == 3


def test_proposals_refusals():
    s = MarkerSession(10, 20, markers=[[1, 2]])
    with pytest.raises(InputError, match=r"there is no proposal 0: 0 proposals are waiting"):
        s.accept()
    with pytest.raises(InputError, match=r"proposals: marker 0: target vertex 20 is out of range"):
        s.propose([[0, 20]])
    with pytest.raises(InputError, match=r"confidences: marker 0 has confidence 2\.0, outside \[0, 1\]"):
        s.propose([[0, 3]], [2.0])
    s.propose([[1, 3], [4, 2], [5, 6]], [0.9, 0.9, 0.9])
    with pytest.raises(InputError, match=r"source vertex 1 is already in pair 0 \(1 ↔ 2\)"):
        s.accept(0)
    with pytest.raises(InputError, match=r"target vertex 2 is already in pair 0"):
        s.accept(1)
    assert len(s.proposals) == 3 and s.pairs == [(1, 2)]  # a refused accept changes nothing
    with pytest.raises(InputError, match="there is no proposal 3"):
        s.reject(3)


def test_accept_all_takes_confident_free_pairs_in_one_step():
    s = MarkerSession(10, 20, markers=[[1, 2]])
    s.propose([[0, 3], [4, 5], [1, 6], [7, 8], [9, 9]], [0.9, 0.4, 0.95, np.nan, 0.5])
    assert s.accept_all(0.5) == 2  # (1, 6) clashes with the pair (1, 2); 0.4 and NaN are too low
    assert s.pairs == [(1, 2), (0, 3), (9, 9)]
    assert [q[:2] for q in s.proposals] == [(4, 5), (1, 6), (7, 8)]
    assert s.accept_all(0.99) == 0 and s.undo() and s.pairs == [(1, 2)]  # one undo for the step
    assert s.accept_all() == 4 and len(s.proposals) == 1  # without a threshold, NaN counts too


def test_load_proposals_from_a_file(tmp_path):
    p = tmp_path / "proposed.txt"
    write_markers(p, [[1, 2], [3, 4]], confidences=[0.25, 0.75])
    s = MarkerSession(10, 20)
    assert s.load_proposals(p) == 2 and s.pairs == []
    assert s.proposals == [(1, 2, 0.25), (3, 4, 0.75)]
    q = tmp_path / "plain.txt"
    q.write_text("2 3\n4 5\n")
    assert s.load_proposals(q, one_based=True) == 2
    assert [x[:2] for x in s.proposals] == [(1, 2), (3, 4)] and all(np.isnan(x[2]) for x in s.proposals)
    with pytest.raises(InputError, match="source vertex 30 is out of range"):
        MarkerSession(10, 20).load_proposals(_write(tmp_path / "bad.txt", "30 1\n"))


def _write(path, text):
    path.write_text(text)
    return path
