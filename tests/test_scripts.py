"""The scripts under scripts/ run: each benchmark and figure script once on a small input.

Nothing else runs them, so without these a change to the package would break them silently. Each
runs with its ``--smoke`` flag (one round, the paper's size, small images) and must write its table
and JSON (or its PNGs) with the expected structure; timings are never asserted (the scripts measure
them, not the tests). Where a script's output holds a mathematical fact it is checked: the
residuals of the solves, two copies of one package giving the same transfer bit for bit, the exact
growth exponent of a power law. Scripts that need the full data find it at ``../shared/data``
beside the checkout and are skipped without it.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deftransfer.devtools import growth_exponent, shared_data

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"
SRC = ROOT / "src"
DATA = ROOT.parent / "shared" / "data"
GROUPS = ("benchmarks", "validation", "figures", "assets")


def _load(group: str, name: str):
    """scripts/GROUP/NAME.py as a module (nothing put on sys.path: the scripts need no path tricks)."""
    spec = importlib.util.spec_from_file_location(f"_script_{name}", SCRIPTS / group / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def _run(group: str, name: str, *args, timeout: float = 600) -> subprocess.CompletedProcess:
    """``python scripts/GROUP/NAME.py ARGS`` in a fresh process, as a user runs it."""
    cmd = [sys.executable, str(SCRIPTS / group / f"{name}.py"), *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def _report(out: Path, stem: str) -> tuple[str, dict]:
    """The Markdown table and the JSON a script wrote as ``out/stem.md`` / ``.json``."""
    text = (out / f"{stem}.md").read_text()
    assert text.count("|") > 10, f"{stem}.md has no table"
    return text, json.loads((out / f"{stem}.json").read_text())


def test_every_script_is_in_a_group_and_has_a_usage_line():
    loose = sorted(p.name for p in SCRIPTS.glob("*.py"))
    assert not loose, f"scripts outside the groups {GROUPS}: {loose}"
    for p in SCRIPTS.glob("*/*.py"):
        assert p.parent.name in GROUPS, p
        assert f"python scripts/{p.parent.name}/{p.name}" in p.read_text(), f"{p}: no usage line"
        assert "sys.path" not in p.read_text(), f"{p}: a path trick"


def _private_uses(tree: ast.AST) -> list[str]:
    """What a script takes of the package's private parts: ``deftransfer._x`` modules, ``_names``
    imported from deftransfer, and ``._attr`` read off a name bound to one of the package's modules."""
    found, bound = [], set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "deftransfer":
            parts = node.module.split(".")[1:] + [a.name for a in node.names]
            found += [f"{node.module}: {p}" for p in parts if p.startswith("_")]
            bound |= {a.asname or a.name for a in node.names}
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "deftransfer":
                    found += [a.name for p in a.name.split(".") if p.startswith("_")]
                    bound.add(a.asname or a.name.split(".")[0])
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and node.attr.startswith("_")
            and not node.attr.startswith("__")
            and isinstance(node.value, ast.Name)
            and node.value.id in bound
        ):
            found.append(f"{node.value.id}.{node.attr}")
    return found


def test_scripts_use_only_the_public_api():
    """No script imports a private module or name of the package or reads a private attribute of one
    of its modules (the scripts are not tested against the package's internals)."""
    bad = {
        p.relative_to(SCRIPTS).as_posix(): u
        for p in sorted(SCRIPTS.glob("*/*.py"))
        if (u := _private_uses(ast.parse(p.read_text())))
    }
    assert not bad, bad
    sample = "from deftransfer import _native as nat\nfrom deftransfer import datasets\ndatasets._x(nat)\n"
    assert _private_uses(ast.parse(sample)) == ["deftransfer: _native", "datasets._x"]


def test_shared_data_is_found_beside_the_checkout():
    assert shared_data() == (DATA if DATA.is_dir() else None)


@pytest.mark.parametrize("k", [0.5, 1.0, 1.37])
def test_growth_exponent_of_a_power_law(k):
    x = np.array([4.4e4, 1.75e5, 7.0e5])
    assert abs(growth_exponent(x, 3e-6 * x**k) - k) < 1e-12


