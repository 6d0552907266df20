"""The add-on on the bundled horse and camel, inside Blender (headless), against the Python API and
the paper's own camel poses.

- ``correspond`` with the Golevka marker file, then ``transfer_shape_keys`` of horse-01..10: ten camel
  keys of the same names, equal to the Python API's transfer of the same data to 1e-5 of the
  diagonal (Blender keeps float32), and to the paper's camel-01..10 to a mean RMS ≤ 0.0105 of the
  diagonal.
- The horse animated through its key values (frame k shows horse-k), ``correspond`` with automatic
  markers, ``transfer_animation`` over frames 1..10: the evaluated camel equals the API's transfer of
  the evaluated horse to 1e-5 of the diagonal at every frame, and the paper's camel-k to a mean RMS
  ≤ 0.013.

The time of ten keys is measured by ``scripts/benchmarks/bench_blender.py``, not here.
"""

from __future__ import annotations

import numpy as np
import pytest

bpy = pytest.importorskip(
    "bpy",
    reason="Blender as a Python module (bpy) is not installed: pip install -e '.[blender]' (Python 3.11)",
)

from _blender import (  # noqa: E402
    add_shape_keys,
    animate_keys,
    diagonal,
    evaluated,
    fresh_scene,
    key_positions,
    make_object,
)
from deftransfer import datasets  # noqa: E402
from deftransfer.geometry import pose_errors  # noqa: E402
from deftransfer.io import load_correspondence  # noqa: E402
from deftransfer.options import CorrespondOptions, TransferOptions  # noqa: E402
from deftransfer.transfer import DeformationTransfer  # noqa: E402
from deftransfer.workflows.correspond import correspond_meshes  # noqa: E402

pytestmark = pytest.mark.slow
NAMES = [f"horse-{k:02d}" for k in range(1, 11)]
TOL = 1e-5


@pytest.fixture
def horse_camel():
    fresh_scene()
    horse, camel = datasets.load_horse(), datasets.load_camel()
    src = make_object("Horse", horse.V, horse.F)
    tgt = make_object("Camel", camel.V, camel.F)
    add_shape_keys(src, NAMES, horse.poses)
    return src, tgt, horse, camel


def test_shape_keys_with_golevka_markers(horse_camel, tmp_path):
    src, tgt, horse, camel = horse_camel
    markers = datasets.marker_path("Golevka/horse_camel.cons")
    c = str(tmp_path / "hc.npz")
    assert bpy.ops.deftransfer.correspond(
        source="Horse", target="Camel", markers=str(markers), correspondence=c
    ) == {"FINISHED"}
    assert bpy.ops.deftransfer.transfer_shape_keys(source="Horse", target="Camel") == {"FINISHED"}
    assert [k.name for k in tgt.data.shape_keys.key_blocks] == ["Basis", *NAMES]
    got = np.stack([key_positions(tgt, n) for n in NAMES])
    # the Python API on the bundled float64 data, from the marker file to the poses
    api = correspond_meshes((horse.V, horse.F, camel.V, camel.F), CorrespondOptions(markers=markers))
    Y = DeformationTransfer(horse.V, horse.F, camel.V, camel.F, api.pairs, TransferOptions()).transfer(
        horse.poses
    )
    err = np.abs(got - Y).max(axis=(1, 2)) / diagonal(camel.V)
    assert err.max() < TOL, err
    rms, _ = pose_errors(got, camel.poses)
    assert rms.mean() <= 0.0105, rms
    print(
        f"Golevka keys: max |Blender - API| / diagonal {err.max():.3g}; mean rms vs camel-k {rms.mean():.5f}"
    )


def test_another_vertex_count_is_refused(horse_camel, tmp_path):
    src, tgt, horse, camel = horse_camel
    c = str(tmp_path / "hc.npz")
    bpy.ops.deftransfer.correspond(
        source="Horse",
        target="Camel",
        markers=str(datasets.marker_path("Golevka/horse_camel.cons")),
        correspondence=c,
    )
    other = make_object("Horse2", horse.V[:-5], horse.F[(horse.F < horse.V.shape[0] - 5).all(axis=1)])
    with pytest.raises(RuntimeError, match="it has 8426 vertices, the correspondence's target 21887"):
        bpy.ops.deftransfer.transfer_shape_keys(source="Horse", target="Horse2", correspondence=c)
    assert other.data.shape_keys is None


def test_animation_with_automatic_markers(horse_camel, tmp_path):
    src, tgt, horse, camel = horse_camel
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "hc.blend"))
    src, tgt = bpy.data.objects["Horse"], bpy.data.objects["Camel"]
    animate_keys(src, NAMES, first_frame=1)
    assert bpy.ops.deftransfer.correspond(source="Horse", target="Camel", markers="") == {"FINISHED"}
    assert bpy.ops.deftransfer.transfer_animation(
        source="Horse", target="Camel", frame_start=1, frame_end=10
    ) == {"FINISHED"}
    horse_frames = np.stack([evaluated(src, f) for f in range(1, 11)])
    assert np.abs(horse_frames - horse.poses).max() < 1e-5  # frame k shows horse-k
    camel_frames = np.stack([evaluated(tgt, f) for f in range(1, 11)])
    assert tgt["deftransfer_correspondence"] == "//Horse_Camel.corr.npz"  # beside the .blend, relative
    corr = load_correspondence(bpy.path.abspath(tgt["deftransfer_correspondence"]))
    Y = DeformationTransfer(corr.V_src, corr.F_src, corr.V_tgt, corr.F_tgt, corr.pairs).transfer(horse_frames)
    err = np.abs(camel_frames - Y).max(axis=(1, 2)) / diagonal(camel.V)
    assert err.max() < TOL, err
    rms, _ = pose_errors(camel_frames, camel.poses)
    assert rms.mean() <= 0.013, rms
    print(
        f"automatic markers, animation: max |Blender - API| / diagonal {err.max():.3g}; mean rms {rms.mean():.5f}"
    )
