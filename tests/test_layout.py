"""The package's layout rules: commands are thin mains that import only the library (never another
command), no module-level import circle, no file over 700 lines, and every module opens with a
docstring that says what it owns."""

import ast
from pathlib import Path

import farc_jax

ROOT = Path(farc_jax.__file__).parent
MAX_LINES = 700


def modules() -> dict[str, Path]:
    out = {}
    for p in sorted(ROOT.rglob("*.py")):
        parts = p.relative_to(ROOT.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def top_level_imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The farc_jax modules `name` imports when it is loaded (its top-level statements only)."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in tree.body:
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name in known}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(base + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            for a in node.names:
                sub = f"{base}.{a.name}"
                if sub in known:
                    found.add(sub)
                elif base in known:
                    found.add(base)
    found.discard(name)
    return found


def test_no_command_imports_another_command():
    mods = modules()
    known = set(mods)
    for name, path in mods.items():
        if not name.startswith("farc_jax.commands."):
            continue
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):  # inside functions too
            if isinstance(node, ast.ImportFrom):
                target = f"farc_jax.commands.{node.module}" if node.level == 1 and node.module else (node.module or "")
                names = [f"farc_jax.commands.{a.name}" for a in node.names] if node.level == 1 and not node.module else []
                hits = [t for t in [target, *names] if t.startswith("farc_jax.commands.") and t in known]
                assert not hits, f"{name} imports the command {hits[0]}: shared code belongs in the library"


def test_no_import_circle():
    mods = modules()
    known = set(mods)
    graph = {n: top_level_imports(n, p, known) for n, p in mods.items()}
    state: dict[str, int] = {}

    def visit(n, stack):
        state[n] = 1
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                cycle = stack[stack.index(m):] + [m]
                raise AssertionError("import circle: " + " -> ".join(cycle))
            if m not in state:
                visit(m, stack + [m])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])


def test_files_are_short_and_say_what_they_own():
    for name, path in modules().items():
        text = path.read_text()
        assert len(text.splitlines()) <= MAX_LINES, f"{path} has {len(text.splitlines())} lines (at most {MAX_LINES})"
        assert ast.get_docstring(ast.parse(text)), f"{path} has no opening docstring"


def test_the_circle_check_sees_a_circle(tmp_path):
    """The circle test can fail: two modules importing each other at the top are found."""
    (tmp_path / "a.py").write_text("from farc_jax import b\n")
    (tmp_path / "b.py").write_text("from farc_jax import a\n")
    known = {"farc_jax.a", "farc_jax.b"}
    assert top_level_imports("farc_jax.a", tmp_path / "a.py", known) == {"farc_jax.b"}
    assert top_level_imports("farc_jax.b", tmp_path / "b.py", known) == {"farc_jax.a"}
