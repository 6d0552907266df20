"""glTF blendshape sets: our writer's files pass the Khronos validator with no errors and read back
within float32 rounding (|Δ| ≤ 2⁻²⁴ · max|coordinate|, a factor 2 of slack); files built by hand
here (sparse, interleaved, uint16 indices, no indices, external buffer) pass the validator too and
read as the arrays they were built from; malformed files are refused with one-line errors."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

pytest.importorskip("pygltflib")

from _hostile import _doc, _glb  # noqa: E402
from _meshes import bend, icosphere  # noqa: E402
from _validators import gltf_reports  # noqa: E402
from deftransfer.errors import InputError  # noqa: E402
from deftransfer.io.gltf import read_gltf_blendshapes, write_gltf_blendshapes  # noqa: E402

F32 = 2.0**-24


def _set(rng):
    V, F = icosphere(2)
    D = np.stack([bend(V, 0.4) - V, np.zeros_like(V), 0.05 * rng.normal(size=V.shape)])
    return V, F, D, ["jawOpen", "neutral-ish (zero)", "noise 3"]


@pytest.mark.parametrize("ext", ["glb", "gltf"])
def test_round_trip(tmp_path, rng, ext):
    V, F, D, names = _set(rng)
    p = tmp_path / f"set.{ext}"
    write_gltf_blendshapes(p, V, F, D, names, meta={"source": "face.glb"})
    N, F2, D2, got, info = read_gltf_blendshapes(p)
    assert got == names and np.array_equal(F2, F) and info["meta"] == {"source": "face.glb"}
    assert np.abs(N - V).max() <= 2 * F32 * np.abs(V).max()
    assert np.abs(D2 - D).max() <= 2 * F32 * np.abs(D).max()


# ----------------------------------------------------------------------------------------------------
# hand-built files: what other exporters write
# ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw",
    [
        {"sparse": True},
        {"stride": True},
        {"index_type": "<u2"},
        {"indices": False},
    ],
    ids=["sparse", "interleaved", "uint16", "no-indices"],
)
def test_hand_built_variants_read_as_built(tmp_path, rng, kw):
    p = tmp_path / "hand.glb"
    V, F, D, names = _hand_built(p, rng, kw)
    N, F2, D2, got, _ = read_gltf_blendshapes(p)
    assert got == names and np.array_equal(F2, F)
    assert np.abs(N - V).max() <= 2 * F32 * np.abs(V).max()
    assert np.abs(D2 - D).max() <= 2 * F32 * np.abs(D).max()


def test_external_buffer_and_data_uri(tmp_path, rng):
    D = _external_and_inline(tmp_path, rng)
    a = read_gltf_blendshapes(tmp_path / "set.gltf")
    b = read_gltf_blendshapes(tmp_path / "inline.gltf")
    assert np.array_equal(a[2], b[2]) and np.abs(a[2] - D).max() <= 2 * F32 * np.abs(D).max()


def _hand_built(path, rng, kw):
    """Writes a hand-built variant ``kw`` of :func:`_doc` to ``path`` (.glb); returns what it holds."""
    V, F, D, names = _set(rng)
    D[2, 10:] = 0  # sparse targets with few entries
    if not kw.get("indices", True):  # unindexed: every triangle its own three vertices
        V, D = V[F.ravel()], D[:, F.ravel()]
        F = np.arange(V.shape[0]).reshape(-1, 3)
    path.write_bytes(_glb(*_doc(V, F, D, names, **kw)))
    return V, F, D, names


def _external_and_inline(folder, rng):
    """Writes ``set.gltf`` with its buffer in ``set.bin`` and ``inline.gltf`` with it as a data URI;
    returns the offsets they hold."""
    V, F, D, names = _set(rng)
    doc, blob = _doc(V, F, D, names, external="set.bin")
    (folder / "set.bin").write_bytes(blob)
    (folder / "set.gltf").write_text(json.dumps(doc))
    doc2 = json.loads(json.dumps(doc))
    doc2["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    (folder / "inline.gltf").write_text(json.dumps(doc2))
    return D


def test_khronos_validator_accepts_the_files_read_above(tmp_path, rng):
    """The files of the read-back tests above, made the same way, pass the Khronos validator (one run of
    node): no errors, and no warnings either on our writer's. Only this test needs node; the read-back
    tests run without it."""
    V, F, D, names = _set(rng)
    ours = [tmp_path / "set.glb", tmp_path / "set-text.gltf"]
    for p in ours:
        write_gltf_blendshapes(p, V, F, D, names, meta={"source": "face.glb"})
    hand = []
    for i, kw in enumerate([{"sparse": True}, {"stride": True}, {"index_type": "<u2"}, {"indices": False}]):
        hand.append(tmp_path / f"hand-{i}.glb")
        _hand_built(hand[-1], rng, kw)
    _external_and_inline(tmp_path, rng)
    hand += [tmp_path / "set.gltf", tmp_path / "inline.gltf"]
    reports = gltf_reports(*ours, *hand)
    assert len(reports) == len(ours) + len(hand)
    for p, r in zip(ours + hand, reports, strict=True):
        assert r["numErrors"] == 0, (p.name, r["messages"])
        assert p in hand or r["numWarnings"] == 0, (p.name, r["messages"])


# ----------------------------------------------------------------------------------------------------
# malformed files
# ----------------------------------------------------------------------------------------------------


def _broken(tmp_path, rng, how):
    V, F, D, names = _set(rng)
    doc, blob = _doc(V, F, D, names)
    prim = doc["meshes"][0]["primitives"][0]
    if how == "no-position":
        del prim["attributes"]["POSITION"]
        prim["attributes"]["NORMAL"] = 0
    elif how == "target-count":
        doc["accessors"][prim["targets"][1]["POSITION"]]["count"] = 10
    elif how == "no-targets":
        del prim["targets"]
        del doc["meshes"][0]["weights"]
        del doc["meshes"][0]["extras"]
    elif how == "names":
        doc["meshes"][0]["extras"]["targetNames"] = names[:2]
    elif how == "two-primitives":
        doc["meshes"][0]["primitives"].append(dict(prim))
    elif how == "lines":
        prim["mode"] = 1
    elif how == "structure":
        doc["accessors"][prim["attributes"]["POSITION"]]["count"] = None
    data = _glb(doc, blob)
    if how == "truncated":
        data = data[: len(data) // 2]
    p = tmp_path / f"{how}.glb"
    p.write_bytes(data)
    return p


@pytest.mark.parametrize(
    "how, match",
    [
        ("no-position", "has no POSITION attribute"),
        ("target-count", r"morph target 1 \('neutral-ish \(zero\)'\) has 10 vertices but the mesh has 162"),
        ("no-targets", "no morph targets"),
        ("names", "targetNames has 2 names for 3 morph targets"),
        ("two-primitives", "1 meshes with 2 primitives"),
        ("lines", "mode 1, not triangles"),
        ("truncated", "truncated"),
        ("structure", "POSITION has no count"),
    ],
)
def test_malformed_gltf_refused(tmp_path, rng, how, match):
    p = _broken(tmp_path, rng, how)
    with pytest.raises(InputError, match=match) as exc:
        read_gltf_blendshapes(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_not_gltf(tmp_path):
    p = tmp_path / "x.gltf"
    p.write_text('{"hello": 1}')
    with pytest.raises(InputError, match="not a glTF 2.0 file"):
        read_gltf_blendshapes(p)
    with pytest.raises(InputError, match="no such file"):
        read_gltf_blendshapes(tmp_path / "none.glb")
