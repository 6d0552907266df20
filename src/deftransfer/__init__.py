"""deftransfer: deformation transfer for triangle meshes (Sumner & Popović 2004).

The common path is one import::

    import deftransfer as dt

    V_src, F_src = dt.read_mesh("horse.obj")
    V_tgt, F_tgt = dt.read_mesh("camel.obj")
    markers = dt.read_markers("horse_camel.cons")
    corr = dt.compute_correspondence(V_src, F_src, V_tgt, F_tgt, markers)
    solver = dt.DeformationTransfer(V_src, F_src, V_tgt, F_tgt, corr.pairs)  # factors once
    V_tgt_def = solver.transfer(dt.read_mesh("horse-01.obj")[0])

The names below are loaded on first use, so ``import deftransfer`` itself is cheap (the command line
starts without importing libigl, cvxopt or polyscope). The stages live in their own modules:
:mod:`deftransfer.io` (mesh, pose and correspondence files), :mod:`deftransfer.markers`,
:mod:`deftransfer.preprocess` (pymeshlab), :mod:`deftransfer.correspondence`,
:mod:`deftransfer.transfer`, :mod:`deftransfer.viz` (polyscope), and the workflows that join them,
:mod:`deftransfer.workflows` and :mod:`deftransfer.batch`; the options that travel between them are
in :mod:`deftransfer.options`, the errors in :mod:`deftransfer.errors`.
"""

from __future__ import annotations

import importlib

TYPE_CHECKING = False  # typing.TYPE_CHECKING without importing typing (the command line starts faster)

__version__ = "0.1.0"

#: Public name → the module that defines it.
_EXPORTS = {
    "read_mesh": "io",
    "write_mesh": "io",
    "read_poses": "io",
    "load_correspondence": "io",
    "save_correspondence": "io",
    "read_markers": "markers",
    "write_markers": "markers",
    "compute_correspondence": "correspondence",
    "CorrespondenceParams": "correspondence",
    "CorrespondenceResult": "correspondence",
    "DeformationTransfer": "transfer",
    "TransferOptions": "options",
    "Regions": "options",
    "OutputOptions": "options",
    "CorrespondOptions": "options",
    "deformation_transfer": "transfer",
    "pose_errors": "geometry",
    "DeftransferError": "errors",
    "InputError": "errors",
    "NotPositiveDefiniteError": "errors",
    "MissingDependencyError": "errors",
    "ViewerError": "errors",
}

__all__ = [
    "__version__",
    "read_mesh",
    "write_mesh",
    "read_poses",
    "load_correspondence",
    "save_correspondence",
    "read_markers",
    "write_markers",
    "compute_correspondence",
    "CorrespondenceParams",
    "CorrespondenceResult",
    "DeformationTransfer",
    "deformation_transfer",
    "TransferOptions",
    "Regions",
    "OutputOptions",
    "CorrespondOptions",
    "pose_errors",
    "DeftransferError",
    "InputError",
    "NotPositiveDefiniteError",
    "MissingDependencyError",
    "ViewerError",
]

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs only
    from .correspondence import CorrespondenceParams, CorrespondenceResult, compute_correspondence
    from .errors import (
        DeftransferError,
        InputError,
        MissingDependencyError,
        NotPositiveDefiniteError,
        ViewerError,
    )
    from .geometry import pose_errors
    from .io import load_correspondence, read_mesh, read_poses, save_correspondence, write_mesh
    from .markers import read_markers, write_markers
    from .options import CorrespondOptions, OutputOptions, Regions, TransferOptions
    from .transfer import DeformationTransfer, deformation_transfer


def __getattr__(name: str):
    """Load a public name from its module on first use (PEP 562)."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'deftransfer' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
