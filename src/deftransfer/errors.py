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

__all__ = [
    "DeftransferError",
    "InputError",
    "NotPositiveDefiniteError",  # noqa: F822 - made on first use (__getattr__)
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


def _not_positive_definite_error() -> type:
    import numpy as np

    class NotPositiveDefiniteError(DeftransferError, np.linalg.LinAlgError):
        """The system matrix is singular or indefinite (e.g. an unconstrained degree of freedom)."""

    NotPositiveDefiniteError.__module__ = __name__
    return NotPositiveDefiniteError


def __getattr__(name: str):
    """``NotPositiveDefiniteError`` derives from numpy's ``LinAlgError``; the class is made on first
    use, so that importing the errors (the command line does, before it parses) loads no numpy."""
    if name == "NotPositiveDefiniteError":
        cls = globals()[name] = _not_positive_definite_error()
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