# -- benchmarks ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bench_smoke(tmp_path_factory):
    """``bench.py --smoke`` once for the module: its output folder and JSON."""
    out = tmp_path_factory.mktemp("bench")
    assert _load("benchmarks", "bench").main(["--smoke", "--out", str(out)]) == 0
    return out, json.loads((out / "bench.json").read_text())


@pytest.mark.slow
def test_bench_writes_every_table(bench_smoke):
    out, doc = bench_smoke
    text, _ = _report(out, "bench")
    for head in ("## Correspondence", "## Transfer", "## The limit", "## Against the goals", "## Growth"):
        assert head in text
    (c,) = doc["correspond"]
    assert c["faces_tgt"] == 43814 and c["n_solves"] == 3 and 0 < c["closest_s"] < c["time_s"]
    assert len(doc["transfer"]) == 1 and doc["transfer"][0]["kernels"] in ("native", "numpy")
    (r,) = doc["transfer"]
    assert r["n_poses"] == 48 and 20_000 < r["n_unknowns"] <= 21887  # at most every camel vertex
    assert all(r[f"{s}_per_pose_s"] > 0 for s in ("stack", "rhs", "solve", "finish"))
    assert doc["naive"][0]["per_pose_s"] > 0 and doc["cli"][0]["per_pose_s"] > 0
    (lim,) = doc["limit"]
    assert lim["n"] < r["n_unknowns"] < lim["nnz_L"]  # anchored: fewer unknowns; the factor fills in


@pytest.mark.slow
def test_fig_performance_from_the_benchmark(bench_smoke, tmp_path):
    out, _ = bench_smoke
    assert (
        _run("figures", "fig_performance", "--bench", out / "bench.json", "--out", tmp_path).returncode == 0
    )
    assert (tmp_path / "fig_performance.png").stat().st_size > 10_000
    assert not (tmp_path / "fig_scaling.png").exists()  # one size: no growth to plot


def test_fig_performance_scaling_from_a_benchmark_json(tmp_path):
    pytest.importorskip("matplotlib")
    faces = [44000, 176000, 704000]
    row = {"formulation": "gradient", "backend": "cholmod", "kernels": "native", "setup_s": 0.1}
    doc = {
        "correspond": [{"faces_tgt": f, "time_s": 1e-5 * f**1.1} for f in faces],
        "transfer": [
            {**row, "faces_tgt": f, "assembly_s": 3e-6 * f, "factor_s": 2e-6 * f**1.1, "per_pose_s": 6e-8 * f}
            for f in faces
        ],
        "naive": [{"per_pose_s": 0.2}],
    }
    (tmp_path / "bench.json").write_text(json.dumps(doc))
    fp = _load("figures", "fig_performance")
    assert fp.main(["--bench", str(tmp_path / "bench.json"), "--out", str(tmp_path)]) == 0
    assert (tmp_path / "fig_scaling.png").stat().st_size > 10_000
    assert (tmp_path / "fig_performance.png").stat().st_size > 10_000
    assert fp.main(["--out", str(tmp_path / "none")]) == 2
    (tmp_path / "bad.json").write_text(json.dumps({"correspond": []}))
    assert fp.main(["--bench", str(tmp_path / "bad.json"), "--out", str(tmp_path / "bad")]) == 2
    assert not (tmp_path / "bad").exists()


def test_bench_transfer_stages(tmp_path):
    bt = _load("benchmarks", "bench_transfer")
    assert bt.main(["--smoke", "--pairs", "bundled", "--out", str(tmp_path)]) == 0
    text, doc = _report(tmp_path, "bench_transfer")
    configs = (bt.CONFIGS[0], bt.CONFIGS[3])  # the smoke run's: compiled on all CPUs, numpy on one
    assert set(doc["median"]) == {name for name, _, _ in configs}
    for name, native, one_cpu in configs:
        (run,) = doc["runs"][name]
        assert name in text and (run["cpus"] == 1) == (one_cpu or len(os.sched_getaffinity(0)) == 1)
        assert run["kernels"] == "numpy" or native
        assert all(run[f"{s}_per_pose_s"] > 0 for s in ("stack", "rhs", "solve", "finish"))


