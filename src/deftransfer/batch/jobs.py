"""The jobs file of ``deftransfer batch``: read, checked against the file system, each job a
:class:`BatchJob` with its options as the values of :mod:`deftransfer.options`."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from ..errors import InputError
from ..io import MESH_EXTENSIONS
from ..io.npzseq import check_names
from ..io.poses import check_same_mesh
from ..io.sequences import SEQUENCE_EXTENSIONS, is_sequence_file, read_sequence_header
from ..options import OutputOptions, Regions, TransferOptions
from ..workflows.common import plan_outputs

#: The keys every job has.
REQUIRED_KEYS = ("correspondence", "poses", "output")
#: The output options a job may set (``overwrite`` is the command's).
OUTPUT_KEYS = ("format", "normals", "fps", "start_frame")
#: The keys a job may have: the required ones, then the fields of
#: :class:`~deftransfer.options.TransferOptions`, :class:`~deftransfer.options.Regions` and
#: :data:`OUTPUT_KEYS` — the names of the command line's flags.
JOB_KEYS = (
    *REQUIRED_KEYS,
    *(f.name for f in fields(TransferOptions)),
    *(f.name for f in fields(Regions)),
    *OUTPUT_KEYS,
)
#: Largest jobs file read (bytes).
MAX_JOBS_BYTES = 16 * 2**20
#: Most jobs in one jobs file.
MAX_JOBS = 10_000
#: The summary written into the output folder.
SUMMARY_NAME = "batch-summary.json"


@dataclass(frozen=True, eq=False)
class BatchJob:
    """One job of a jobs file, checked: what to read, how to solve, where to write.

    Attributes
    ----------
    index : int
        0-based position in the jobs file.
    output : str
        The output sub-folder or sequence file, normalized, relative to the output folder.
    correspondence : str
        The correspondence file (resolved against the jobs file's folder).
    sha256 : str
        SHA-256 of the correspondence file's bytes when the batch was planned.
    poses, outputs : tuple of str
        Per pose, the file it is read from (globs expanded, in order; a sequence file once per
        frame) and, for a folder output, the file it is written to (empty for a sequence output).
    options : TransferOptions
        How the job's transfer is solved.
    regions : Regions
        The job's region files, resolved against the jobs file's folder.
    output_options : OutputOptions
        The output format, normals, and a sequence output's timing.
    frames : tuple of int
        Per pose, its frame in the sequence file ``poses[i]``, or -1 for a mesh file.
    names : tuple of str
        Per pose, its name: the mesh file's stem or the sequence's frame name.
    file : str or None
        The one sequence file a sequence output writes (None for a folder output).
    fps : float
        Frame rate of a sequence output: ``output_options.fps``, else the first input sequence's,
        else 24.
    stamps : tuple of (str, int, int)
        (path, size, modification time in ns) of every input sequence when the batch was planned.
    regions_key : str
        :meth:`Regions.key` when the batch was planned (the region files' contents).
    """

    index: int
    output: str
    correspondence: str
    sha256: str
    poses: tuple[str, ...]
    outputs: tuple[str, ...]
    options: TransferOptions = field(default_factory=TransferOptions)
    regions: Regions = field(default_factory=Regions)
    output_options: OutputOptions = field(default_factory=OutputOptions)
    frames: tuple[int, ...] = ()
    names: tuple[str, ...] = ()
    file: str | None = None
    fps: float = 24.0
    stamps: tuple[tuple[str, int, int], ...] = ()
    regions_key: str = ""

    @property
    def ext(self) -> str:
        """The folder output's mesh format."""
        return self.output_options.format

    @property
    def solver_key(self) -> str:
        """What identifies one factored solver: the correspondence's bytes, the transfer options and
        the region inputs' contents."""
        return solver_key(self.sha256, self.options, self.regions_key)


def solver_key(sha256: str, options: TransferOptions, regions_key: str) -> str:
    """The key of a factored solver in a worker's cache (one place, for jobs and chunks)."""
    return f"{sha256}:{options.key()}:{regions_key}"


def _file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _load_document(path: Path) -> Any:
    """The parsed jobs file (YAML without aliases, or JSON; bounded in size and depth)."""
    from ..io._input import json_loads_bounded, read_regular, yaml_load_no_aliases

    shown = os.fspath(path)
    ext = path.suffix.lower()
    if ext not in (".yaml", ".yml", ".json"):
        raise InputError(
            f"jobs file {shown} should end in .yaml, .yml or .json, got {ext or 'no extension'!r}"
        )
    try:
        data = read_regular(path, f"cannot read jobs file {shown}", max_bytes=MAX_JOBS_BYTES)
    except OSError as exc:
        why = "it is a folder" if isinstance(exc, IsADirectoryError) else (exc.strerror or str(exc)).lower()
        raise InputError(f"cannot read jobs file {shown}: {why}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"jobs file {shown} is not UTF-8 text (byte {exc.start})") from None
    if ext == ".json":
        try:
            return json_loads_bounded(text, f"jobs file {shown}")
        except json.JSONDecodeError as exc:
            raise InputError(f"{shown}: line {exc.lineno}: invalid JSON: {exc.msg}") from None
    import yaml

    try:
        return yaml_load_no_aliases(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
        where = f"line {mark.line + 1}: " if mark is not None else ""
        raise InputError(f"{shown}: {where}invalid YAML: {getattr(exc, 'problem', None) or exc}") from None


#: Extensions of mesh and scene files that an ``output`` cannot be: a name ending in one of these would
#: otherwise become a folder silently (``clip.obj/``). Other dotted names (``take.v2``) are folders.
_FILE_EXTENSIONS = frozenset(MESH_EXTENSIONS) | frozenset(
    ".glb .gltf .abc .fbx .stl .dae .vtk .json .yaml .yml".split()
)


def _output_name(value: Any, out_dir: Path, label: str) -> str:
    """A job's ``output``: a relative folder name that stays inside ``out_dir`` (symlinks resolved)."""
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"{label}: 'output' should be a non-empty folder name, got {value!r}")
    if os.path.isabs(value):
        raise InputError(f"{label}: 'output' should be relative to the output folder, got {value!r}")
    norm = os.path.normpath(value)
    if norm == "." or norm == os.pardir or norm.startswith(os.pardir + os.sep):
        raise InputError(f"{label}: 'output' {value!r} is not a sub-folder of the output folder")
    if norm.split(os.sep)[0] == SUMMARY_NAME:
        raise InputError(f"{label}: 'output' {value!r} is the name of the batch summary")
    ext = os.path.splitext(norm)[1]
    if ext.lower() in _FILE_EXTENSIONS:
        raise InputError(
            f"{label}: 'output' {value!r} ends in {ext!r}, a file format that batch does not write: a "
            f"folder name does not end in a file extension, a one-file output ends in "
            f"{', '.join(SEQUENCE_EXTENSIONS)}"
        )
    root = os.path.realpath(out_dir)
    if not os.path.realpath(os.path.join(root, norm)).startswith(root + os.sep):
        raise InputError(f"{label}: 'output' {value!r} leads out of the output folder (through a symlink)")
    return norm


def _job_options(raw: dict, base: Path, label: str) -> tuple[TransferOptions, Regions, OutputOptions]:
    """A job's transfer options, region files and output options, by the fields' own names."""
    names = {f.name for f in fields(TransferOptions)}
    region_names = {f.name for f in fields(Regions)}
    opts = TransferOptions.from_mapping({k: v for k, v in raw.items() if k in names}, label)
    regions = Regions.from_mapping({k: v for k, v in raw.items() if k in region_names}, label, base)
    out = OutputOptions.from_mapping({k: v for k, v in raw.items() if k in OUTPUT_KEYS}, label)
    return opts, regions, out


def _pose_args(value: Any, base: Path, label: str) -> list[str]:
    """A job's ``poses`` (a string or a list of strings), resolved against the jobs file's folder."""
    items = [value] if isinstance(value, str) else value
    if not isinstance(items, list) or not items or not all(isinstance(p, str) and p for p in items):
        raise InputError(
            f"{label}: 'poses' should be a file, a glob or a non-empty list of them, got {value!r}"
        )
    return [os.path.join(base, os.path.expanduser(p)) for p in items]


def _job_head(i: int, raw: Any, out_dir: Path, shown: str) -> tuple[str, str]:
    """The cheap checks of one entry of the ``jobs`` list: a mapping with known keys and an output
    inside ``out_dir``; ``(label, normalized output)``."""
    label = f"{shown}: job {i + 1}"
    if not isinstance(raw, dict):
        raise InputError(f"{label} should be a mapping with correspondence, poses and output, got {raw!r}")
    if isinstance(raw.get("output"), str):
        label += f" (output {raw['output']!r})"
    unknown = sorted(str(k) for k in raw if k not in JOB_KEYS)
    if unknown:
        raise InputError(f"{label}: unknown key(s) {', '.join(unknown)}; a job has {', '.join(JOB_KEYS)}")
    missing = [k for k in REQUIRED_KEYS if k not in raw]
    if missing:
        raise InputError(f"{label}: missing {', '.join(missing)}")
    return label, _output_name(raw["output"], out_dir, label)


def _parse_job(i: int, raw: dict, base: Path, out_dir: Path, head: tuple[str, str], cache: dict) -> BatchJob:
    """One entry of the ``jobs`` list (its ``head`` checked by :func:`_job_head`), checked against
    the file system (``cache``: loaded correspondences, by path, for the jobs with sequences)."""
    from ..io import expand_pose_args

    label, output = head
    corr = raw["correspondence"]
    if not isinstance(corr, str) or not corr:
        raise InputError(f"{label}: 'correspondence' should be a file name, got {corr!r}")
    corr = os.path.join(base, os.path.expanduser(corr))
    if not os.path.isfile(corr):
        raise InputError(f"{label}: correspondence {corr}: no such file")
    options, regions, out_opts = _job_options(raw, base, label)
    if is_sequence_file(output) and "format" in raw:
        raise InputError(f"{label}: 'format' is for a folder output; {output!r} is one sequence file")
    try:
        paths = expand_pose_args(_pose_args(raw["poses"], base, label))
        sha = _file_sha256(corr)
        inputs = _job_inputs(paths, corr, cache)
        outputs, file = _job_outputs(paths, inputs, corr, out_dir / output, out_opts.format)
        regions_key = _regions_key(regions, label)
    except InputError as exc:
        raise InputError(f"{label}: {exc}") from None
    except OSError as exc:
        raise InputError(f"{label}: cannot read {exc.filename or corr}: {exc.strerror or exc}") from None
    fps = out_opts.fps if out_opts.fps is not None else inputs["fps"]
    extra = dict(frames=inputs["frames"], names=inputs["names"], stamps=inputs["stamps"])
    return BatchJob(
        i, output, corr, sha, inputs["poses"], outputs, options, regions, out_opts, file=file, fps=fps,
        regions_key=regions_key, **extra,
    )  # fmt: skip


def _regions_key(regions: Regions, label: str) -> str:
    """The regions' key, every file named in them present and regular."""
    import stat

    from ..io._input import file_kind

    for name, path in regions.files().items():
        try:
            mode = os.stat(path).st_mode
        except OSError as exc:
            raise InputError(f"{name} {path}: {(exc.strerror or 'cannot be read').lower()}") from None
        if not stat.S_ISREG(mode):
            raise InputError(f"{name} {path}: it is {file_kind(mode)}, not a regular file")
    return regions.key()


def _job_inputs(paths: list[Path], corr_path: str, cache: dict) -> dict:
    """Every pose of a job's files, in order: ``poses`` (the file of each), ``frames``, ``names``,
    the sequences' ``stamps`` and the output ``fps``; each sequence checked against the
    correspondence's source mesh (vertex count and faces), its frames not yet read."""
    poses, frames, names, stamps, fps = [], [], [], [], None
    for p in paths:
        if not is_sequence_file(p):
            poses.append(str(p))
            frames.append(-1)
            names.append(p.stem)
            continue
        head = read_sequence_header(p)
        src = _cached_correspondence(corr_path, cache)
        check_same_mesh(
            str(p), head.n_vertices, head.F, len(src.V_src), src.F_src, "correspondence's source mesh",
            "vertices per frame",
        )  # fmt: skip
        st = os.stat(p)
        poses += [str(p)] * head.n_frames
        frames += range(head.n_frames)
        names += head.names
        stamps.append((str(p), st.st_size, st.st_mtime_ns))
        fps = head.fps if fps is None else fps
    return {
        "poses": tuple(poses),
        "frames": tuple(frames),
        "names": tuple(names),
        "stamps": tuple(stamps),
        "fps": 24.0 if fps is None else fps,
    }


def _job_outputs(paths: list[Path], inputs: dict, corr: str, out: Path, ext: str) -> tuple[tuple, str | None]:
    """A folder output's file per pose (the names ``deftransfer transfer`` gives them), or a
    sequence output's one file: not an input, a folder, a link or a device; distinct frame names."""
    from ..io import check_destination

    if not is_sequence_file(out):
        names = list(inputs["names"]) if inputs["stamps"] else None
        planned = plan_outputs(SimpleNamespace(path=corr), paths, out, ext, names=names)
        return tuple(map(str, planned)), None
    check_names(inputs["names"], len(inputs["names"]), f"output {out}", "pose")
    blocked = next((d for d in out.parents if d.exists() and not d.is_dir()), None)
    if blocked is not None:
        raise InputError(f"cannot write {out}: {blocked} is a file, not a folder")
    real = os.path.realpath(out)
    for p in [*paths, corr]:
        if os.path.realpath(p) == real:
            raise InputError(f"cannot write {out}: it is also an input ({p})")
    check_destination(out)
    return (), str(out)


def _cached_correspondence(path: str, cache: dict):
    """The correspondence file at ``path``, loaded once per :func:`read_jobs`."""
    from ..io import load_correspondence

    key = os.path.realpath(path)
    if key not in cache:
        cache[key] = load_correspondence(path)
    return cache[key]


def read_jobs(path: str | os.PathLike, out_dir: str | os.PathLike) -> list[BatchJob]:
    """Read and check a jobs file: every job, every file it names, every output it would write.

    Parameters
    ----------
    path : path
        A YAML (``.yaml``, ``.yml``; read with ``yaml.safe_load``) or JSON file, at most
        :data:`MAX_JOBS_BYTES`, holding a mapping with one key, ``jobs``: a list of jobs, each a
        mapping with ``correspondence`` (a file from ``deftransfer correspond``), ``poses`` (a mesh
        file, a one-file sequence, a glob, or a list of them), ``output`` (a sub-folder of
        ``out_dir``, or a sequence file below it: ``.npz``, ``.usd``, ``.usda``, ``.usdc``) and
        optionally any field of :class:`~deftransfer.options.TransferOptions` (``formulation``,
        ``weighting``, ``backend``, ``unmatched``, ``region_depth``, ``hold_regions``, ``robust``,
        ``robust_params``), of :class:`~deftransfer.options.Regions` (``weights``, ``rest_mask``,
        ``rigid_masks``, ``pin``, ``stabilize``: files) and ``format``, ``normals``, ``fps``,
        ``start_frame``. At most :data:`MAX_JOBS` jobs; YAML aliases are refused. Relative paths are
        relative to the jobs file's folder.
    out_dir : path
        The batch's output folder (it need not exist yet).

    Returns
    -------
    list of BatchJob

    Raises
    ------
    InputError
        Naming the jobs file and the job: a file that cannot be read or parsed, an unknown or
        missing key, a bad option, a missing correspondence, a pattern that matches nothing, two
        poses of a job with one output name, an output that would replace an input, that leaves
        ``out_dir``, that is another job's output or parts folder or inside one, or whose extension is not a
        sequence's; a sequence input that is missing, not a sequence, or not of the
        correspondence's source mesh (vertex count, faces).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> _ = (d / "jobs.yaml").write_text("jobs: []\\n")
    >>> read_jobs(d / "jobs.yaml", d / "out")
    Traceback (most recent call last):
    ...
    deftransfer.errors.InputError: ...jobs.yaml: 'jobs' should be a non-empty list of jobs, got []
    """
    path, out_dir = Path(path), Path(out_dir)
    shown = os.fspath(path)
    doc = _load_document(path)
    if not isinstance(doc, dict) or set(doc) != {"jobs"}:
        got = sorted(map(str, doc)) if isinstance(doc, dict) else type(doc).__name__
        raise InputError(f"{shown}: the file should hold a mapping with one key, 'jobs', got {got}")
    raw = doc["jobs"]
    if not isinstance(raw, list) or not raw:
        raise InputError(f"{shown}: 'jobs' should be a non-empty list of jobs, got {raw!r}")
    if len(raw) > MAX_JOBS:
        raise InputError(f"{shown}: {len(raw)} jobs, more than the {MAX_JOBS} one jobs file may hold")
    heads = [_job_head(i, r, out_dir, shown) for i, r in enumerate(raw)]
    _check_overlaps([h[1] for h in heads], shown)  # before any per-job work
    base, cache = path.parent, {}
    return [_parse_job(i, r, base, out_dir, heads[i], cache) for i, r in enumerate(raw)]


def parts_folder_name(output: str) -> str:
    """The folder (relative, like ``output``) where a sequence output's parts are kept."""
    head, name = os.path.split(output)
    return os.path.join(head, f".{name}.parts")


def _check_overlaps(outputs: list[str], shown: str) -> None:
    """No two jobs may write the same output, one inside another's, or into another's parts folder."""
    owner: dict[str, int] = {}
    for i, out in enumerate(outputs):
        for name in (out, parts_folder_name(out)) if is_sequence_file(out) else (out,):
            if name in owner:
                j = owner[name]
                what = "the same output as" if name == out else "the parts folder of"
                raise InputError(f"{shown}: job {i + 1} (output {out!r}) has {what} job {j + 1}")
            owner[name] = i
    for i, out in enumerate(outputs):
        parent = os.path.dirname(out)
        while parent:
            if parent in owner:
                j = owner[parent]
                what = "parts folder" if parent != outputs[j] else "output"
                raise InputError(
                    f"{shown}: job {i + 1} (output {out!r}) is inside the {what} of job {j + 1} ({parent!r})"
                )
            parent = os.path.dirname(parent)
