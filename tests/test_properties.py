"""Property tests (hypothesis): transfer invariants on random, broken and awkward meshes, and no input at
all, valid or not, makes the toolkit raise anything but its own documented errors.

The documented errors are :class:`~deftransfer._checks.DeftransferError` subclasses:
:class:`~deftransfer._checks.InputError` (also a ``ValueError``) for input that cannot be used, and
:class:`~deftransfer.linalg.NotPositiveDefiniteError` (also a ``numpy.linalg.LinAlgError``) for a
system that is singular; anything else, or an error without a message, fails the example. Every test
whose examples can be accepted or refused counts its own outcomes and asks for a least count of each
branch once its examples have run (``_fuzz.assert_reached``): the strategies give a real share of
valid inputs (whole meshes, valid arrays in the forms a user passes them, intact files) and of invalid
ones, and a valid input must be accepted.

All tests are derandomized (the same examples on every run) and have no deadline.
"""

from __future__ import annotations

import io
import tempfile
import warnings
import zipfile
from collections import Counter
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _fuzz import assert_reached
from _meshes import icosphere, random_rotation
from deftransfer import geometry as geo
from deftransfer._checks import (
    MAX_COORDINATE,
    DeftransferError,
    InputError,
    as_faces,
    as_index_pairs,
    as_mesh,
    as_poses,
    as_vertices,
    check_coordinate_range,
)
from deftransfer.correspondence import CorrespondenceParams, compute_correspondence
from deftransfer.io import (
    load_correspondence,
    mesh_hash,
    read_mesh,
    read_triangle_pairs,
    save_correspondence,
    write_mesh,
)
from deftransfer.linalg import NotPositiveDefiniteError
from deftransfer.markers import validate_markers
from deftransfer.transfer import DeformationTransfer

DOCUMENTED = (InputError, NotPositiveDefiniteError)


def settings_(n: int, **kw):
    return settings(
        max_examples=n,
        derandomize=True,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large],
        **kw,
    )


def call(seen: Counter, fn, *args, **kwargs):
    """Run ``fn``; return its result, or None after a documented error. Counts ``"<name> ok"`` or
    ``"<name> refused"`` in ``seen``; any other exception propagates and fails the example."""
    try:
        out = fn(*args, **kwargs)
    except DeftransferError as exc:
        assert isinstance(exc, DOCUMENTED), f"undocumented {type(exc).__name__}: {exc}"
        assert str(exc), "an error without a message"
        seen[f"{fn.__name__} refused"] += 1
        return None
    seen[f"{fn.__name__} ok"] += 1
    return out


# ----------------------------------------------------------------------------------------------------
# strategies
# ----------------------------------------------------------------------------------------------------

seeds = st.integers(0, 2**32 - 1)


@st.composite
def sphere_pieces(draw, max_extra: int = 4):
    """Random pieces of an icosphere: a random subset of its faces (boundaries, holes, several parts,
    unreferenced vertices) or, in a share of the examples, all of them; perturbed vertices, plus a few random
    triangles over its vertices (a soup: non-manifold edges, repeated corners, duplicate faces)."""
    level = draw(st.sampled_from([0, 1, 1]))
    radii = draw(st.tuples(*[st.floats(0.5, 2.0)] * 3))
    V, F = icosphere(level, radii)
    rng = np.random.default_rng(draw(seeds))
    keep = rng.random(len(F)) < draw(st.floats(0.3, 1.0) | st.just(1.0))
    keep[rng.integers(len(F))] = True
    V = V + draw(st.floats(0.0, 0.1)) * rng.normal(size=V.shape)
    n_extra = draw(st.integers(0, max_extra))
    extra = rng.integers(0, len(V), size=(n_extra, 3))
    return V, np.r_[F[keep], extra].astype(np.int64)


@st.composite
def similarities(draw):
    rng = np.random.default_rng(draw(seeds))
    return (
        random_rotation(rng),
        draw(st.floats(0.2, 5.0)),
        rng.normal(scale=draw(st.floats(0.0, 10.0)), size=3),
    )


def random_pairs(rng, m_s, m_t, k):
    return np.c_[rng.integers(0, m_s, k), rng.integers(0, m_t, k)]


