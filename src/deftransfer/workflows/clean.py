"""``deftransfer clean``: one mesh file cleaned into another, with a report of what changed."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from .common import Log, quiet

if TYPE_CHECKING:
    from ..preprocess import CleanResult


def clean_file(
    input: str | os.PathLike,
    output: str | os.PathLike,
    *,
    report: str | os.PathLike | None = None,
    log: Log | None = None,
    **options,
) -> CleanResult:
    """``deftransfer clean``: clean a mesh file (:func:`~deftransfer.preprocess.clean_mesh`) into another.

    Parameters
    ----------
    input, output : path
        The mesh to clean and the cleaned mesh to write.
    report : path, optional
        Write the per-filter counts and the vertex / face maps as JSON.
    log : callable, optional
        Receives the one-line summary.
    **options
        ``close_holes``, ``orient``, ``min_component_faces``: see
        :func:`~deftransfer.preprocess.clean_mesh`.

    Returns
    -------
    CleanResult
    """
    from ..io import check_outputs, read_mesh, write_json, write_mesh
    from ..preprocess import clean_mesh

    check_outputs([(output, "mesh"), (report or None, "json")], inputs=(input,))
    V, F = read_mesh(input)
    res = clean_mesh(V, F, **options)
    write_mesh(output, res.V, res.F)
    (log or quiet)(f"{input} → {output}: {res.summary()}")
    if report:
        write_json(report, {"input": str(input), "output": str(output), **res.to_json()})
    return res
