"""Trust in a correspondence: the markers' fit against random pairs, the readings it recognises
(shuffled, one-based, swapped), the share held at rest, and the refusals on the command line."""

from __future__ import annotations

import numpy as np
import pytest

from _meshes import icosphere, random_rotation
from deftransfer import datasets
from deftransfer import plausibility as pl
from deftransfer.cli import main
from deftransfer.io import write_mesh
from deftransfer.markers import read_markers, write_markers


@pytest.fixture(scope="module")
def animals():
    h, c = datasets.load_horse(), datasets.load_camel()
    return h, c, read_markers(datasets.marker_path("Golevka/horse_camel.cons"))


def test_fit_is_zero_for_a_similarity_and_invariant_under_one(rng):
    V, _ = icosphere(3)
    V = V + 0.05 * rng.normal(size=V.shape)
    M = np.c_[np.arange(0, len(V), 7), np.arange(0, len(V), 7)]
    R = random_rotation(rng)
    exact = pl.marker_fit(V, 3.0 * V @ R.T + [1.0, -2.0, 4.0], M)
    assert exact.residual < 1e-12 and exact.ratio < 1e-10
    W = V + 0.1 * rng.normal(size=V.shape)  # a different shape of the same layout
    a = pl.marker_fit(V, W, M)
    b = pl.marker_fit(V, 0.5 * W - 7.0, M)  # the target moved and scaled: residuals are ÷ its diagonal
    assert np.isclose(a.ratio, b.ratio, rtol=1e-9) and np.isclose(a.residual, b.residual, rtol=1e-9)
    assert np.isclose(pl.marker_fit(V, W @ R.T, M).ratio, a.ratio, rtol=1e-9)  # and rotated: the same ratio
    assert 0.0 < a.ratio < 0.5


def test_random_pairs_fit_like_random_pairs(rng):
    V, _ = icosphere(3)
    M = np.c_[rng.choice(len(V), 60, replace=False), rng.choice(len(V), 60, replace=False)]
    assert pl.marker_fit(V, V, M).ratio > pl.SHUFFLED_RATIO


def test_the_paper_markers_pass_and_broken_readings_are_named(animals):
    h, c, M = animals
    for name in (
        "Golevka/horse_camel.cons",
        "hx-w/markers.txt",
        "kyle-gh/horse_camel_vert.corr",
        "yeduk3/marker-horse-camel.txt",
    ):
        fit, problems = pl.check_markers(h.V, c.V, read_markers(datasets.marker_path(name)))
        assert problems == [] and fit.ratio < 0.25, (name, fit)
    S = M.copy()
    S[:, 1] = np.random.default_rng(5).permutation(S[:, 1])
    assert "shuffled" in pl.check_markers(h.V, c.V, S)[1][0]
    assert "one-based but were read as zero-based" in pl.check_markers(h.V, c.V, M + 1)[1][0]
    assert "zero-based but were read as one-based" in pl.check_markers(h.V, c.V, M - 1, one_based=True)[1][0]


def test_swapped_meshes_are_named_when_both_orders_fit(rng):
    Vs, _ = icosphere(3)
    perm = rng.permutation(len(Vs))  # target vertex perm[i] is source vertex i, stretched
    Vt = np.empty_like(Vs)
    Vt[perm] = Vs * [1.2, 0.9, 1.0]
    idx = rng.choice(len(Vs), 40, replace=False)
    M = np.c_[idx, perm[idx]]
    assert pl.check_markers(Vs, Vt, M)[1] == []
    problems = pl.check_markers(Vs, Vt, M[:, ::-1])[1]
    assert problems and "other way round" in problems[0]


def test_held_at_rest_share_is_the_unmatched_area():
    V, F = icosphere(2)
    P = np.c_[np.arange(len(F)), np.arange(len(F))]
    assert pl.held_at_rest_share(V, F, P, len(F)) == 0.0
    cen = V[F].mean(axis=1)
    keep = cen[:, 2] > -0.2  # a deep cap unmatched: a region, held at rest
    share = pl.held_at_rest_share(V, F, P[keep], len(F))
    from deftransfer.geometry import double_areas

    a = double_areas(V, F)
    assert np.isclose(share, a[~keep].sum() / a.sum())


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


@pytest.mark.slow
def test_cli_refuses_shuffled_and_one_based_markers_unless_forced(animals, tmp_path, capsys):
    h, c, M = animals
    write_mesh(tmp_path / "horse.obj", h.V, h.F)
    write_mesh(tmp_path / "camel.obj", c.V, c.F)
    S = M.copy()
    S[:, 1] = np.random.default_rng(2).permutation(S[:, 1])
    write_markers(tmp_path / "shuffled.txt", S)
    np.savetxt(tmp_path / "one.txt", M + 1, fmt="%d")  # as another tool writes a one-based file
    base = ("correspond", tmp_path / "horse.obj", tmp_path / "camel.obj", "-q")
    code, err = _run(capsys, *base, "--markers", tmp_path / "shuffled.txt", "-o", tmp_path / "a.npz")
    assert (
        code == 2
        and err.count("\n") == 1
        and "markers look shuffled" in err
        and not (tmp_path / "a.npz").exists()
    )
    code, err = _run(capsys, *base, "--markers", tmp_path / "one.txt", "-o", tmp_path / "b.npz")
    assert code == 2 and "--one-based" in err and not (tmp_path / "b.npz").exists()
    code, err = _run(
        capsys, *base, "--markers", tmp_path / "one.txt", "--one-based", "-o", tmp_path / "c.npz"
    )
    assert code == 0 and (tmp_path / "c.npz").exists()
    code, err = _run(
        capsys, *base[:-1], "--markers", tmp_path / "shuffled.txt", "--force", "-o", tmp_path / "d.npz"
    )
    assert code == 0 and "warning: markers look shuffled" in err and (tmp_path / "d.npz").exists()
    code, err = _run(
        capsys, "correspond", tmp_path / "camel.obj", tmp_path / "horse.obj", "-q",
        "--markers", datasets.marker_path("Golevka/horse_camel.cons"), "-o", tmp_path / "e.npz",
    )  # fmt: skip
    assert code == 2 and "source and target meshes look swapped" in err and not (tmp_path / "e.npz").exists()


@pytest.mark.slow
def test_the_measures_are_stored_in_the_file(animals, tmp_path, capsys):
    from deftransfer.io import load_correspondence

    h, c, M = animals
    write_mesh(tmp_path / "horse.obj", h.V, h.F)
    write_mesh(tmp_path / "camel.obj", c.V, c.F)
    code, err = _run(
        capsys, "correspond", tmp_path / "horse.obj", tmp_path / "camel.obj",
        "--markers", datasets.marker_path("kyle-gh/horse_camel_vert.corr"), "-o", tmp_path / "c.npz",
    )  # fmt: skip
    assert code == 0 and "plausibility: coverage" in err
    m = load_correspondence(tmp_path / "c.npz").params["plausibility"]
    assert m["coverage_target"] > 0.9 and m["held_at_rest"] < 0.05 and m["marker_ratio"] < 0.25
