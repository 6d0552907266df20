"""Time the add-on's operators on the bundled horse and camel, inside Blender (headless), against
the Python API's same work measured in the same run.

    python scripts/benchmarks/bench_blender.py --out DIR [--repeats 5] [--smoke]

The horse gets horse-01..10 as shape keys; one ``deftransfer.correspond`` with the Golevka markers
(timed once); then, ``--repeats`` times each:

- ``transfer_shape_keys``: ten camel keys (the first run adds them, the others replace them): read
  the keys, load and check the correspondence, factor, one batched solve, write the keys;
- the API baseline: ``load_correspondence``, ``DeformationTransfer`` and one ``transfer`` of the ten
  poses (float64 arrays, no Blender data);
- ``transfer_animation`` over frames 1..10 (the horse animated through its key values), with the
  per-frame evaluation of the horse and the PC2 file.

Writes ``DIR/blender.md`` (a table of medians and minima, and the ratio of each operator's median to
the API's) and ``DIR/blender.json``. Needs bpy.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from deftransfer.devtools import write_report

NAMES = [f"horse-{k:02d}" for k in range(1, 11)]


def _scene(bpy, work: Path):
    from deftransfer import datasets

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(work / "bench.blend"))
    horse, camel = datasets.load_horse(), datasets.load_camel()
    objs = []
    for name, d in (("Horse", horse), ("Camel", camel)):
        me = bpy.data.meshes.new(name)
        me.from_pydata(d.V.tolist(), [], d.F.tolist())
        ob = bpy.data.objects.new(name, me)
        bpy.context.scene.collection.objects.link(ob)
        objs.append(ob)
    src = objs[0]
    src.shape_key_add(name="Basis", from_mix=False)
    for name, P in zip(NAMES, horse.poses):
        src.shape_key_add(name=name, from_mix=False).data.foreach_set("co", P.astype(np.float32).ravel())
    blocks = src.data.shape_keys.key_blocks
    for k in range(10):
        for j, name in enumerate(NAMES):
            blocks[name].value = float(j == k)
            blocks[name].keyframe_insert("value", frame=k + 1)
    return horse, camel, str(datasets.marker_path("Golevka/horse_camel.cons"))


def _timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def run(bpy, work: Path, repeats: int) -> dict:
    from deftransfer.io import load_correspondence
    from deftransfer.transfer import DeformationTransfer

    horse, _, markers = _scene(bpy, work)
    t0 = time.perf_counter()
    assert bpy.ops.deftransfer.correspond(source="Horse", target="Camel", markers=markers) == {"FINISHED"}
    correspond_s = time.perf_counter() - t0
    path = bpy.path.abspath(bpy.data.objects["Camel"]["deftransfer_correspondence"])
    X = np.asarray(horse.poses, np.float32).astype(np.float64)

    def api():
        c = load_correspondence(path)
        DeformationTransfer(c.V_src, c.F_src, c.V_tgt, c.F_tgt, c.pairs).transfer(X)

    def keys():
        assert bpy.ops.deftransfer.transfer_shape_keys(source="Horse", target="Camel") == {"FINISHED"}

    def animation():
        ok = bpy.ops.deftransfer.transfer_animation(
            source="Horse", target="Camel", frame_start=1, frame_end=10
        )
        assert ok == {"FINISHED"}

    times = {}
    for _ in range(repeats):  # interleaved, so that the machine's noise falls on all alike
        for name, fn in (("api", api), ("transfer_shape_keys", keys), ("transfer_animation", animation)):
            times.setdefault(name, []).extend(_timed(fn, 1))
    return {"correspond_s": correspond_s, "repeats": repeats, "times_s": times}


def _markdown(doc: dict) -> str:
    t = doc["times_s"]
    base = statistics.median(t["api"])
    rows = [
        "| step (ten horse poses → camel) | median s | min s | ÷ API median |",
        "|---|---|---|---|",
    ]
    for name, label in (
        ("api", "Python API: load + factor + one batched solve"),
        ("transfer_shape_keys", "`transfer_shape_keys`: ten keys"),
        ("transfer_animation", "`transfer_animation`: frames 1..10"),
    ):
        med = statistics.median(t[name])
        rows.append(f"| {label} | {med:.3f} | {min(t[name]):.3f} | {med / base:.2f} |")
    rows.append(
        f"\n`correspond` with the Golevka markers (once): {doc['correspond_s']:.2f} s; {doc['repeats']} repeats.\n"
    )
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--smoke", action="store_true", help="one repeat: does it run")
    args = ap.parse_args(argv)
    if args.smoke:
        args.repeats = 1
    try:
        import bpy
    except ImportError:
        print("error: this benchmark needs bpy: pip install -e '.[blender]'", file=sys.stderr)
        return 2
    import tempfile

    import deftransfer.blender as addon

    addon.register()
    with tempfile.TemporaryDirectory() as tmp:
        doc = run(bpy, Path(tmp), args.repeats)
    text = _markdown(doc)
    print(text)
    write_report(args.out, "blender", text, doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
