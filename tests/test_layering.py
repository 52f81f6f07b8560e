"""The layers, read off the folders and checked on the source (every import, at any depth):

0. maths: ``plant/*`` and ``agents/*`` except the nodes: no middleware, no clock, no OS, no files;
1. ``protocol/``: messages, keys, configuration, the transport, sessions and liveliness;
2. nodes: ``plant/node.py``, ``agents/node.py``, ``agents/host.py`` (several agents in one process);
3. ``launch/``: launcher, supervisor, recorder, replay, compare, the CLI. Nothing imports it.

A module imports only from its own layer or below, and the modules import no cycle. No module uses
another's private names, and no comment holds a measured figure or a piece of history.
"""

from __future__ import annotations

import ast
import io
import json
import re
import subprocess
import sys
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("plant", "agents", "protocol", "launch")
#: node modules (host: several agents in one process; outbox: the messages an agent builds; tickstate: an agent
#: node's state between messages and its timing rules)
NODES = {
    "plant.node",
    "plant.pnpnode",
    "agents.node",
    "agents.host",
    "agents.pnpnode",
    "agents.outbox",
    "agents.tickstate",
}
#: what the maths may not import: middleware, serialisation, clocks, the OS, files, introspection
FORBIDDEN_IN_MATHS = {
    "zenoh",
    "msgpack",
    "mcap",
    "time",
    "os",
    "io",
    "json",
    "inspect",
    "pathlib",
    "socket",
    "subprocess",
    "threading",
    "signal",
    "tomllib",
    "logging",
}
#: What a maths module may import all the same, and why: the system file is data the system
#: reads (``System.from_toml``); a compiled problem serialises itself to bytes in memory
#: (``io.BytesIO``, a JSON header) and keys the cache by its builders' source (``inspect``).
ALLOWED_IN_MATHS = {"plant.system": {"tomllib", "pathlib"}, "agents.compiled": {"io", "json", "inspect"}}


def modules() -> dict[str, Path]:
    return {
        f"{p.parent.name}.{p.stem}": p
        for pkg in PACKAGES
        for p in sorted((ROOT / pkg).glob("*.py"))
        if p.stem != "__init__"
    }


def layer(module: str) -> int:
    pkg = module.split(".")[0]
    if module in NODES:
        return 2
    return {"plant": 0, "agents": 0, "protocol": 1, "launch": 3}[pkg]


def imports(module: str, path: Path) -> tuple[set[str], set[str]]:
    """``(rdlmpc modules, top-level outside packages)`` imported anywhere in ``path``."""
    pkg = module.split(".")[0]
    inside, outside = set(), set()
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):  # imports for annotations only never run: not an edge
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            node.body = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("rdlmpc."):
                    inside.add(".".join(a.name.split(".")[1:3]))
                else:
                    outside.add(a.name.split(".")[0])
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module:
                if node.module.startswith("rdlmpc."):
                    inside.add(".".join(node.module.split(".")[1:3]))
                else:
                    outside.add(node.module.split(".")[0])
            elif node.level == 1:
                inside.add(f"{pkg}.{node.module}" if node.module else pkg)
            elif node.level == 2 and node.module:
                inside.add(".".join(node.module.split(".")[:2]))
    known = modules()
    return {m for m in inside if m in known}, outside


MODULES = modules()


@pytest.mark.parametrize("module", sorted(MODULES))
def test_each_module_imports_only_its_layer_or_below(module: str) -> None:
    inside, outside = imports(module, MODULES[module])
    up = {m for m in inside if layer(m) > layer(module)}
    assert not up, f"{module} (layer {layer(module)}) imports upward: {sorted(up)}"
    if layer(module) == 0:
        bad = outside & (FORBIDDEN_IN_MATHS - ALLOWED_IN_MATHS.get(module, set()))
        assert not bad, f"{module} is maths but imports {sorted(bad)}"