@st.composite
def transfer_cases(draw, max_k: int):
    """``(V_src, F_src, V_tgt, F_tgt, pairs, kind)``: two :func:`sphere_pieces` and triangle pairs of
    one of three kinds: ``"random"`` (1..max_k random pairs: parts of the target may have none),
    ``"covering"`` (every target triangle paired with a random source triangle, then random pairs) or
    ``"degenerate"`` (the target with zero-area triangles (a, a, b) added, and only these paired, so
    that no pair is usable)."""
    Vs, Fs = draw(sphere_pieces())
    Vt, Ft = draw(sphere_pieces())
    kind = draw(st.sampled_from(["random", "covering", "degenerate"]))
    rng = np.random.default_rng(draw(seeds))
    k = draw(st.integers(1, max_k))
    P = random_pairs(rng, len(Fs), len(Ft), k)
    if kind == "covering":
        P = np.r_[np.c_[rng.integers(0, len(Fs), len(Ft)), np.arange(len(Ft))], P]
    elif kind == "degenerate":
        a, b = rng.integers(0, len(Vt), (2, k))
        Ft = np.r_[Ft, np.c_[a, a, b]]
        P = np.c_[rng.integers(0, len(Fs), k), len(Ft) - k + np.arange(k)]
    return Vs, Fs, Vt, Ft, P, kind


def refused_for_degenerate_pairs(Vs, Fs, Vt, Ft, P):
    """A transfer may be refused only when every pair involves a degenerate triangle."""
    assert (geo.degenerate_faces(Vs, Fs)[P[:, 0]] | geo.degenerate_faces(Vt, Ft)[P[:, 1]]).all()


def usable_components(dt: DeformationTransfer):
    """Target vertices of the components whose energy terms are all real pairs (no identity face)."""
    m_s = dt.F_src.shape[0]
    comp = dt._label[dt.F_tgt[dt.pairs[:, 1], 0]]
    mixed = np.unique(comp[dt.pairs[:, 0] >= m_s])
    return (dt._label >= 0) & ~np.isin(dt._label, mixed)


# ----------------------------------------------------------------------------------------------------
# transfer invariants on random and broken meshes
# ----------------------------------------------------------------------------------------------------


def test_rest_pose_returns_the_target_rest_pose():
    seen = Counter()

    @settings_(250)
    @given(case=transfer_cases(60), form=st.sampled_from(["gradient", "paper"]))
    def examples(case, form):
        Vs, Fs, Vt, Ft, P, kind = case
        dt = call(seen, DeformationTransfer, Vs, Fs, Vt, Ft, P, formulation=form)
        if dt is None:
            refused_for_degenerate_pairs(Vs, Fs, Vt, Ft, P)
            return
        assert kind != "degenerate", "accepted with no usable pair"
        out = dt.transfer(Vs)
        assert np.isfinite(out).all()
        assert np.abs(out - Vt).max() <= 1e-8 * max(geo.bounding_box_diagonal(Vt), 1.0)

    examples()
    assert_reached(seen, {"DeformationTransfer ok": 120, "DeformationTransfer refused": 50})


def test_similarity_of_the_source_carried_over():
    seen = Counter()

    @settings_(250)
    @given(case=transfer_cases(80), sim=similarities())
    def examples(case, sim):
        Vs, Fs, Vt, Ft, P, kind = case
        R, s, t = sim
        dt = call(seen, DeformationTransfer, Vs, Fs, Vt, Ft, P)
        if dt is None:
            refused_for_degenerate_pairs(Vs, Fs, Vt, Ft, P)
            return
        out = dt.transfer(s * Vs @ R.T + t)
        assert np.isfinite(out).all()
        ok = usable_components(dt)
        diag = max(geo.bounding_box_diagonal(Vt), 1.0)
        parts = np.unique(dt._label[ok])
        seen["parts checked" if parts.size else "no part without identity triangles"] += 1
        for c in parts:  # each part moves rigidly (its own translation)
            sel = dt._label == c
            err = geo.translation_free_errors(out[sel], s * Vt[sel] @ R.T)
            assert err.max() <= 1e-7 * s * diag

    examples()
    assert_reached(seen, {"parts checked": 70, "DeformationTransfer refused": 45})


