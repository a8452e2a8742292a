"""The package's layout rules: commands are thin mains that import only the library (never another
command), no import circle (neither at module level nor through an import inside a function), no
file over 700 lines, every module opens with a docstring that says what it owns, no module uses
another's private names, and the run loop's parts are handed a trainer, never import one."""

import ast
from pathlib import Path

import farc_jax

ROOT = Path(farc_jax.__file__).parent
MAX_LINES = 700


def modules(root: Path = ROOT) -> dict[str, Path]:
    """Every module of the package at `root`, by dotted name."""
    out = {}
    for p in sorted(root.rglob("*.py")):
        parts = p.relative_to(root.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _type_checking(node: ast.AST) -> bool:
    """`if TYPE_CHECKING:` (or `typing.TYPE_CHECKING`): a block that never runs."""
    test = getattr(node, "test", None)
    return isinstance(node, ast.If) and ((isinstance(test, ast.Name) and test.id == "TYPE_CHECKING")
                                         or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"))


def _nodes_that_run(tree: ast.AST):
    """Every node of `tree` but those inside `if TYPE_CHECKING:` blocks (their `else:` runs)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        todo += node.orelse if _type_checking(node) else list(ast.iter_child_nodes(node))


def imported_modules(name: str, path: Path, known: set[str], top_level_only: bool = True) -> set[str]:
    """The package modules `name` imports: when it is loaded (its top-level statements), or with
    `top_level_only=False` anywhere in it, imports inside functions and methods included. Imports
    under `if TYPE_CHECKING:` (names for annotations) never run and are not counted."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in (tree.body if top_level_only else _nodes_that_run(tree)):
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


def top_level_imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The package modules `name` imports when it is loaded (its top-level statements only)."""
    return imported_modules(name, path, known, top_level_only=True)


def import_circle(root: Path = ROOT, top_level_only: bool = False) -> list[str] | None:
    """The first import circle among the package's modules (`a -> b -> a`), or None. By default
    every import counts, those inside functions too: a function that imports a module above its
    own is a circle the moment it runs."""
    mods = modules(root)
    known = set(mods)
    graph = {n: imported_modules(n, p, known, top_level_only) for n, p in mods.items()}
    state: dict[str, int] = {}

    def visit(n, stack):
        state[n] = 1
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m, stack + [m])
                if found:
                    return found
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            found = visit(n, [n])
            if found:
                return found
    return None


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
    circle = import_circle(top_level_only=True)
    assert circle is None, "module-level import circle: " + " -> ".join(circle or [])


def test_no_import_circle_even_inside_functions():
    circle = import_circle()
    assert circle is None, "import circle (imports inside functions included): " + " -> ".join(circle or [])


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


def test_the_circle_check_sees_an_import_inside_a_function(tmp_path):
    """A planted circle that only a function's import closes is found in a package tree (relative
    and absolute spellings, a method's import too); the module-level check alone misses it, and the
    same tree without the function's import has no circle."""
    pkg = tmp_path / "farc_jax"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text('"""Package."""\n')
    (pkg / "sub" / "__init__.py").write_text('"""Subpackage."""\n')
    (pkg / "low.py").write_text('"""Low."""\nimport json\n')
    (pkg / "high.py").write_text('"""High."""\nfrom . import low\nfrom .sub import mid\n')
    (pkg / "sub" / "mid.py").write_text('"""Mid."""\nfrom .. import low\n')
    assert import_circle(pkg) is None
    (pkg / "low.py").write_text('"""Low."""\nimport json\n\n\ndef config():\n    from .high import thing\n')
    assert import_circle(pkg) == ["farc_jax.high", "farc_jax.low", "farc_jax.high"]
    assert import_circle(pkg, top_level_only=True) is None
    (pkg / "low.py").write_text('"""Low."""\n\n\nclass C:\n    def m(self):\n        import farc_jax.sub.mid\n')
    assert import_circle(pkg) == ["farc_jax.low", "farc_jax.sub.mid", "farc_jax.low"]


BUILDS_A_TRAINER = {"farc_jax.trainer", "farc_jax.trainers", "farc_jax.shift"}
"""The trainer and the two run-loop parts that build one (`trainers.PlainRun`, `shift.Phases`)."""
HANDED_A_TRAINER = ("farc_jax.loop", "farc_jax.sinks")
"""The run loop's other parts: handed the trainer the trainers' part built, they never import one,
so that a run's walk steps down into them and back without climbing (experiments/walk.py)."""


def trainer_imports(root: Path = ROOT) -> list[str]:
    """`part -> module` for every import of a trainer-building module by a part handed a trainer."""
    mods = modules(root)
    known = set(mods)
    return [f"{n} -> {m}" for n in HANDED_A_TRAINER if n in mods
            for m in sorted(imported_modules(n, mods[n], known, top_level_only=False) & BUILDS_A_TRAINER)]


def test_the_loop_s_parts_are_handed_a_trainer_and_never_import_one():
    assert trainer_imports() == []


def test_the_trainer_import_check_sees_a_planted_import_and_passes_annotations(tmp_path):
    pkg = tmp_path / "farc_jax"
    pkg.mkdir()
    for name in ("__init__", "trainer", "shift", "trainers", "sinks"):
        (pkg / f"{name}.py").write_text(f'"""{name}."""\n')
    (pkg / "loop.py").write_text('"""L."""\nfrom typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n'
                                 '    from .trainer import Trainer\n')
    assert trainer_imports(pkg) == []
    (pkg / "loop.py").write_text('"""L."""\nfrom typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n'
                                 '    pass\nelse:\n    from . import shift\n')
    assert trainer_imports(pkg) == ["farc_jax.loop -> farc_jax.shift"]  # the else branch runs
    (pkg / "loop.py").write_text('"""L."""\n\n\ndef build(cfg):\n    from .trainer import Trainer\n')
    assert trainer_imports(pkg) == ["farc_jax.loop -> farc_jax.trainer"]
    (pkg / "sinks.py").write_text('"""S."""\nimport typing\n\nif typing.TYPE_CHECKING:\n    import farc_jax.shift\n'
                                  'from . import trainers\n')
    assert trainer_imports(pkg) == ["farc_jax.loop -> farc_jax.trainer", "farc_jax.sinks -> farc_jax.trainers"]


def private_names(tree: ast.AST) -> set[str]:
    """The `_names` a module defines: its functions, classes, methods and the attributes it assigns
    (`self._x = ...`, `_x = ...`)."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            out.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            out.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            out.add(node.id)
    return {n for n in out if n.startswith("_") and not n.startswith("__")}


def private_access(root: Path = ROOT) -> list[str]:
    """Uses of another package module's private names (`obj._name`, where `_name` is defined in a
    module of the package other than the one using it and not in that one): `path:line: code`.
    A module's own privates and other libraries' (`os._exit`, envpool's `env._xla`, a NamedTuple's
    `_asdict`) are not counted."""
    mods = modules(root)
    trees = {n: ast.parse(p.read_text()) for n, p in mods.items()}
    defined = {n: private_names(t) for n, t in trees.items()}
    found = []
    for name, tree in trees.items():
        elsewhere = set().union(*(d for m, d in defined.items() if m != name)) - defined[name]
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and node.attr in elsewhere
                    and not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"))):
                found.append(f"{mods[name]}:{node.lineno}: {ast.unparse(node)}")
    return found


def test_no_module_reaches_into_another_module_s_privates():
    """What other modules need of a trainer (`rollout`, `over_seeds`, `per_seed`, `learn_phases`)
    is public API; `trainer._x` and every other module's `_x` stay inside their module."""
    assert private_access() == []


def test_the_private_access_check_sees_a_planted_use(tmp_path):
    pkg = tmp_path / "farc_jax"
    pkg.mkdir()
    (pkg / "__init__.py").write_text('"""Package."""\n')
    (pkg / "trainer.py").write_text('"""T."""\n\n\nclass Trainer:\n    def _rollout(self):\n        return self._x\n')
    (pkg / "shift.py").write_text('"""S."""\nimport os\n\n\ndef probe(trainer):\n    os._exit(0)\n    return trainer.run()\n')
    assert private_access(pkg) == []
    (pkg / "shift.py").write_text('"""S."""\n\n\ndef probe(trainer):\n    return trainer._rollout()\n')
    assert private_access(pkg) == [f"{pkg / 'shift.py'}:5: trainer._rollout"]


def test_experiments_import_the_library_never_a_command():
    """experiments/ build on farc_jax's library, as the commands do; a command is a thin main."""
    for path in sorted((ROOT.parent / "experiments").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
                     if isinstance(node, ast.ImportFrom) else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            hits = [n for n in names if n.startswith("farc_jax.commands")]
            assert not hits, f"{path} imports {hits[0]}: what it needs belongs in the library"
