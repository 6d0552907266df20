"""The workflow layer: files in, stages in order, files out.

The stages (:mod:`~deftransfer.preprocess`, :mod:`~deftransfer.correspondence`,
:mod:`~deftransfer.transfer`) work on arrays and know nothing of files, folders or each other; the
readers and writers (:mod:`deftransfer.io`, :mod:`deftransfer.markers`) know nothing of the stages.
The workflows join them the way the command line does: every ``deftransfer`` subcommand is one
function here, which checks every output path before any work, reads, runs the stages, writes
atomically and reports through a ``log`` callable. Options arrive as the frozen values of
:mod:`deftransfer.options`, built once by the caller (the command line, a batch job, the Blender
add-on). One module per task:

- :mod:`.correspond` — :func:`correspond_files` (``deftransfer correspond``: markers, automatic
  markers or triangle pairs → a correspondence file) and :func:`propose_marker_files`
  (``deftransfer propose-markers``);
- :mod:`.preprocessed` — :func:`correspond_preprocessed` and :func:`correspond_resampled`: the
  correspondence on cleaned or resampled meshes, carried back;
- :mod:`.transfer` — :func:`transfer_files`, :func:`transfer_pose_files`, :func:`transfer_sequence`
  (``deftransfer transfer``);
- :mod:`.blendshapes` — :func:`blendshapes_files` (``deftransfer blendshapes``);
- :mod:`.clean` — :func:`clean_file`; :mod:`.demo` — :func:`run_demo`;
- :mod:`.common` — what the workflows and :mod:`deftransfer.batch` share.

The names below load their module on first use.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "correspond_files": "correspond",
    "correspond_meshes": "correspond",
    "Correspondence": "correspond",
    "propose_marker_files": "correspond",
    "correspond_preprocessed": "preprocessed",
    "correspond_resampled": "preprocessed",
    "PreprocessedCorrespondence": "preprocessed",
    "ResampledCorrespondence": "preprocessed",
    "transfer_files": "transfer",
    "transfer_pose_files": "transfer",
    "transfer_sequence": "transfer",
    "blendshapes_files": "blendshapes",
    "clean_file": "clean",
    "run_demo": "demo",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'deftransfer.workflows' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