def test_self_transfer_reproduces_any_pose():
    seen = Counter()

    @settings_(200)
    @given(
        mesh=sphere_pieces(),
        seed=seeds,
        amount=st.floats(0.0, 1.0),
        form=st.sampled_from(["gradient", "paper"]),
    )
    def examples(mesh, seed, amount, form):
        V, F = mesh
        rng = np.random.default_rng(seed)
        W = V + amount * rng.normal(size=V.shape)
        # Any pose: robust=False, since a noisy pose's broken triangles are what the robust check replaces.
        P = np.c_[np.arange(len(F)), np.arange(len(F))]
        dt = call(seen, DeformationTransfer, V, F, V, F, P, formulation=form, robust=False)
        if dt is None:
            refused_for_degenerate_pairs(V, F, V, F, P)
            return
        out = dt.transfer(np.stack([W, V]))
        on_faces = dt._label >= 0
        scale = max(geo.bounding_box_diagonal(V), 1.0)
        assert np.abs(out[0][on_faces] - W[on_faces]).max() <= 1e-7 * scale
        assert np.abs(out[1] - V).max() <= 1e-8 * scale
        assert np.abs(dt.transfer(W) - out[0]).max() <= 1e-12 * scale  # a batch equals pose by pose

    examples()
    # Pieces of spheres hold usable triangles: refusal is not a branch of this test.
    assert_reached(seen, {"DeformationTransfer ok": 195})


@settings_(60)
@given(sim=similarities(), seed=seeds, n_markers=st.integers(3, 12))
def test_correspondence_with_random_marker_subsets_finds_the_identity(sim, seed, n_markers):
    """Target = a similarity of the source: any ≥ 3 markers (not on a line) align it exactly, so the
    correspondence is the identity and the transfer reproduces the target's motion."""
    R, s, t = sim
    V, F = icosphere(1)
    Vt = s * V @ R.T + t
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(V), n_markers, replace=False)
    params = CorrespondenceParams(w_C=(1.0, 100.0), resolves=(1, 2))
    res = compute_correspondence(V, F, Vt, F, np.c_[idx, idx], params)
    assert res.coverage_source == res.coverage_target == 1.0
    assert set(map(tuple, np.c_[np.arange(len(F)), np.arange(len(F))])) <= set(map(tuple, res.pairs))
    assert np.abs(res.V_src_deformed - Vt).max() < 1e-3 * geo.bounding_box_diagonal(Vt)


# ----------------------------------------------------------------------------------------------------
# fuzz: anything in, a result or a documented error out
# ----------------------------------------------------------------------------------------------------

special_floats = st.sampled_from([0.0, -0.0, 1.0, -1.0, 1e-300, 1e300, 1e160, np.nan, np.inf, -np.inf])
floats = st.floats(allow_nan=True, allow_infinity=True, width=64) | special_floats
ints = st.integers(-3, 40) | st.sampled_from([-(2**63), 2**63 - 1, 2**31])


@st.composite
def anything(draw, kind: str = "float"):
    """An argument as a user might pass it, right or wrong: arrays of any small shape and dtype,
    nested (possibly ragged) lists, scalars, strings, None."""
    which = draw(st.integers(0, 9))
    if which == 0:
        return draw(st.none() | st.text(max_size=5) | st.integers() | st.booleans() | floats)
    if which == 1:  # ragged or nested lists
        return draw(st.lists(st.lists(floats | ints, max_size=4), max_size=4))
    shape = draw(st.lists(st.integers(0, 5), min_size=0, max_size=3).map(tuple))
    n = int(np.prod(shape)) if shape else 1
    if which in (2, 3, 4, 5) and kind == "float":
        vals = draw(st.lists(floats, min_size=n, max_size=n))
        return np.array(vals, dtype=np.float64).reshape(shape)
    if which in (2, 3, 4, 5):
        dtype = draw(st.sampled_from(["i8", "i8", "u8", "f8", "O"]))
    else:
        dtype = draw(st.sampled_from(["f8", "f4", "i4", "i8", "u1", "?", "c16", "U3", "O"]))
    A = np.array(draw(st.lists(ints, min_size=n, max_size=n)) + [0], dtype=object)[:n].reshape(shape)
    try:
        return A.astype(dtype)
    except (ValueError, OverflowError, TypeError):
        return A