def test_bench_transfer_robust(tmp_path):
    bt = _load("benchmarks", "bench_transfer")
    assert bt.main(["--smoke", "--robust", "--pairs", "bundled", "--out", str(tmp_path)]) == 0
    _, doc = _report(tmp_path, "bench_robust")
    assert len(doc["replaced"]) == doc["n_poses"] == 48 and doc["ratio"] > 0


def test_bench_compare_two_copies_give_the_same_transfer(tmp_path):
    bc = _load("benchmarks", "bench_compare")
    assert bc.main(["--src", f"a={SRC}", "--src", f"b={SRC}", "--smoke", "--out", str(tmp_path)]) == 0
    text, doc = _report(tmp_path, "bench_compare")
    (a,), (b,) = doc["runs"]["a"], doc["runs"]["b"]
    assert a["result_digest"] == b["result_digest"]  # the same code and inputs: the same transfer
    assert a["package"] == b["package"] == str(SRC / "deftransfer" / "__init__.py")
    assert "(1." in text or "(0." in text  # b's ratios to a
    assert bc.main(["--src", "nope", "--out", str(tmp_path)]) == 2


@pytest.mark.slow
def test_bench_levels_libraries_give_the_same_poses(tmp_path):
    p = _run("benchmarks", "bench_levels", "--smoke", "--out", tmp_path)
    if p.returncode == 2 and "not available" in p.stderr:
        pytest.skip("no compiled kernels built here")
    assert p.returncode == 0, p.stderr
    _, doc = _report(tmp_path, "bench_levels")
    assert {doc["reference"], "numpy"} <= set(doc["median"])
    assert all(len(v) == doc["rounds"] == 2 for v in doc["wall_ms"].values())
    assert max(doc["spread"].values()) <= 1e-12  # every library solves to the same poses


