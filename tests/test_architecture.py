"""The package's rooms and the one-way flow between them (maintainers/architecture.md), checked on the source.

The stages work on arrays and import neither the files layer nor the workflows; only the workflow
layer (``workflows``, ``batch``) and the command line join them; no room reaches into another's
private names; each optional library is imported in its own rooms; the code stays within its size
limits. Checked with ``ast`` on the
source files, so a violation fails here rather than in a review.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import deftransfer as dt

SRC = Path(dt.__file__).resolve().parent


def _modules() -> dict[str, Path]:
    """Dotted name below ``deftransfer`` (``io.obj``, ``transfer``) → source file."""
    out = {}
    for p in sorted(SRC.rglob("*.py")):
        rel = p.relative_to(SRC).with_suffix("")
        parts = [x for x in rel.parts if x != "__init__"]
        out[".".join(parts)] = p
    return out


def _imports(path: Path, name: str) -> set[str]:
    """Modules of the package that ``path`` imports (dotted below ``deftransfer``), and external roots."""
    tree = ast.parse(path.read_text())
    package = name.split(".")[:-1] if path.name != "__init__.py" else name.split(".")
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
                mod = ".".join([*base, node.module] if node.module else base)
                found.add("deftransfer." + mod if mod else "deftransfer")
                if not node.module:  # from . import geometry
                    found.update("deftransfer." + ".".join([*base, a.name]).strip(".") for a in node.names)
            else:
                found.add(node.module)
    return found


def _imports_of(name: str) -> set[str]:
    return _imports(_modules()[name], name)


def test_import_parser_sees_relative_imports():
    assert "deftransfer.geometry" in _imports_of("transfer")
    assert "numpy" in _imports_of("transfer")


#: The stages work on arrays: none imports the files layer, the workflows, batch or the command line.
STAGES = ("preprocess", "correspondence", "transfer", "geometry", "landmarks", "linalg", "options")
OUTER = ("deftransfer.io", "deftransfer.workflows", "deftransfer.batch", "deftransfer.cli")


def _room(name: str) -> str:
    """The room of a module: its package below ``deftransfer`` (``io``, ``workflows``, ``batch``,
    ``viz``), or the module itself."""
    return name.split(".")[0]


@pytest.mark.parametrize("module", STAGES)
def test_stages_import_no_outer_layer(module):
    imported = _imports_of(module)
    bad = sorted(i for i in imported if any(i == o or i.startswith(o + ".") for o in OUTER))
    assert not bad, f"{module} imports {bad}"


def test_workflows_and_batch_flow_one_way():
    for name in _modules():
        if _room(name) == "workflows":
            bad = {i for i in _imports_of(name) if i.startswith(("deftransfer.cli", "deftransfer.batch"))}
            assert not bad, f"{name} imports {sorted(bad)}"
        if _room(name) == "batch":
            wf = {i for i in _imports_of(name) if i.startswith("deftransfer.workflows")}
            assert wf <= {"deftransfer.workflows.common"}, f"{name} imports {sorted(wf)}"


def _private_imports(path: Path, name: str):
    """``(module, name)`` of every ``from X import _name`` in a file, X dotted below deftransfer."""
    package = name.split(".")[:-1] if path.name != "__init__.py" else name.split(".")
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package[: len(package) - (node.level - 1)] if node.level > 1 else package
            mod = ".".join([*base, node.module] if node.module else base)
            for a in node.names:
                if a.name.startswith("_") and not a.name.startswith("__"):
                    yield mod, a.name


def test_no_private_name_crosses_a_room():
    """A room may use its own private helpers, never another room's (``from ..workflows import _x``)."""
    modules = _modules()
    crossing = sorted(
        f"{name} imports {mod}.{n}"
        for name, path in modules.items()
        for mod, n in _private_imports(path, name)
        if _room(mod) != _room(name) and f"{mod}.{n}".strip(".") not in modules  # a module is no name
    )
    assert not crossing, crossing