@st.composite
def as_a_user_gives(draw, A: np.ndarray):
    """The valid array ``A`` in a form a user might pass it, holding the same numbers: itself, a
    nested list, Fortran order, a strided view, read-only, a narrower dtype (float32 rounding of the
    values; int32, uint16), whole floats for indices, object dtype for coordinates."""
    forms = ["as is", "list", "fortran", "strided", "read-only", "narrow"]
    forms += ["object"] if A.dtype.kind == "f" else ["float"]
    form = draw(st.sampled_from(forms))
    if form == "list":
        return A.tolist()
    if form == "fortran":
        return np.asfortranarray(A)
    if form == "strided":
        return np.repeat(A, 2, axis=0)[::2]
    if form == "read-only":
        B = A.copy()
        B.flags.writeable = False
        return B
    if form == "narrow":
        return A.astype(np.float32 if A.dtype.kind == "f" else draw(st.sampled_from([np.int32, np.uint16])))
    if form in ("object", "float"):
        return A.astype(object if form == "object" else np.float64)
    return A


def holds(A: np.ndarray, given) -> bool:
    """Whether the 2-d array ``A`` holds the numbers of ``given`` (any nested sequence), entry by
    entry, as Python's ``float`` reads them: a statement about the values, not about the checker."""
    return A.tolist() == [[float(x) for x in row] for row in given]


def coordinate_range_checked(X) -> bool:
    """:func:`check_coordinate_range`, True when it passes."""
    check_coordinate_range(X)
    return True


def check_mesh_result(V, F):
    assert V.dtype == np.float64 and V.ndim == 2 and V.shape[1] == 3 and V.shape[0] > 0
    assert F.dtype == np.int64 and F.ndim == 2 and F.shape[1] == 3 and F.shape[0] > 0
    assert V.flags.c_contiguous and F.flags.c_contiguous and np.isfinite(V).all()
    assert F.min() >= 0 and F.max() < V.shape[0]


def test_validators_accept_or_refuse_cleanly():
    """Each argument is, half the time, valid (a mesh's vertices, its faces, vertex pairs in range,
    in one of the forms a user gives them) and must be accepted, else anything at all."""
    seen = Counter()

    @settings_(800)
    @given(mesh=sphere_pieces(), data=st.data())
    def examples(mesh, data):
        Vm, Fm = mesh
        ok_V, ok_F, ok_P, ok_n = (data.draw(st.booleans()) for _ in range(4))
        V = data.draw(as_a_user_gives(Vm) if ok_V else anything("float"))
        F = data.draw(as_a_user_gives(Fm) if ok_F else anything("int"))
        n = len(Vm) if ok_n else data.draw(st.integers(1, 8))
        if ok_P:
            k = data.draw(st.integers(1, min(n, 12)))
            rng = np.random.default_rng(data.draw(seeds))
            P = data.draw(as_a_user_gives(np.c_[rng.permutation(n)[:k], rng.permutation(n)[:k]]))
        else:
            P = data.draw(anything("int"))
        copies = [np.array(a, copy=True) if isinstance(a, np.ndarray) else a for a in (V, F, P)]
        out = call(seen, as_mesh, V, F)
        assert out is not None or not (ok_V and ok_F), "a valid mesh refused"
        if out is not None:
            check_mesh_result(*out)
            assert holds(out[0], V) and holds(out[1], F)
        for fn, args, valid in (
            (as_vertices, (V,), ok_V),
            (as_faces, (F, n), ok_F and ok_n),
            (as_poses, (V, n), ok_V and ok_n),
            (as_index_pairs, (P, n, n), ok_P),
            (validate_markers, (P, n, n), ok_P),
        ):
            got = call(seen, fn, *args)
            assert got is not None or not valid, f"{fn.__name__} refused a valid argument"
        scale = data.draw(st.sampled_from([1.0, 1e100, 1e149, 1e151, 1e200]))
        X = scale * (Vm if out is None else out[0])
        refused = call(seen, coordinate_range_checked, X) is None
        assert refused == bool(np.abs(X).max() > MAX_COORDINATE)
        for a, b in zip((V, F, P), copies):  # inputs are never modified
            if isinstance(a, np.ndarray):
                assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc")

    examples()
    least = {"as_mesh": 150, "as_vertices": 300, "as_faces": 150, "as_poses": 150, "as_index_pairs": 300}
    least |= {"validate_markers": 300, "coordinate_range_checked": 100}
    assert_reached(seen, {f"{fn} {outcome}": n for fn, n in least.items() for outcome in ("ok", "refused")})