def test_bench_tricks_copies_without_each_trick_give_the_same_poses(tmp_path):
    p = _run("benchmarks", "bench_tricks", "--smoke", "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    _, doc = _report(tmp_path, "bench_tricks")
    assert set(doc["tricks"]) == set(_load("benchmarks", "bench_tricks").TRICKS)
    for r in doc["tricks"].values():
        assert r["max_difference"] == 0.0  # a trick changes the speed, not one bit of the poses


def test_bench_tricks_edits_only_its_copy_and_refuses_an_edit_that_no_longer_applies(tmp_path, monkeypatch):
    bt = _load("benchmarks", "bench_tricks")
    pkg = SRC / "deftransfer"
    for name, t in bt.TRICKS.items():
        text = (bt.edited_copy(name, pkg, tmp_path / name) / "deftransfer" / t.file).read_text()
        assert all(old not in text and new in text for old, new in t.edits)
        assert all((pkg / t.file).read_text().count(old) == 1 for old, _ in t.edits)
    monkeypatch.setitem(bt.TRICKS, "gone", bt.Trick("native", "transfer.py", [("no such line", "")]))
    with pytest.raises(SystemExit, match="gone: the edit no longer applies"):
        bt.edited_copy("gone", pkg, tmp_path / "gone")


def test_bench_closest(tmp_path):
    assert _load("benchmarks", "bench_closest").main(["--smoke", "--out", str(tmp_path)]) == 0
    _, doc = _report(tmp_path, "bench_closest")
    for kind in ("compiled", "libigl"):
        (r,) = doc["rounds"][kind]
        assert 0 < r["closest_s"] < r["total_s"] and r["pairs"] > 40_000


def test_bench_solve_residuals(tmp_path):
    assert _load("benchmarks", "bench_solve").main(["--smoke", "--out", str(tmp_path)]) == 0
    _, doc = _report(tmp_path, "bench_solve")
    s = doc["systems"]["camel"]
    assert s["n"] == 21886 and {"cholespy", "scipy"} <= {r["backend"] for r in s["backends"]}
    for r in s["backends"]:
        assert r["max_rel_residual"] < 1e-8, r["backend"]  # every backend solves K X = B
        assert set(r["solve_per_column_s"]) == {"3", "16"}


@pytest.mark.slow
def test_bench_formats(tmp_path):
    pytest.importorskip("pxr")
    assert _run("benchmarks", "bench_formats", "--smoke", "--out", tmp_path).returncode == 0
    text, doc = _report(tmp_path, "bench_formats")
    assert set(doc["runs"]) == {
        "OBJ in -> OBJ out",
        "npz in -> USD out",
        "USD in -> USD out",
        "npz in -> npz out",
    }
    assert all(len(v) == 1 for v in doc["runs"].values()) and doc["meta"]["n_frames"] == 4


@pytest.mark.slow
def test_bench_batch(tmp_path):
    pytest.importorskip("distributed")
    p = _run("benchmarks", "bench_batch", "--smoke", "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    _, doc = _report(tmp_path, "bench_batch")
    assert doc["poses"] == 2 * 4 and [r["workers"] for r in doc["runs"]] == [1, 2]
    assert set(doc["targets"]) == {"camel", "camel-sub"}


@pytest.mark.slow
def test_bench_batch_read_only(tmp_path):
    pytest.importorskip("pxr")
    p = _run("benchmarks", "bench_batch", "--smoke", "--read-only", "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    _, doc = _report(tmp_path, "bench_batch_read")
    assert set(doc["formats"]) == {"npz", "usdc", "usda", "npz (compressed)"}


# -- figures ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def egl():
    """Skip unless polyscope renders headless here (EGL)."""
    pytest.importorskip("polyscope")
    pytest.importorskip("matplotlib")
    code = "from deftransfer import viz; viz.init('openGL3_egl')"
    if subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120).returncode:
        pytest.skip("no headless OpenGL (EGL) for polyscope")


@pytest.mark.parametrize(
    "name, pngs",
    [
        ("fig_gallop", ["fig_gallop.png"]),
        ("fig_correspondence", ["fig_correspondence.png"]),
        ("fig_error", ["fig_error.png"]),
        ("fig_views", ["view_meshes.png", "view_matches.png", "view_transforms.png"]),
    ],
)
def test_rendered_figure(name, pngs, egl, tmp_path):
    p = _run("figures", name, "--smoke", "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    for png in pngs:
        assert (tmp_path / png).stat().st_size > 1_000, png


@pytest.mark.slow
def test_fig_landmarks(tmp_path):
    pytest.importorskip("matplotlib")
    assert _run("figures", "fig_landmarks", "--smoke", "--out", tmp_path).returncode == 0
    assert (tmp_path / "fig_landmarks.png").stat().st_size > 10_000


# -- with the full data ----------------------------------------------------------------------------
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"needs the full data at {DATA}")


@pytest.mark.slow
@needs_data
def test_fig_faces(egl, tmp_path):
    p = _run("figures", "fig_faces", "--data", DATA, "--tile", "80", "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "fig_faces.png").stat().st_size > 10_000


@pytest.mark.slow
@needs_data
def test_validate_paper_against_the_paper(tmp_path):
    assert _load("validation", "validate_paper").main([str(DATA), "--out", str(tmp_path)]) == 0
    _, doc = _report(tmp_path, "validate_paper")
    assert len(doc["rms"]) == 10 and doc["mean_rms"] < 0.0095 and doc["mean_max"] < 0.025
    assert doc["mean_rms"] < 0.2 * np.mean(doc["baseline_rms"])  # far better than doing nothing


@pytest.mark.slow
@needs_data
def test_validate_faces_against_the_paper(tmp_path):
    assert _load("validation", "validate_faces").main([str(DATA), "--out", str(tmp_path)]) == 0
    _, doc = _report(tmp_path, "validate_faces")
    assert doc["expressions"] == ["01-anger", "03-fury", "04-grin", "05-laugh"]
    assert doc["mean_rms"] < 0.004 and doc["mean_moving"] < 0.25
    assert doc["mean_moving"] < np.mean(doc["baseline_moving"])


def test_validation_refuses_a_missing_data_folder(tmp_path, capsys):
    for name in ("validate_paper", "validate_faces"):
        assert (
            _load("validation", name).main([str(tmp_path / "nothing"), "--out", str(tmp_path / "out")]) == 2
        )
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:"), err
    assert not (tmp_path / "out").exists()


def test_carry_reproduces_poses_at_their_own_vertices_and_interpolates(rng):
    """Poses carried onto a surface's own vertices are the poses; onto edge midpoints, the mean of the
    two ends (barycentric coordinates on the closest triangle)."""
    from _meshes import icosphere

    V, F = icosphere(2)
    X = V[None] + rng.normal(scale=0.05, size=(3, len(V), 3))
    from deftransfer import devtools as c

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

    vp = _load("validation", "validate_proportions")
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
        assert _load("validation", name).main(argv + ["--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: --only") and not (tmp_path / "out").exists()


# -- the scripts added later: each once on a small input ------------------------------------------
def test_scripts_find_the_checkout():
    """The scripts that write into the checkout by default find it two folders up (scripts/GROUP/)."""
    assert _load("assets", "make_assets").REPO == ROOT
    assert (_load("assets", "build_blender_extension").ROOT / "pyproject.toml").is_file()


def test_bench_normals(tmp_path):
    assert _load("benchmarks", "bench_normals").main(["--smoke", "--out", str(tmp_path)]) == 0
    _, doc = _report(tmp_path, "bench_normals")
    assert doc["repeats"] == 1 and doc["vertices"] == 21887 and len(doc["rows"]) == 5
    assert all(r["with_s"] > 0 for r in doc["rows"])


@pytest.mark.slow
def test_bench_backends(tmp_path):
    pytest.importorskip("cvxopt")
    assert _load("benchmarks", "bench_backends").main(["--smoke", "--out", str(tmp_path)]) == 0
    _, doc = _report(tmp_path, "bench_backends")
    assert [r["config"] for r in doc["rows"]] == ["cvxopt", "core", "core, cholespy"]
    assert [r["backend"] for r in doc["rows"]] == ["cholmod", "cholmod", "cholespy"]
    assert all(r["per_pose_s"] > 0 for r in doc["rows"])


@pytest.mark.slow
def test_blender_scripts(tmp_path):
    pytest.importorskip("bpy")
    p = _run("benchmarks", "bench_blender", "--smoke", "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "blender.md").read_text().count("|") > 10
    p = _run("figures", "fig_blender", "--smoke", "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "blender_gallop.png").stat().st_size > 10_000


def test_validate_paper_smoke_on_the_bundled_data(tmp_path):
    assert _load("validation", "validate_paper").main(["--smoke", "--out", str(tmp_path)]) == 0
    _, doc = _report(tmp_path, "validate_paper")
    assert doc["frames"] == ["01", "02"]
    assert doc["mean_rms"] < 0.5 * np.mean(doc["baseline_rms"])  # a short schedule, still far better


def test_validate_spikes_smoke_the_robust_check_holds_the_spikes(tmp_path):
    assert _load("validation", "validate_spikes").main(["--smoke", "--out", str(tmp_path)]) == 0
    _, doc = _report(tmp_path, "validate_spikes")
    s = doc["sets"]
    assert s["clean"]["max_from_clean"] == 0 and s["clean"]["replaced"] == 0
    for name in ("spikes along the normal", "spikes in random directions"):
        assert s[name]["replaced"] > 0
        assert s[name]["max_from_clean"] < 0.2 * s[f"{name} (no robust check)"]["max_from_clean"]


@pytest.mark.slow
def test_validate_remesh_smoke(tmp_path):
    assert _load("validation", "validate_remesh").main(["--smoke", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "validate_remesh.json").read_text())
    assert [r["name"] for r in rows][0] == "direct" and len(rows) == 2
    assert rows[0]["mean_rms"] < 0.0095  # the direct correspondence: the paper's level (docs/results.md)


@pytest.mark.slow
def test_validate_proportions_smoke(tmp_path):
    assert _load("validation", "validate_proportions").main(["--smoke", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "validate_proportions.json").read_text())
    assert [r["target"] for r in doc["rows"]] == ["child", "child, coarse"]


@pytest.mark.slow
@needs_data
def test_bundled_horse_and_camel_are_the_data_folders(tmp_path):
    from deftransfer.devtools import load_horse_camel

    a, b = load_horse_camel(), load_horse_camel(DATA)
    for k in ("V_src", "F_src", "V_tgt", "F_tgt", "poses_src", "poses_tgt", "markers"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k


@pytest.mark.slow
@needs_data
def test_fig_part_view(egl, tmp_path):
    p = _run("figures", "fig_part_view", "--data", DATA, "--smoke", "--out", tmp_path)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "view_part.png").stat().st_size > 10_000


@pytest.mark.slow
@needs_data
def test_validate_face_variants_smoke(tmp_path):
    mod = _load("validation", "validate_face_variants")
    assert mod.main([str(DATA), "--smoke", "--out", str(tmp_path)]) == 0
    (row,) = json.loads((tmp_path / "validate_face_variants.json").read_text())
    assert row["variant"] == "as given" and row["mean_moving"] < 0.3  # docs/landmarks.md: 0.214


def test_data_scripts_refuse_a_missing_data_folder(tmp_path, capsys):
    for group, name, argv in (
        ("validation", "validate_spikes", [str(tmp_path / "nothing")]),
        ("figures", "fig_part_view", ["--data", str(tmp_path / "nothing")]),
    ):
        assert _load(group, name).main(argv + ["--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error:"), err
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
@needs_data
def test_make_back_of_head_remakes_the_bundled_rest_mask(tmp_path):
    """The shipped assets/back_of_head.txt is what its recipe makes from the data, byte for byte."""
    assert _load("assets", "make_back_of_head").main([str(DATA), "--out", str(tmp_path)]) == 0
    assert (tmp_path / "back_of_head.txt").read_bytes() == (ROOT / "assets" / "back_of_head.txt").read_bytes()


@pytest.mark.slow
@needs_data
def test_blendshape_additivity(tmp_path):
    """A set (neutral + deltas) transfers as the same expressions given as poses do (the solve is
    linear in its right-hand side); a sum of two expressions is not the sum of their transfers, but
    close (the fourth vertex is the only nonlinearity)."""
    mod = _load("validation", "blendshape_additivity")
    assert mod.main(["--data", str(DATA), "--out", str(tmp_path)]) == 0
    _, doc = _report(tmp_path, "additivity")
    assert doc["set_vs_poses_max"] < 1e-12
    assert len(doc["pairs"]) == 6 and all(0 < p["relative"] < 0.5 for p in doc["pairs"])


@pytest.mark.slow
@needs_data
def test_validate_auto(tmp_path):
    """Automatic markers: horse → camel within the hand markers' bounds of the paper's camels
    (tests/test_paper.py), the face taken as the part of the head, unrelated shapes refused."""
    assert _load("validation", "validate_auto").main([str(DATA), "--out", str(tmp_path)]) == 0
    _, doc = _report(tmp_path, "validate_auto")
    hc = doc["horse_camel"]
    assert hc["reliable"] and hc["mean_rms"] <= 0.010 and hc["mean_max"] <= 0.030
    assert all(f["reliable"] and f["part"] == "source" for f in doc["face_head"])
    assert doc["unrelated"] and not any(u["reliable"] for u in doc["unrelated"])


def test_every_script_is_run_by_a_test():
    """Each script is named (quoted) by a test of this file, so none can rot unrun; the names are
    unique across the groups."""
    text = Path(__file__).read_text()
    unrun = [
        p.relative_to(SCRIPTS).as_posix() for p in sorted(SCRIPTS.glob("*/*.py")) if f'"{p.stem}"' not in text
    ]
    stems = [p.stem for p in SCRIPTS.glob("*/*.py")]
    assert len(stems) == len(set(stems))
    assert not unrun, f"scripts no test runs: {unrun}"
