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