def test_transfer_accepts_or_refuses_cleanly():
    """One argument at a time is replaced, half the time by the same value in another valid form (to
    be accepted), else by anything; the others stay valid. Poses likewise."""
    seen = Counter()

    @settings_(500)
    @given(
        mesh=sphere_pieces(),
        which=st.integers(0, 4),
        valid=st.booleans(),
        pose_valid=st.booleans(),
        data=st.data(),
    )
    def examples(mesh, which, valid, pose_valid, data):
        V, F = mesh
        args = [V, F, V, F, np.c_[np.arange(len(F)), np.arange(len(F))]]
        if valid:
            args[which] = data.draw(as_a_user_gives(args[which]))
        elif which in (0, 2):
            args[which] = data.draw(anything("float") | sphere_pieces().map(lambda m: m[0]))
        else:
            args[which] = data.draw(anything("int"))
        dt = call(seen, DeformationTransfer, *args)
        assert dt is not None or not valid, "a valid argument refused"
        if dt is None:
            return
        pose = data.draw(as_a_user_gives(V + 0.1) if pose_valid else anything("float"))
        poses_fit = dt.V_src.shape == V.shape  # not so when the source was replaced by another mesh's
        for X, valid_X in ((pose, pose_valid), (V, True), (np.stack([V, V + 1.0]), True)):
            out = call(seen, dt.transfer, X)
            assert out is not None or not (valid_X and poses_fit), "a valid pose refused"
            if out is not None:
                assert np.isfinite(out).all() and out.shape[-2:] == dt.V_tgt.shape

    examples()
    least = {"DeformationTransfer ok": 200, "DeformationTransfer refused": 100}
    assert_reached(seen, least | {"transfer ok": 400, "transfer refused": 50})


@st.composite
def mesh_and_markers(draw):
    """A piece of a sphere and markers: half the time 3..12 distinct vertices of its triangles paired
    with themselves (on the scaled copy), in a form a user gives them; else anything."""
    V, F = draw(sphere_pieces(max_extra=0))
    if draw(st.booleans()):
        return V, F, draw(anything("int")), False
    rng = np.random.default_rng(draw(seeds))
    used = np.unique(F)
    idx = rng.choice(used, draw(st.integers(3, min(12, used.size))), replace=False)
    return V, F, draw(as_a_user_gives(np.c_[idx, idx])), True


def test_correspondence_accepts_or_refuses_cleanly():
    """Valid markers on a whole sphere without degenerate triangles must be accepted; on pieces of it
    (unreferenced vertices, parts without a marker) they may be refused, as may anything."""
    seen = Counter()

    @settings_(150)
    @given(case=mesh_and_markers())
    def examples(case):
        V, F, markers, valid = case
        params = CorrespondenceParams(w_C=(1.0,), resolves=(1,))
        res = call(seen, compute_correspondence, V, F, 1.1 * V, F, markers, params)
        whole = np.unique(F).size == len(V) and geo.face_components(F, len(V))[0] == 1
        if valid and whole and not geo.degenerate_faces(V, F).any():
            seen["valid on a whole sphere"] += 1
            assert res is not None, "valid markers on a whole sphere refused"
        if res is not None:
            assert np.isfinite(res.V_src_deformed).all()
            assert res.pairs.dtype == np.int64 and (res.pairs >= 0).all()

    examples()
    least = {"compute_correspondence ok": 30, "compute_correspondence refused": 50}
    assert_reached(seen, least | {"valid on a whole sphere": 30})


