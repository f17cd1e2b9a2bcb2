"""Every project module a stage can import is one of the stage's DVC deps in dvc.yaml.

Stages are read from dvc.yaml, not dvc.lock: dvc.yaml is the contract, and dvc.lock lags behind
it until the stage is recorded again. ``${...}`` is resolved from params.yaml and each
foreach/matrix item. Entry points: the ``.py`` files and ``-m`` modules of a ``cmd``, or its
[project.scripts] command (``lapla``).

The walk (static, ``ast``) is by name, so that a module's lazy imports count only where they run:
an entry point, ``import x`` or ``from pkg import module`` needs all of a module; ``from x import
f`` needs x's import-time code (its module-level imports) and f, where a function or class needs
every import inside it (function-level, relative) and the functions of its module it names.
Importing a.b.c runs a/__init__.py and a/b/__init__.py. lapla.config imports a section's module
by name: a string x in a statement that calls a loader counts as ``import lapla.config.x``. Only
src/lapla and pipeline/ are walked; other computed imports and child processes are not seen.

Packages: an ``__init__.py`` of only a docstring and constants (``__version__``) is not required.
A dep on a package's ``__init__.py`` covers that file only; a dep on a directory all under it.
"""

from __future__ import annotations

import ast
import functools
import itertools
import re
import tomllib
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
SEARCH = (ROOT / "src", ROOT / "pipeline")  # a stage's sys.path: the install and the script's folder
PROJECT = (ROOT / "src" / "lapla", ROOT / "pipeline")
DEFS = (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)
CONFIG_LOADERS = {"load_section", "validate_section", "sections_or_exit"}  # lapla.config.<name>


def module_file(name: str, search=SEARCH) -> Path | None:
    for base in search:
        path = base.joinpath(*name.split("."))
        for candidate in (path.with_suffix(".py"), path / "__init__.py"):
            if candidate.is_file():
                return candidate
    return None


@functools.cache
def parse(path: Path) -> tuple[list[ast.stmt], dict[str, ast.stmt]]:
    """A module's import-time statements (no ``__main__`` block) and its top-level defs by name."""
    body = ast.parse(path.read_text(), str(path)).body
    main = [n for n in body if isinstance(n, ast.If) and ast.unparse(n.test) == "__name__ == '__main__'"]
    return [n for n in body if not isinstance(n, DEFS) and n not in main], {
        n.name: n for n in body if isinstance(n, DEFS)
    }


def units(module: str, name: str | None, search, project) -> set[tuple[Path, str | None]]:
    """(file, name) for ``name`` of ``module`` and (file, None) for each package it runs first."""
    parts, out = module.split("."), set()
    for i in range(1, len(parts) + 1):
        found = module_file(".".join(parts[:i]), search)
        if found and any(p in found.parents for p in project):
            out |= {(found, None), (found, name)} if i == len(parts) else {(found, None)}
    return out


def needs(path: Path, name: str | None, search, project) -> set[tuple[Path, str | None]]:
    """What running ``name`` of ``path`` needs (None: its import-time code; "*": all of it)."""
    top, defs = parse(path)
    if name is None or name == "*":
        nodes = top + list(defs.values()) if name else top
    else:
        nodes = [defs[name]] if name in defs else []  # not a def: a name its import-time code binds
    package = next(path.relative_to(b).parts[:-1] for b in search if b in path.parents)
    out = set()
    for node in (n for stmt in nodes for n in ast.walk(stmt)):
        if isinstance(node, ast.Name) and node.id in defs:
            out.add((path, node.id))
        elif isinstance(node, ast.Import):
            out |= {u for a in node.names for u in units(a.name, "*", search, project)}
        elif isinstance(node, ast.ImportFrom):
            head = package[: len(package) + 1 - node.level] if node.level else ()  # from . / from .. / absolute
            module = ".".join([*head, *filter(None, [node.module])])
            for a in node.names:
                sub = a.name != "*" and module_file(f"{module}.{a.name}", search)
                out |= units(
                    f"{module}.{a.name}" if sub else module, "*" if sub or a.name == "*" else a.name, search, project
                )
        if isinstance(node, ast.stmt) and any(
            getattr(e, "id", getattr(e, "attr", "")) in CONFIG_LOADERS for e in own(node)
        ):  # config sections named in a loader's statement
            out |= {
                u
                for e in own(node)
                if isinstance(e, ast.Constant) and str(e.value).isidentifier()
                for u in units(f"lapla.config.{e.value}", "*", search, project)
            }
    return out


def own(stmt: ast.stmt) -> list[ast.AST]:
    """The expression nodes of one statement, not of the statements nested in it."""
    todo, out = [c for c in ast.iter_child_nodes(stmt) if not isinstance(c, ast.stmt)], []
    while todo:
        out.append(node := todo.pop())
        todo.extend(ast.iter_child_nodes(node))
    return out


def reached(entries: list[Path], search=SEARCH, project=PROJECT) -> set[Path]:
    """The project files that running ``entries`` can import, the entries included."""
    seen, todo = set(), [(path, "*") for path in entries]
    while todo:
        unit = todo.pop()
        if unit not in seen:
            seen.add(unit)
            todo.extend(needs(*unit, search, project))
    return {path for path, _ in seen}


