"""Face → head on the paper's data (``../shared/data`` beside the checkout, skipped without it): the
acceptance bounds.

The four captured expressions, markers → correspondence → transfer with default settings, against
the paper's own heads. One-sided bounds (measured when they were set: mean RMS 0.0031, max 0.0178,
moving-part error 0.223; see docs/results.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from _data import SHARED_DATA as DATA
from _data import needs_shared

pytestmark = [pytest.mark.slow, needs_shared("sumner-head-poses"), needs_shared("sumner-face-poses-rescaled")]


EXPRESSIONS = ("01-anger", "03-fury", "04-grin", "05-laugh")


def test_face_to_head_defaults_meet_the_bounds():
    from deftransfer import geometry as geo
    from deftransfer.correspondence import compute_correspondence
    from deftransfer.io import read_mesh, read_poses
    from deftransfer.markers import read_markers
    from deftransfer.transfer import DeformationTransfer

    face, head = DATA / "sumner-face-poses-rescaled", DATA / "sumner-head-poses"
    V_s, F_s = read_mesh(face / "face-reference.obj")
    V_t, F_t = read_mesh(head / "head-reference.obj")
    X = read_poses([face / f"face-{e}.obj" for e in EXPRESSIONS], V_s, F_s)
    G = read_poses([head / f"head-{e}.obj" for e in EXPRESSIONS], V_t, F_t)
    M = read_markers(DATA / "markers" / "guyafeng" / "face_head_40.txt", n_source=len(V_s), n_target=len(V_t))
    dt = DeformationTransfer(V_s, F_s, V_t, F_t, compute_correspondence(V_s, F_s, V_t, F_t, M).pairs)
    Y = dt.transfer(X)
    rms, mx = geo.pose_errors(Y, G)
    mov = geo.moving_part_error(Y, G, V_t)
    rms0, _ = geo.pose_errors(np.broadcast_to(V_t, G.shape), G)
    assert rms.mean() <= 0.0085 and mx.mean() <= 0.028 and mov.mean() <= 0.30
    assert np.all(rms < rms0)  # every expression better than leaving the head at rest
    assert dt.report.n_held_vertices > 0 and np.all(dt.last_replaced > 0)