# ----------------------------------------------------------------------------------------------------
# fuzz: files
# ----------------------------------------------------------------------------------------------------

_V, _F = icosphere(0)


def _valid_files() -> dict[str, bytes]:
    with tempfile.TemporaryDirectory() as d:
        out = {}
        for ext in ("obj", "off", "ply"):
            write_mesh(Path(d) / f"m.{ext}", _V, _F)
            out[ext] = (Path(d) / f"m.{ext}").read_bytes()
        save_correspondence(Path(d) / "c.npz", _V, _F, _V, _F, np.c_[np.arange(20), np.arange(20)], {"a": 1})
        out["npz"] = (Path(d) / "c.npz").read_bytes()
        buf = io.BytesIO()
        with zipfile.ZipFile(Path(d) / "c.npz") as z, zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as w:
            for info in z.infolist():
                w.writestr(info.filename, z.read(info))
        out["npz-stored"] = buf.getvalue()
    return out


VALID_FILES = _valid_files()
PAIRS_WRITTEN = np.c_[np.arange(20), np.arange(20)]


def fuzz_dir(tmp_path_factory) -> Path:
    """One folder under pytest's temporary folder for all examples (each overwrites its file)."""
    d = tmp_path_factory.getbasetemp() / "fuzz-files"
    d.mkdir(exist_ok=True)
    return d


PRINTABLE = st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=20)


@st.composite
def intact(draw, kind: str) -> bytes:
    """The valid file with only what its format ignores changed, at random: in OBJ and OFF comment and
    blank lines inserted (after OFF's first line), spaces and tabs around every line, any of the three
    line ends; in PLY comment and obj_info lines in the header; in ``.npz`` the members in any order,
    deflated at any level, and a zip comment."""
    data = VALID_FILES[kind]
    if kind in ("obj", "off"):
        lines = data.split(b"\n")
        where = st.integers(1 if kind == "off" else 0, len(lines) - 1)
        for pos, text in sorted(draw(st.lists(st.tuples(where, PRINTABLE | st.just("")), max_size=4)))[::-1]:
            lines.insert(pos, (f"# {text}" if text else "").encode())
        pad = draw(st.sampled_from([b"", b" ", b"\t", b" \t "]))
        lines = [pad + line + pad if line else line for line in lines]
        return draw(st.sampled_from([b"\n", b"\r\n", b"\r"])).join(lines)
    if kind == "ply":
        magic, fmt, rest = data.split(b"\n", 2)
        extra = draw(st.lists(st.tuples(st.sampled_from(["comment", "obj_info"]), PRINTABLE), max_size=3))
        return b"\n".join([magic, fmt, *(f"{key} {text}".encode() for key, text in extra), rest])
    buf = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        members = {info.filename: z.read(info) for info in z.infolist()}
    how = (
        {"compression": zipfile.ZIP_STORED} if kind == "npz-stored" else {"compression": zipfile.ZIP_DEFLATED}
    )
    if kind == "npz":
        how["compresslevel"] = draw(st.integers(0, 9))
    with zipfile.ZipFile(buf, "w", **how) as z:
        for name in draw(st.permutations(sorted(members))):
            z.writestr(name, members[name])
        z.comment = draw(PRINTABLE).encode()
    return buf.getvalue()


@st.composite
def broken(draw, kind: str) -> bytes:
    """The valid file cut short, with bytes flipped, inserted or deleted; or random bytes."""
    data = bytearray(VALID_FILES[kind])
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=300))
    for _ in range(draw(st.integers(1, 4))):
        if not data:
            break
        op = draw(st.integers(0, 3))
        i = draw(st.integers(0, len(data) - 1))
        if op == 0:
            data = data[:i]
        elif op == 1:
            data[i] = draw(st.integers(0, 255))
        elif op == 2:
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        else:
            del data[i : i + draw(st.integers(1, 16))]
    return bytes(data)


@st.composite
def mutated(draw, kind: str):
    """``(bytes, intact)``: about a third of the time an :func:`intact` file, else a :func:`broken` one
    (which may happen to stay valid). The share is drawn as a residue of a large integer, which
    hypothesis spreads evenly, unlike a choice among a few branches."""
    if draw(seeds) % 3 == 0:
        return draw(intact(kind)), True
    return draw(broken(kind)), False