def has_code(path: Path) -> bool:
    return path.name != "__init__.py" or any(
        not (isinstance(n, ast.Expr | ast.Assign) and isinstance(n.value, ast.Constant))
        for n in ast.parse(path.read_text()).body
    )


def stages() -> dict[str, tuple[str, list[str]]]:
    """name -> (cmd, deps) of every stage, foreach/matrix expanded, ``${...}`` resolved."""
    params = yaml.safe_load((ROOT / "params.yaml").read_text())

    def resolve(text: str, context: dict) -> str:
        return re.sub(
            r"\$\{\s*([\w.-]+)\s*\}",
            lambda m: str(functools.reduce(lambda value, key: value[key], m.group(1).split("."), context)),
            text,
        )

    out = {}
    for name, stage in yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"].items():
        if "matrix" in stage:
            combos = itertools.product(*stage["matrix"].values())
            contexts = {"-".join(map(str, c)): {"item": dict(zip(stage["matrix"], c))} for c in combos}
        elif "foreach" in stage:
            each = stage["foreach"] if isinstance(stage["foreach"], dict) else dict(enumerate(stage["foreach"]))
            contexts, stage = {k: {"key": k, "item": v} for k, v in each.items()}, stage["do"]
        else:
            contexts = {None: {}}
        for key, context in contexts.items():
            context = {**params, **context}
            cmds = stage["cmd"] if isinstance(stage["cmd"], list) else [stage["cmd"]]
            deps = [resolve(next(iter(d)) if isinstance(d, dict) else d, context) for d in stage.get("deps", [])]
            out[name if key is None else f"{name}@{key}"] = ([resolve(c, context) for c in cmds], deps)
    return out


def entry_points(cmds: list[str]) -> list[Path]:
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"].get("scripts", {})
    files = []
    for words in (c.split() for c in cmds):
        files += [ROOT / w for w in words if w.endswith(".py")]
        files += [module_file(m) for flag, m in zip(words, words[1:]) if flag == "-m" and module_file(m)]
        files += [module_file(scripts[words[0]].split(":")[0])] if words and words[0] in scripts else []
    return files


def test_every_reached_module_is_a_dep():
    missing = {}
    for name, (cmds, deps) in stages().items():
        entries = entry_points(cmds)
        assert entries, f"{name}: no Python entry point found in {cmds!r}"
        dep_paths = [ROOT / d for d in deps]
        uncovered = {
            str(p.relative_to(ROOT))
            for p in reached(entries)
            if has_code(p) and not any(p == d or d in p.parents for d in dep_paths)
        }
        if uncovered:  # the items of a foreach/matrix stage share one line
            missing.setdefault(name.split("@")[0], set()).update(uncovered)
    assert not missing, "project files a stage imports but does not list as a dep:\n" + "\n".join(
        f"  {stage}: {', '.join(sorted(files))}" for stage, files in missing.items()
    )


def test_walker_follows_lazy_imports_of_what_is_used(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text('"""docstring only."""\n')
    (pkg / "entry.py").write_text("import os\nfrom pkg.tools import used\n\ndef main():\n    used()\n")
    (pkg / "tools.py").write_text(
        "def used():\n    helper()\n\ndef helper():\n    from pkg.sub import lazy\n\n"
        "def unused():\n    from pkg import never\n"
    )
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "lazy.py").write_text("from . import relative\n")
    for name in ("sub/relative.py", "never.py"):
        (pkg / name).write_text("")
    found = {p.relative_to(pkg).as_posix() for p in reached([pkg / "entry.py"], (tmp_path,), (pkg,))}
    assert found == {"__init__.py", "entry.py", "tools.py", "sub/__init__.py", "sub/lazy.py", "sub/relative.py"}


# Paths dvc.yaml may spell out although params.yaml also holds them: params that may be null (DVC
# cannot interpolate null), so the default stays a literal with a comment.
NULLABLE_PATHS = {"models/planner": "eval_open.planner", "models/baselines": "eval_open.baselines_output"}


def test_paths_the_params_hold_are_templated_in_dvc_yaml():
    """A dep or out that a stage reads from its params is ``${section.key}`` in dvc.yaml, so a
    changed path in params.yaml moves the stage's contract with it (one home per path)."""
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    values: dict[str, list[str]] = {}

    def walk(node, prefix=""):
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}.{k}" if prefix else k)
        elif isinstance(node, str) and "/" in node:
            values.setdefault(node, []).append(prefix)

    walk(params)
    literal = []
    for name, stage in yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"].items():
        stage = stage.get("do", stage)
        for kind in ("deps", "outs", "metrics", "plots"):
            for entry in stage.get(kind) or []:
                path = entry if isinstance(entry, str) else next(iter(entry))
                if path in values and path not in NULLABLE_PATHS:
                    literal.append(f"{name} {kind}: {path} (params: {', '.join(values[path])})")
    assert not literal, "dvc.yaml spells out paths that params.yaml holds; use ${...}:\n" + "\n".join(literal)
