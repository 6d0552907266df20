"""Bundled real test data: Sumner & Popović's horse and camel meshes, markers and triangle pairs.

The meshes are compact, lossless copies of the data set of R. W. Sumner and J. Popović,
"Deformation Transfer for Triangle Meshes", ACM Transactions on Graphics 23(3) (SIGGRAPH 2004).
They live in the repository's ``assets/`` folder (see ``assets/README.md`` for the file format, the
provenance and the terms of use: research and test use only, cite the paper wherever the data or
results from it are shown). ``scripts/assets/make_assets.py`` regenerates the folder from the OBJ files.

Every array returned here is cached and flagged read-only; take a copy (``V.copy()``) to modify it.

Examples
--------
>>> from deftransfer import datasets
>>> horse = datasets.load_horse()
>>> horse.V.shape, horse.F.shape, horse.poses.shape, horse.gallop.shape
((8431, 3), (16843, 3), (10, 8431, 3), (48, 8431, 3))
>>> camel = datasets.load_camel()
>>> camel.V.shape, camel.poses.shape, camel.gallop is None
((21887, 3), (10, 21887, 3), True)
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = [
    "ASSETS_ENV_VAR",
    "Dataset",
    "assets_dir",
    "load_horse",
    "load_camel",
    "triangle_pairs_horse_camel",
    "marker_path",
    "marker_names",
    "read_dataset",
]

#: Environment variable that, when set, overrides the location of the assets folder.
ASSETS_ENV_VAR = "DEFTRANSFER_ASSETS"

#: Value of the ``format`` field of the mesh ``.npz`` files this module can read.
MESH_FORMAT = "deftransfer-mesh-v1"


@dataclass(frozen=True, eq=False)
class Dataset:
    """A reference mesh with its deformed poses (all sharing the reference's faces).

    Attributes
    ----------
    name : str
        ``"horse"`` or ``"camel"``.
    V : numpy.ndarray, shape (n, 3), float64
        Vertex positions of the reference (rest) mesh, C-contiguous, read-only.
    F : numpy.ndarray, shape (m, 3), int64
        Triangles as 0-based vertex indices, C-contiguous, read-only.
    poses : numpy.ndarray, shape (T, n, 3), float64
        Vertex positions of the poses ``<name>-01.obj`` ... ``<name>-10.obj`` (``poses[0]`` is pose 01),
        read-only. The camel poses are the paper's own transfer of the horse poses of the same number.
    gallop : numpy.ndarray, shape (48, n, 3), float64, or None
        The horse gallop animation, frames ``horse-gallop-01`` ... ``48`` (``gallop[0]`` is frame 01),
        read-only; ``None`` for the camel (the paper's camel gallop is not available).
    """

    name: str
    V: np.ndarray
    F: np.ndarray
    poses: np.ndarray
    gallop: np.ndarray | None = None


def assets_dir() -> Path:
    """Return the folder that holds the bundled data.

    That is the repository's ``assets/`` folder, found relative to this package
    (``src/deftransfer/../../assets``), or in an installed wheel the copy the build put into the
    package (``deftransfer/_assets``), unless the environment variable ``DEFTRANSFER_ASSETS`` names
    another folder.

    Returns
    -------
    pathlib.Path
        The absolute path of the assets folder.

    Raises
    ------
    FileNotFoundError
        If the folder does not exist (for example when the package is installed without the
        repository, or the environment variable points to a missing folder).
    """
    override = os.environ.get(ASSETS_ENV_VAR)
    if override:
        path = Path(override).expanduser().resolve()
        if not path.is_dir():
            raise FileNotFoundError(
                f"{ASSETS_ENV_VAR}={override!r} does not name an existing folder; point it to the "
                "deftransfer assets folder (the repository's assets/), or unset it"
            )
        return path
    here = Path(__file__).resolve().parent
    for path in (here.parents[1] / "assets", here / "_assets"):  # a checkout's, an installed wheel's
        if path.is_dir():
            return path
    raise FileNotFoundError(
        f"the deftransfer assets folder was not found (at {here.parents[1] / 'assets'} in a source "
        f"checkout, {here / '_assets'} in an installed package); set {ASSETS_ENV_VAR} to its location, "
        "or regenerate it with `python scripts/assets/make_assets.py ../shared/data --out assets`"
    )


def _asset(filename: str) -> Path:
    path = assets_dir() / filename
    if not path.is_file():
        raise FileNotFoundError(
            f"bundled data file {path} is missing; regenerate the assets with "
            "`python scripts/assets/make_assets.py ../shared/data --out assets`"
        )
    return path


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.flags.writeable = False
    return a


def _decode_coords(q: np.ndarray, decimals: int, negzero: np.ndarray, base: np.ndarray | None = None):
    """Decode integer coordinates (counts of ``10**-decimals``) to the float64 the OBJ text parses to.

    ``float64(k) / 10.0**decimals`` is one correctly rounded IEEE division of two exactly represented
    numbers (``|k| < 2**53``, ``10**decimals`` for ``decimals <= 22``), hence it equals the correctly
    rounded value of the decimal text, i.e. what ``float(text)`` returns. (``k * 1e-9`` would not be.)
    The sign of zero (``-0.000000000`` in the text) is not carried by the integer, so those entries
    are listed separately, as flat indices, in ``negzero``.
    """
    k = q.astype(np.int64)
    if base is not None:
        k = k + base.astype(np.int64)
    x = k.astype(np.float64) / np.float64(10**decimals)
    x = np.ascontiguousarray(x)
    if negzero.size:
        x.reshape(-1)[negzero] = -0.0
    return x


def read_dataset(path: Path | str) -> Dataset:
    """Decode one mesh ``.npz`` of the bundled data, as written by ``scripts/assets/make_assets.py``.

    The coordinates are stored as integers of a fixed number of decimals, the poses as differences
    from the reference, so that the file is small and decodes to the OBJ values bit for bit.

    Parameters
    ----------
    path : path-like
        A mesh ``.npz`` (``format`` field ``"deftransfer-mesh-v1"``), e.g. ``assets/horse.npz``.

    Returns
    -------
    Dataset
        Read-only arrays, read afresh (:func:`load_horse` and :func:`load_camel` cache theirs).

    Raises
    ------
    ValueError
        If the file's ``format`` is not one this module reads.
    """
    with np.load(path, allow_pickle=False) as z:
        fmt = str(z["format"])
        if fmt != MESH_FORMAT:
            raise ValueError(f"{path}: unknown format {fmt!r} (expected {MESH_FORMAT!r})")
        d = int(z["decimals"])
        ref_q = z["V_ref_q"]
        V = _decode_coords(ref_q, d, z["V_ref_negzero"])
        F = np.ascontiguousarray(z["F"], dtype=np.int64)
        poses = _decode_coords(z["poses_dq"], d, z["poses_negzero"], base=ref_q)
        gallop = None
        if "gallop_dq" in z.files:
            gallop = _decode_coords(z["gallop_dq"], d, z["gallop_negzero"], base=ref_q)
        name = str(z["name"])
    return Dataset(
        name=name,
        V=_readonly(V),
        F=_readonly(F),
        poses=_readonly(poses),
        gallop=None if gallop is None else _readonly(gallop),
    )


@functools.lru_cache(maxsize=8)
def _load_mesh_cached(path: str) -> Dataset:
    return read_dataset(path)


def load_horse() -> Dataset:
    """Load the horse: reference mesh, the 10 poses of the paper's Figure 1 and the 48-frame gallop.

    Returns
    -------
    Dataset
        ``V`` (8431, 3), ``F`` (16843, 3), ``poses`` (10, 8431, 3), ``gallop`` (48, 8431, 3);
        all arrays read-only and cached (repeated calls return the same object). The reference mesh is
        also the gallop's rest pose (the same faces).

    Raises
    ------
    FileNotFoundError
        If the assets folder or ``horse.npz`` is missing.
    """
    return _load_mesh_cached(str(_asset("horse.npz")))


def load_camel() -> Dataset:
    """Load the camel: reference mesh and the paper's transfer of horse poses 01..10 onto it.

    Returns
    -------
    Dataset
        ``V`` (21887, 3), ``F`` (43814, 3), ``poses`` (10, 21887, 3) with ``poses[i]`` the ground-truth
        deformation transfer of horse pose ``i + 1``; ``gallop`` is ``None``. Read-only and cached.

    Raises
    ------
    FileNotFoundError
        If the assets folder or ``camel.npz`` is missing.
    """
    return _load_mesh_cached(str(_asset("camel.npz")))


@functools.lru_cache(maxsize=4)
def _load_pairs_cached(path: str) -> np.ndarray:
    with np.load(path, allow_pickle=False) as z:
        pairs = np.ascontiguousarray(z["pairs"], dtype=np.int64)
    return _readonly(pairs)


def triangle_pairs_horse_camel() -> np.ndarray:
    """Return horse-to-camel triangle correspondences (``yeduk3/correspondence-horse-camel.txt``).

    These 49,793 pairs were computed by another public implementation, not by the paper; use them as a
    plausible correspondence, not as ground truth.

    Returns
    -------
    numpy.ndarray, shape (k, 2), int64
        Row ``(s, t)`` pairs horse triangle ``s`` with camel triangle ``t`` (0-based rows of the horse's
        and the camel's ``F``), in the file's order. Read-only and cached.

    Raises
    ------
    FileNotFoundError
        If the assets folder or ``horse_camel_triangle_pairs.npz`` is missing.
    """
    return _load_pairs_cached(str(_asset("horse_camel_triangle_pairs.npz")))


def marker_path(name: str) -> Path:
    """Return the path of a bundled marker file.

    Parameters
    ----------
    name : str
        The file's path below ``assets/markers/``, with ``/`` as separator, e.g.
        ``"Golevka/horse_camel.cons"`` (see :func:`marker_names`). The files are verbatim copies of
        their sources, with 0-based vertex indices; parsing them is up to the caller.

    Returns
    -------
    pathlib.Path
        The absolute path of the file.

    Raises
    ------
    FileNotFoundError
        If there is no such marker file (names that leave ``assets/markers/`` are refused as well).

    Examples
    --------
    >>> from deftransfer.datasets import marker_path
    >>> marker_path("Golevka/horse_camel.cons").read_text().splitlines()[0]
    '107'
    """
    root = (assets_dir() / "markers").resolve()
    path = (root / name).resolve()
    if not path.is_relative_to(root) or not path.is_file():
        available = ", ".join(marker_names()) if root.is_dir() else "none"
        raise FileNotFoundError(f"no bundled marker file {name!r} (available: {available})")
    return path


def marker_names() -> list[str]:
    """List the bundled marker files, as names accepted by :func:`marker_path`.

    Returns
    -------
    list of str
        Sorted paths relative to ``assets/markers/``, e.g. ``"Golevka/horse_camel.cons"``.
    """
    root = assets_dir() / "markers"
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())