def test_mesh_files_read_or_refused_cleanly(tmp_path_factory):
    seen = Counter()

    @settings_(600)
    @given(ext=st.sampled_from(["obj", "off", "ply"]), data=st.data())
    def examples(ext, data):
        blob, intact = data.draw(mutated(ext))
        path = fuzz_dir(tmp_path_factory) / f"x.{ext}"
        path.write_bytes(blob)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # polygons split into triangles: a warning, not an error
            out = call(seen, read_mesh, path)
        if intact:
            seen["intact"] += 1
            assert out is not None, "an intact file refused"
            assert np.array_equal(out[0], _V) and np.array_equal(out[1], _F)  # 17 digits: exact
        if out is not None:
            check_mesh_result(*out)

    examples()
    assert_reached(seen, {"intact": 150, "read_mesh ok": 150, "read_mesh refused": 200})


def test_correspondence_files_load_or_refused_cleanly(tmp_path_factory):
    seen = Counter()

    @settings_(400)
    @given(kind=st.sampled_from(["npz", "npz-stored"]), data=st.data())
    def examples(kind, data):
        blob, intact = data.draw(mutated(kind))
        path = fuzz_dir(tmp_path_factory) / "c.npz"
        path.write_bytes(blob)
        c = call(seen, load_correspondence, path)
        if intact:
            seen["intact"] += 1
            assert c is not None, "an intact file refused"
            assert np.array_equal(c.V_src, _V) and np.array_equal(c.F_tgt, _F)
            assert np.array_equal(c.pairs, PAIRS_WRITTEN)
        if c is not None:  # a flip that left it valid (e.g. in the zip comment): it is the same content
            assert mesh_hash(c.V_src, c.F_src) == c.hash_src and c.pairs.shape[1] == 2

    examples()
    assert_reached(seen, {"intact": 45, "load_correspondence ok": 45, "load_correspondence refused": 200})


@st.composite
def pair_file_texts(draw):
    """``(text, pairs)``: a well-formed file of ``pairs`` (non-negative integers apart by spaces or
    tabs, with comments, blank lines and any of the three line ends); :data:`PAIR_FILE_TEXTS` mixes
    these with random text (``pairs`` None)."""
    P = draw(st.lists(st.tuples(st.integers(0, 10**9), st.integers(0, 10**9)), min_size=1, max_size=8))
    lines = []
    for a, b in P:
        if draw(st.booleans()):
            lines.append(draw(st.sampled_from(["", "# a comment 1 2", "   ", "\t#"])))
        sep = draw(st.sampled_from([" ", "\t", "  \t "]))
        lines.append(
            draw(st.sampled_from(["", " "])) + f"{a}{sep}{b}" + draw(st.sampled_from(["", " ", " # x"]))
        )
    end = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    return end.join(lines) + draw(st.sampled_from(["", end])), np.array(P, dtype=np.int64)


GARBAGE_TEXT = st.text(alphabet="0123456789 -+.#\n\t\rxe,", max_size=80) | st.binary(max_size=60).map(
    lambda b: b.decode("latin-1")
)
PAIR_FILE_TEXTS = st.tuples(seeds, pair_file_texts(), GARBAGE_TEXT).map(
    lambda x: x[1] if x[0] % 2 else (x[2], None)  # half and half, as in mutated()
)


def test_triangle_pair_files_read_or_refused_cleanly(tmp_path_factory):
    seen = Counter()

    @settings_(300)
    @given(case=PAIR_FILE_TEXTS)
    def examples(case):
        text, pairs = case
        path = fuzz_dir(tmp_path_factory) / "p.txt"
        path.write_bytes(text.encode("latin-1", "replace"))
        P = call(seen, read_triangle_pairs, path)
        if pairs is not None:
            assert P is not None and np.array_equal(P, pairs), "a well-formed file misread"
        if P is not None:
            assert P.dtype == np.int64 and P.ndim == 2 and P.shape[1] == 2 and (P >= 0).all()

    examples()
    assert_reached(seen, {"read_triangle_pairs ok": 100, "read_triangle_pairs refused": 100})