@pytest.mark.parametrize(
    "library, owners",
    [
        ("polyscope", {"viz"}),
        ("pymeshlab", {"preprocess"}),
        ("pxr", {"io"}),
        ("pygltflib", {"io"}),
        ("dask", {"batch"}),
        ("distributed", {"batch"}),
        ("cvxopt", {"linalg"}),
        ("bpy", {"blender"}),
    ],
)
def test_each_optional_library_has_its_rooms(library, owners):
    users = {n for n in _modules() if any(i.split(".")[0] == library for i in _imports_of(n))}
    assert {_room(u) for u in users} <= owners, f"{library} imported in {sorted(users)}"


#: Size limits of the code: a function's parameters and lines of code (no blank, comment or
#: docstring lines), a class's lines, a module's lines; the workflows' and batch's files are smaller.
MAX_PARAMETERS = 12
MAX_FUNCTION_CODE_LINES = 60
MAX_CLASS_LINES = 300
MAX_MODULE_LINES = 1200
MAX_WORKFLOW_LINES = 600


def _code_lines(lines: list[str], node) -> int:
    docs = set()
    for n in ast.walk(node):
        body = getattr(n, "body", None)
        if (
            isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            docs.update(range(body[0].lineno, body[0].end_lineno + 1))
    count = 0
    for i in range(node.lineno, node.end_lineno + 1):
        text = lines[i - 1].strip()
        if text and not text.startswith("#") and i not in docs:
            count += 1
    return count


def _sizes():
    """(kind, where, size) of every function, class and module of the package."""
    for name, path in _modules().items():
        text = path.read_text()
        lines = text.splitlines()
        yield "module", name, len(lines)
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                a = node.args
                params = [*a.posonlyargs, *a.args, *a.kwonlyargs]
                n = len(params) + (a.vararg is not None) + (a.kwarg is not None)
                n -= bool(params) and params[0].arg in ("self", "cls")
                yield "parameters", f"{name}.{node.name}", n
                yield "function", f"{name}.{node.name}", _code_lines(lines, node)
            elif isinstance(node, ast.ClassDef):
                yield "class", f"{name}.{node.name}", node.end_lineno - node.lineno + 1


def test_code_sizes_within_limits():
    over = []
    for kind, where, n in _sizes():
        limit = {
            "parameters": MAX_PARAMETERS,
            "function": MAX_FUNCTION_CODE_LINES,
            "class": MAX_CLASS_LINES,
            "module": MAX_WORKFLOW_LINES if _room(where) in ("workflows", "batch") else MAX_MODULE_LINES,
        }[kind]
        if n > limit:
            over.append(f"{kind} {where}: {n} > {limit}")
    assert not over, over


def test_size_check_sees_an_oversized_function():
    """The size check counts what it claims: a long function and a wide one are seen."""
    body = "\n".join(f"    x{i} = {i}  # a comment" for i in range(61))
    code = f'def f(a, b, c, d, e, f, g, h, i, j, k, l, m):\n    """doc\n\n    more"""\n\n    # note\n{body}\n'
    node = ast.parse(code).body[0]
    assert _code_lines(code.splitlines(), node) == 62  # the def line and 61 statements
    assert len(node.args.args) == 13 > MAX_PARAMETERS


def test_front_door_names_are_the_modules_own():
    import importlib

    for name, module in dt._EXPORTS.items():
        assert getattr(dt, name) is getattr(importlib.import_module(f"deftransfer.{module}"), name)
    assert set(dt._EXPORTS) <= set(dir(dt))
    assert set(dt.__all__) == {"__version__", *dt._EXPORTS}
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        dt.nope  # noqa: B018


def test_errors_are_one_family():
    for name in ("InputError", "NotPositiveDefiniteError", "MissingDependencyError", "ViewerError"):
        assert issubclass(getattr(dt, name), dt.DeftransferError)
    assert issubclass(dt.InputError, ValueError)


def test_typed_marker_ships():
    assert (SRC / "py.typed").is_file()
