"""The package's dependencies point one way: its modules import one another without a
cycle (imports inside functions included), none imports another module's private name,
and only the command line imports the command line. Read from the source (ast), so the
check needs no JAX."""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "dlojax"


def _modules():
    out = {}
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _owner(name):
    """The module of the package that a dotted name lies in."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name


def _imports(name):
    """(module imported, name taken from it or None) for every import in ``name``."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            yield from ((a.name, None) for a in node.names if a.name.startswith("dlojax"))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            if base.startswith("dlojax"):
                yield from ((base, a.name) for a in node.names)


def _graph():
    edges = {}
    for name in MODULES:
        deps = set()
        for mod, attr in _imports(name):
            full = f"{mod}.{attr}" if attr else mod
            deps.add(full if full in MODULES else _owner(mod))
        deps.discard(name)
        edges[name] = deps
    return edges


def _cycle(edges):
    """One import cycle as a list of modules, or None (depth-first search)."""
    state, stack = {}, []

    def visit(v):
        state[v] = "open"
        stack.append(v)
        for w in sorted(edges[v]):
            if state.get(w) == "open":
                return stack[stack.index(w):] + [w]
            if w not in state and (found := visit(w)):
                return found
        state[v] = "done"
        stack.pop()
        return None

    for v in sorted(edges):
        if v not in state and (found := visit(v)):
            return found
    return None


def test_the_package_is_found():
    assert {"dlojax", "dlojax.labeling.api", "dlojax.cli.label", "dlojax.field"} <= set(MODULES)


def test_no_import_cycle():
    assert _cycle(_graph()) is None


def test_the_cycle_finder_finds_a_cycle():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("name", sorted(MODULES))
def test_no_private_name_of_another_module(name):
    taken = [f"{mod}.{attr}" for mod, attr in _imports(name)
             if attr and attr.startswith("_") and f"{mod}.{attr}" not in MODULES
             and _owner(mod) != name]
    assert taken == [], f"{name} imports private names {taken}"


def test_only_the_command_line_imports_the_command_line():
    users = sorted(n for n, deps in _graph().items()
                   if not n.startswith("dlojax.cli") and any(d.startswith("dlojax.cli")
                                                               for d in deps))
    assert users == ["dlojax.__main__"]