def test_nothing_imports_launch_and_there_is_no_cycle() -> None:
    graph = {m: imports(m, p)[0] - {m} for m, p in MODULES.items()}
    assert not [m for m, deps in graph.items() if layer(m) < 3 and any(d.startswith("launch.") for d in deps)]
    state: dict[str, int] = {}  # 1: on the path, 2: done

    def visit(m: str, path: list[str]) -> None:
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join([*path[path.index(d) :], d]))
            if d not in state:
                visit(d, [*path, d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_the_layers_cover_every_module() -> None:
    assert {
        "protocol.transport",
        "protocol.zenohcfg",
        "protocol.security",
        "plant.node",
        "agents.node",
        "launch.run",
        "agents.lmi",
    } <= set(MODULES)


#: The size rules: a module under this many lines (in ruff format's layout, the tree's), a function at most
#: this many statements unless its docstring says why it is long (the word "long" in it). Statements, counted
#: on the syntax tree, not lines: the formatter rewraps a signature or a call over many lines, never a
#: statement, so the rule measures what the function does, not how it is laid out.
MODULE_LINES = 700
FUNCTION_STATEMENTS = 60


def statements(node: ast.AST) -> int:
    """The statements inside a function (its own ``def`` not counted; a nested function's are)."""
    return sum(isinstance(n, ast.stmt) for n in ast.walk(node)) - 1


def test_modules_and_functions_are_small() -> None:
    big, long_ = [], []
    for name, path in MODULES.items():
        text = path.read_text()
        if len(text.splitlines()) >= MODULE_LINES:
            big.append(f"{name}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = statements(node)
                if n > FUNCTION_STATEMENTS and "long" not in (ast.get_docstring(node) or "").lower():
                    long_.append(f"{name}.{node.name}: {n} statements")
    assert not big, f"modules of {MODULE_LINES} lines or more: {big}"
    assert not long_, f"functions over {FUNCTION_STATEMENTS} statements whose docstring does not say why: {long_}"


#: The agents modules the configuration may load: the methods' names, the controllers' common types
#: (``BACKENDS``) and each controller's params-only module. Any other (a controller, its solvers) it must not.
CONFIG_MAY_LOAD = {"agents.methods", "agents.base"} | {
    m for m in MODULES if m.startswith("agents.") and m.endswith("_params")
}


@pytest.mark.timeout(60)
def test_the_configuration_does_not_import_the_controllers() -> None:
    """Checked in a fresh interpreter: what ``import rdlmpc.protocol.config`` leaves in ``sys.modules``."""
    code = (
        "import json, sys; import rdlmpc.protocol.config; "
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in ('rdlmpc', 'cvxpy', 'clarabel'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=50)
    assert out.returncode == 0, out.stderr
    loaded = json.loads(out.stdout)
    assert not [m for m in loaded if m.split(".")[0] in ("cvxpy", "clarabel")], loaded
    agents = {m.removeprefix("rdlmpc.") for m in loaded if m.startswith("rdlmpc.agents.")}
    extra = sorted(agents - CONFIG_MAY_LOAD)
    assert not extra, f"the configuration imports controller modules: {extra}"
    assert {"agents.rdlmpc_params", "agents.cmpc_params", "agents.dmpc_params", "agents.l1_params"} <= agents


#: Private names one module imports from another: none may be added.
PRIVATE_IMPORTS_PENDING: dict[str, set[str]] = {}


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def private_imports(path: Path) -> set[str]:
    """The private names ``path`` takes from another rdlmpc module: ``from .x import _y``, and ``x._y`` on an
    rdlmpc module or name it imported."""
    tree = ast.parse(path.read_text())
    found, ours = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.level > 0 or (node.module or "").startswith("rdlmpc")):
            found |= {a.name for a in node.names if _private(a.name)}
            ours |= {a.asname or a.name for a in node.names}
        elif isinstance(node, ast.Import):
            ours |= {(a.asname or a.name).split(".")[0] for a in node.names if a.name.startswith("rdlmpc")}
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Attribute)
            and isinstance(node.value, ast.Name)
            and node.value.id in ours
            and _private(node.attr)
        ):
            found.add(node.attr)
    return found


def test_no_module_uses_another_modules_private_names() -> None:
    """A name with a leading underscore is its module's own: another module that needs it needs it public."""
    found = {m: private_imports(p) for m, p in MODULES.items()}
    new = {m: sorted(names - PRIVATE_IMPORTS_PENDING.get(m, set())) for m, names in found.items()}
    assert not {m: n for m, n in new.items() if n}, f"private names used across modules: {new}"
    gone = {m: sorted(names - found.get(m, set())) for m, names in PRIVATE_IMPORTS_PENDING.items()}
    assert not {m: n for m, n in gone.items() if n}, f"no longer imported, strike them off: {gone}"


#: What a measured figure or a piece of history looks like in a comment: a time or a size with its unit, a
#: percentage faster or slower, an issue number, "it used to". Measurements belong in docs/performance.md
#: (where a new one replaces the old), history in git; a comment says why the code is as it is.
FIGURE_IN_COMMENT = re.compile(
    r"\b\d+(\.\d+)?\s?(ms|µs|us|ns|MB|GB|kB|KiB|MiB)\b|\b\d+(\.\d+)? ?% (faster|slower)"
    r"|\bissue \d+|\bit used to\b",
    re.IGNORECASE,
)


def comments(path: Path) -> list[tuple[int, str]]:
    """Every comment and every docstring line of ``path``, with its line number."""
    text = path.read_text()
    out = [
        (t.start[0], t.string)
        for t in tokenize.generate_tokens(io.StringIO(text).readline)
        if t.type == tokenize.COMMENT
    ]
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            out += [(node.lineno + i, line) for i, line in enumerate(node.value.value.splitlines())]
    return out


def test_comments_hold_no_measured_figures_nor_history() -> None:
    found = [
        f"{m}:{n}: {line.strip()}"
        for m, p in MODULES.items()
        for n, line in comments(p)
        if FIGURE_IN_COMMENT.search(line)
    ]
    assert not found, "figures or history in comments (docs/performance.md holds the figures):\n" + "\n".join(found)


#: The one module that re-exports on purpose: the public facade (docs/api.md), one import for a user.
FACADES = {"launch.api"}
#: Where imports of rdlmpc names are checked: the packages, and the code that uses them.
IMPORTERS = (*PACKAGES, "tests", "benchmarks")


def _module_of(name: str) -> str | None:
    """``plant.system`` for ``rdlmpc.plant.system``, if it is one of the package modules."""
    short = name.removeprefix("rdlmpc.")
    return short if name.startswith("rdlmpc.") and short in MODULES else None


def _top_level(tree: ast.Module) -> list[ast.stmt]:
    """A module's statements at its top level, through ``if`` / ``try`` / ``with`` blocks."""
    out, todo = [], list(tree.body)
    while todo:
        s = todo.pop(0)
        out.append(s)
        if isinstance(s, (ast.If, ast.Try, ast.With)):
            for block in ("body", "orelse", "finalbody", "handlers"):
                for b in getattr(s, block, []):
                    todo += b.body if isinstance(b, ast.ExceptHandler) else [b]
    return out


def _source(node: ast.ImportFrom, package: str | None) -> str | None:
    """The rdlmpc module an import takes from (``plant.system``), or None for any other."""
    if node.level == 0:
        return _module_of(node.module or "")
    if package is None:
        return None
    name = ".".join(package.split(".")[: 2 - node.level] + [node.module or ""])
    return name if name in MODULES else None


def defined_names(module: str) -> set[str]:
    """The names ``module`` binds itself: its functions, classes, assignments, and what it imports from outside
    rdlmpc. A name it imports from another rdlmpc module is not among them: that module is its home."""
    names = set()
    for s in _top_level(ast.parse(MODULES[module].read_text())):
        if isinstance(s, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(s.name)
        elif isinstance(s, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            for t in s.targets if isinstance(s, ast.Assign) else [s.target]:
                names |= {n.id for n in ast.walk(t) if isinstance(n, ast.Name)}
        elif isinstance(s, ast.Import):
            names |= {a.asname or a.name.split(".")[0] for a in s.names}
        elif isinstance(s, ast.ImportFrom) and _source(s, module.split(".")[0]) is None:
            names |= {a.asname or a.name for a in s.names}
    return names


def test_every_rdlmpc_name_is_imported_from_its_home() -> None:
    """``from rdlmpc.M import name`` only where ``M`` defines ``name``: a module that imports a name to pass it on
    (a re-export) gives it a second address, and a reader looks for it in the wrong file. In the packages, the
    tests and the benchmarks; the facade (``FACADES``) is the one address a user imports from."""
    defined = {m: defined_names(m) for m in MODULES}
    found = []
    for folder in IMPORTERS:
        for path in sorted((ROOT / folder).rglob("*.py")):
            package = folder if folder in PACKAGES else None
            for node in ast.walk(ast.parse(path.read_text())):
                src = _source(node, package) if isinstance(node, ast.ImportFrom) else None
                if src is None or src in FACADES:
                    continue
                found += [
                    f"{path.relative_to(ROOT)}:{node.lineno}: {a.name} from {src}"
                    for a in node.names
                    if a.name not in defined[src]
                ]
    assert not found, "names imported from a module that only imported them:\n" + "\n".join(found)


def test_all_lists_only_the_modules_own_names() -> None:
    """A module's ``__all__`` names what it defines, not what it imported (the facade excepted)."""
    found = {}
    for module, path in MODULES.items():
        for s in ast.parse(path.read_text()).body:
            if isinstance(s, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in s.targets):
                listed = {e.value for e in s.value.elts if isinstance(e, ast.Constant)}
                if module not in FACADES and listed - defined_names(module):
                    found[module] = sorted(listed - defined_names(module))
    assert not found, f"__all__ lists names defined elsewhere: {found}"
