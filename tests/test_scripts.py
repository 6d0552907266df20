"""The benchmark and figure scripts' arithmetic: growth exponents and the scaling figure.

Timings are never asserted (they are measured by the scripts, not by tests); what is tested is that
the fitted exponent of time ∝ faces^k is recovered from exact power laws, and that the scaling figure
is made from a benchmark JSON and refused without one.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _load(name):
    if str(SCRIPTS) not in sys.path:
        sys.path.insert(0, str(SCRIPTS))
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("k", [0.5, 1.0, 1.37])
def test_growth_exponent_of_a_power_law(k):
    x = np.array([4.4e4, 1.75e5, 7.0e5])
    y = 3e-6 * x**k
    assert abs(_load("bench")._slope(x, y) - k) < 1e-12


def test_scaling_figure_from_a_benchmark_json(tmp_path):
    pytest.importorskip("matplotlib")
    faces = [44000, 176000, 704000]
    doc = {
        "correspond": [{"faces_tgt": f, "time_s": 1e-5 * f**1.1} for f in faces],
        "transfer": [
            {
                "faces_tgt": f,
                "formulation": "gradient",
                "backend": "cholespy",
                "assembly_s": 3e-6 * f,
                "factor_s": 2e-6 * f**1.1,
                "per_pose_s": 6e-8 * f,
            }
            for f in faces
        ],
    }
    (tmp_path / "bench.json").write_text(json.dumps(doc))
    fp = _load("fig_performance")
    assert fp.main(["--scaling", str(tmp_path / "bench.json"), "--out", str(tmp_path)]) == 0
    assert (tmp_path / "fig_scaling.png").stat().st_size > 10_000
    assert fp.main(["--out", str(tmp_path / "none")]) == 2
    (tmp_path / "bad.json").write_text(json.dumps({"correspond": []}))
    assert fp.main(["--scaling", str(tmp_path / "bad.json"), "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad" / "fig_scaling.png").exists()


def test_carry_reproduces_poses_at_their_own_vertices_and_interpolates(rng):
    """Poses carried onto a surface's own vertices are the poses; onto edge midpoints, the mean of the
    two ends (barycentric coordinates on the closest triangle)."""
    from _meshes import icosphere

    V, F = icosphere(2)
    X = V[None] + rng.normal(scale=0.05, size=(3, len(V), 3))
    c = _load("_carry")
    face, bary = c.closest_barycentrics(V, F, V)
    assert np.allclose(c.carry(X, F, face, bary), X, atol=1e-9)
    mid = 0.5 * (V[F[:, 0]] + V[F[:, 1]])
    face, bary = c.closest_barycentrics(V, F, mid)
    assert np.allclose(c.carry(X, F, face, bary), 0.5 * (X[:, F[:, 0]] + X[:, F[:, 1]]), atol=1e-9)


def test_reshaped_horses_keep_the_body_and_do_not_fold():
    """validate_proportions.reshape: factors 1 change nothing; every case keeps each triangle facing
    the way it did (no fold) and the hooves on the ground, and lowers the body (above the belly, away
    from the head) by what the legs lost: (1 − k)(0.45 − 0.1/2) of the height, the smooth step over
    the last 0.1 H below the belly shortening by half as much."""
    from deftransfer import datasets, geometry

    vp = _load("validate_proportions")
    h = datasets.load_horse()
    V, F = np.array(h.V), np.array(h.F)
    assert np.allclose(vp.reshape(V, F, 1.0, 1.0), V)
    N0 = geometry.face_normals(V, F)
    back = np.argmax(np.where(np.abs(V[:, 2]) < 0.05, V[:, 1], -np.inf))  # the top of the back, mid-body
    hoof = np.argmin(V[:, 1])
    for legs, head in vp.CASES.values():
        W = vp.reshape(V, F, legs, head)
        assert np.all(np.sum(geometry.face_normals(W, F) * N0, axis=1) > 0)
        drop = (1 - legs) * 0.40 * np.ptp(V[:, 1])
        assert np.allclose(W[back], V[back] - [0, drop, 0], atol=1e-3 * np.ptp(V[:, 1]))
        assert abs(W[hoof, 1] - W[:, 1].min()) < 1e-9


def test_validation_scripts_refuse_unknown_cases(tmp_path, capsys):
    for name, arg in (("validate_proportions", "foal"), ("validate_face_variants", "upside down")):
        argv = ([] if name == "validate_proportions" else [str(tmp_path)]) + ["--only", arg]
        assert _load(name).main(argv + ["--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: --only") and not (tmp_path / "out").exists()
