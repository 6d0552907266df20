"""The whole pipeline on the paper's own data (bundled in assets/), against the paper's results.

camel-NN is Sumner & Popović's transfer of horse-NN, so these are end-to-end accuracy checks. The
tolerances are the acceptance bounds, ÷ the bounding-box diagonal of each camel-NN, after removing
the best translation; the numbers measured when they were set are in the comments.
"""

from __future__ import annotations

import numpy as np
import pytest

from deftransfer import datasets
from deftransfer import geometry as geo
from deftransfer.correspondence import compute_correspondence
from deftransfer.markers import read_markers
from deftransfer.transfer import DeformationTransfer

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def horse():
    return datasets.load_horse()


@pytest.fixture(scope="module")
def camel():
    return datasets.load_camel()


def errors(out, ref, V_ref):
    return geo.pose_errors(out, ref)


def test_external_triangle_pairs_solver_is_exact(horse, camel):
    """With another implementation's triangle pairs the error is the correspondence's: our two
    formulations on two different Cholesky backends agree to round-off."""
    P = datasets.triangle_pairs_horse_camel()
    a = DeformationTransfer(horse.V, horse.F, camel.V, camel.F, P).transfer(horse.poses)
    b = DeformationTransfer(
        horse.V, horse.F, camel.V, camel.F, P, formulation="paper", backend="scipy"
    ).transfer(horse.poses)
    diag = geo.bounding_box_diagonal(camel.V)
    assert np.abs(a - b).max() / diag < 1e-8  # measured 1.5e-12
    rms, mx = errors(a, camel.poses, camel.V)
    # One-sided: the error is the correspondence's (these pairs are another implementation's, not the
    # paper's; measured 0.0175), so only an upper bound says something about the solver.
    assert rms.mean() <= 0.022


def test_markers_to_transfer_reproduces_the_paper(horse, camel):
    M = read_markers(datasets.marker_path("Golevka/horse_camel.cons"))
    res = compute_correspondence(horse.V, horse.F, camel.V, camel.F, M)
    assert res.coverage_target > 0.99
    dt = DeformationTransfer(horse.V, horse.F, camel.V, camel.F, res.pairs)
    rms, mx = errors(dt.transfer(horse.poses), camel.poses, camel.V)
    # Acceptance: mean RMS <= 0.010 and mean max <= 0.030 (measured 0.0090 and 0.0238).
    assert rms.mean() <= 0.010
    assert mx.mean() <= 0.030
    # Doing nothing is far worse: the comparison means something.
    rms0, _ = errors(np.broadcast_to(camel.V, camel.poses.shape), camel.poses, camel.V)
    assert rms0.mean() > 10 * rms.mean()


def test_automatic_markers_reproduce_the_paper(horse, camel):
    """No marker file: the proposed markers' correspondence transfers horse-01..10 as close to the
    paper's camels as the hand-placed markers are required to (the same one-sided bounds as above)."""
    from deftransfer.landmarks import correspond_auto

    auto = correspond_auto(horse.V, horse.F, camel.V, camel.F)
    assert auto.proposal.reliable and auto.proposal.part is None
    dt = DeformationTransfer(horse.V, horse.F, camel.V, camel.F, auto.pairs)
    rms, mx = errors(dt.transfer(horse.poses), camel.poses, camel.V)
    # Acceptance: mean RMS <= 0.010 and mean max <= 0.030 (measured 0.0080 and 0.0205).
    assert rms.mean() <= 0.010
    assert mx.mean() <= 0.030


def test_rest_pose_and_gallop_are_finite(horse, camel):
    P = datasets.triangle_pairs_horse_camel()
    dt = DeformationTransfer(horse.V, horse.F, camel.V, camel.F, P)
    assert np.abs(dt.transfer(horse.V) - camel.V).max() < 1e-9
    out = dt.transfer(horse.gallop)
    assert out.shape == (48,) + camel.V.shape and np.isfinite(out).all()
    # Identical source frames (04 and 28) give identical results.
    assert np.array_equal(out[3], out[27])
