"""The errors the toolkit raises on purpose.

Every one derives from :class:`DeftransferError`; the command line turns each into one line
``error: …`` and exit code 2. They also derive from the built-in exception a caller would expect
(``ValueError`` for bad input, ``ImportError`` for a missing optional package,
``numpy.linalg.LinAlgError`` for a singular system), so ordinary ``except`` clauses keep working.

Examples
--------
>>> import deftransfer as dt
>>> try:
...     dt.read_markers("no-such-file.txt")
... except dt.InputError as exc:
...     print(type(exc).__name__)
InputError
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DeftransferError",
    "InputError",
    "NotPositiveDefiniteError",
    "MissingDependencyError",
    "ViewerError",
    "missing_extra",
]

#: The extra of the package that brings each optional library (``pip install 'deftransfer[extra]'``).
EXTRAS = {
    "pymeshlab": "clean",
    "polyscope": "view",
    "usd-core": "usd",
    "pygltflib": "gltf",
    "dask.distributed": "batch",
    "cvxopt": "cholmod",
    "bpy": "blender",
}


class DeftransferError(Exception):
    """Base class of every error the toolkit raises on purpose."""


class InputError(DeftransferError, ValueError):
    """User input (an argument, an array, a file's content) is not what was expected."""


class NotPositiveDefiniteError(DeftransferError, np.linalg.LinAlgError):
    """The system matrix is singular or indefinite (e.g. an unconstrained degree of freedom)."""


class MissingDependencyError(DeftransferError, ImportError):
    """An optional package that this step needs is not installed."""


class ViewerError(DeftransferError):
    """The viewer could not start (no display, no GL backend) or was asked for something it cannot do."""


def missing_extra(package: str, what: str) -> MissingDependencyError:
    """The one-line error for an optional library that is not installed: what needs it and the
    ``pip install`` that brings it.

    >>> print(missing_extra("pygltflib", "glTF files"))
    glTF files need pygltflib, which is not installed: pip install 'deftransfer[gltf]'
    """
    return MissingDependencyError(
        f"{what} need{'s' if not what.endswith('s') else ''} {package}, which is not installed: "
        f"pip install 'deftransfer[{EXTRAS[package]}]'"
    )
