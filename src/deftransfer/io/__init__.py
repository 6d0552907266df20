"""Files in and out: triangle meshes, pose sequences, blendshape sets, triangle correspondences.

Everything that reads a file validates what it read and raises :class:`~deftransfer._checks.InputError`
with a message that names the file (as the caller spelled it) and, for text formats, the line. Nothing
is ever silently dropped, repaired or guessed, with one documented exception: polygons are split into
triangles (with a warning) unless ``polygons="refuse"`` is passed.

Everything that writes a file goes through :func:`atomic_write`: the data lands in a temporary file
in the target's folder, is flushed and fsync'ed, and only then replaces the target, so a reader never
sees a partial file and a failed write leaves any previous file untouched.

The mesh readers are our own (vectorised with numpy) rather than libigl's: ``igl.read_triangle_mesh``
silently triangulates polygons, accepts out-of-range face indices, returns empty arrays for an empty
file and reports errors without a line number; the readers here are also about twice as fast on OBJ.

Layout
------
One module per file format, and private modules for what the formats share:

========================  ==========================================================================
``obj``, ``off``, ``ply``  one mesh format each: ``read_<fmt>(data, shown, polygons)`` and
                           ``write_<fmt>(shown, V, F)``
``_dispatch``              the registry of mesh formats by extension; :func:`read_mesh` (which also
                           reads the one mesh of a set or sequence file), :func:`write_mesh`
``poses``                  pose sequences (:func:`read_poses`) and pattern expansion (:func:`expand_pose_args`)
``corrfile``               the correspondence .npz format (:func:`save_correspondence`, ...)
``pairs``                  triangle pairs as text (:func:`read_triangle_pairs`)
``regions``                per-vertex region files: index lists and weights (:func:`read_index_file`, ...)
``jsonfile``               :func:`write_json`
``npzseq``                 one-file pose sequences as a numpy archive (float64)
``usd``                    USD layers: sequences as time-sampled meshes, UsdSkel blendshape sets (``pxr``, lazily)
``gltf``                   glTF 2.0 blendshape sets: morph targets with ``targetNames`` (``pygltflib``, lazily)
``sequences``              sequences and blendshape sets by extension (:func:`read_sequence`,
                           :func:`read_blendshapes`, :class:`BlendshapeSet`, ...)
``_atomic``                the output policy: :func:`atomic_write`, ``atomic_path`` (for writers that
                           write only to a path), :func:`check_output_path`, :func:`check_outputs`,
                           :func:`check_destination`, ``add_output_kind``
``_input``                 the input policy: ``read_regular``, ``open_regular``, ``check_npz_members``,
                           ``json_loads_bounded``, ``yaml_load_no_aliases`` and the size ceilings
``_text``                  the byte tokenizer and number parsing of the text formats
``_faces``                 polygons to triangles, index and coordinate checks shared by the mesh readers
========================  ==========================================================================

Adding a mesh format is one new module and one registry line. The module (say ``io/gltf.py``) defines

- ``read_gltf(data: bytes, shown: str, polygons: str) -> (V, F)``: ``data`` is the whole file (read
  and checked non-empty by :func:`read_mesh`), ``shown`` the path as the caller spelled it (start
  every message with ``f"cannot read mesh {shown}: "``), ``polygons`` is ``"triangulate"`` or
  ``"refuse"`` (pass it to ``_faces._assemble_faces``); return validated float64 / int64 arrays or raise
  :class:`~deftransfer._checks.InputError`;
- ``write_gltf(shown: str, V, F) -> None``: ``V``, ``F`` are already validated; write through
  :func:`atomic_write`; a format that stores vertex normals takes them as a fourth argument
  ``N`` ((n, 3) unit vectors, or None when the caller asked for none) and is registered with
  ``normals=True``;

and ``_dispatch._FORMATS`` gets the line ``".gltf": _MeshFormat(gltf.read_gltf, gltf.write_gltf),``.
:data:`MESH_EXTENSIONS` and the messages naming the accepted extensions follow from the registry. Non-mesh files (poses in one archive, say) get their own module
and a line in ``__all__`` below.

Every reader and writer follows the package's two policies. Input (``_input``): read through
``_input.read_regular`` / ``_input.open_regular`` (regular files only, judged on the opened descriptor;
at most ``MAX_INPUT_BYTES``), check an ``.npz`` with ``_input.check_npz_members`` before ``np.load``, parse
JSON with ``_input.json_loads_bounded`` and YAML with ``_input.yaml_load_no_aliases``, and check every count
a header announces against the bytes that follow before allocating. Output (``_atomic``): write through
:func:`atomic_write` (regular files only, never through a symbolic link, temporary names within
NAME_MAX), and let the workflow check every output of a command with :func:`check_outputs` (each against
the inputs, each other, and the kind of file it would replace; ``_atomic.add_output_kind`` registers a
new kind) before any work.
"""

from __future__ import annotations

from ._atomic import atomic_write, check_destination, check_output_path, check_outputs
from ._dispatch import MESH_EXTENSIONS, READ_MESH_EXTENSIONS, read_mesh, write_mesh
from .corrfile import (
    CORRESPONDENCE_FORMAT,
    CORRESPONDENCE_VERSION,
    CorrespondenceFile,
    check_mesh_matches,
    load_correspondence,
    mesh_hash,
    save_correspondence,
)
from .jsonfile import write_json
from .pairs import read_triangle_pairs
from .poses import expand_pose_args, read_poses
from .regions import read_index_file, read_regions, read_scalar_file
from .sequences import (
    SEQUENCE_EXTENSIONS,
    SET_EXTENSIONS,
    BlendshapeSet,
    load_sequence,
    read_blendshapes,
    read_sequence,
    write_blendshapes,
    write_sequence,
)

__all__ = [
    "MESH_EXTENSIONS",
    "READ_MESH_EXTENSIONS",
    "CORRESPONDENCE_FORMAT",
    "CORRESPONDENCE_VERSION",
    "CorrespondenceFile",
    "atomic_write",
    "check_output_path",
    "check_outputs",
    "check_destination",
    "read_mesh",
    "write_mesh",
    "read_poses",
    "expand_pose_args",
    "mesh_hash",
    "save_correspondence",
    "load_correspondence",
    "check_mesh_matches",
    "read_triangle_pairs",
    "read_index_file",
    "read_scalar_file",
    "read_regions",
    "write_json",
    "SEQUENCE_EXTENSIONS",
    "SET_EXTENSIONS",
    "BlendshapeSet",
    "load_sequence",
    "read_sequence",
    "write_sequence",
    "read_blendshapes",
    "write_blendshapes",
]
