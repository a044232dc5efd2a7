"""What a job's result is made of besides its config and seeds: the code that runs.

The job caches (``ceda reproduce``, ``ceda evaluate --suite``,
``benchmarks/set_policy_eval.py``) key a result on its spec, and the spec holds
:func:`code_identity`: the ``ceda`` version, the Python version, the versions of the
numerical libraries the code imports, and a digest of every source module it runs. A
changed policy, planner, environment rule or evaluation loop changes the key, so its old
results are recomputed instead of silently reused (no ``--fresh`` to remember).

"The modules a policy runs" is the closure, over the import statements of the sources
(read with :mod:`ast`, including the imports inside functions, leaving out ``if
TYPE_CHECKING:`` blocks), of these roots:

- the policy: the module of a registered policy's class (``smart_edf`` ->
  ``ceda.policies.schedulers``); for a checkpoint, ``ceda.policies.resolve``, which builds
  either network class (so the network, the features and the action executor count);
- the world's rules, whatever the policy imports: every module of ``ceda.env`` and
  ``ceda.planning``, and ``ceda.config``;
- what makes the record: ``ceda.experiments.evaluate`` (episodes) or
  ``ceda.replay.trace`` (a recorded episode), and the job functions
  (``ceda.experiments.jobs``, hashed but not followed: its other job kinds import
  training code that an evaluation never runs).

A module counts where it is named: ``from ceda.policies import heuristics`` brings in
``ceda/policies/heuristics.py``, not the package's ``__init__`` (which only registers
names), so changing one planner does not recompute the others. Each file counts by its
bytes under its path relative to the package (``ceda/env/core.py``): the identity is the
same for an editable checkout and an installed copy, and across processes.

Third-party code enters as versions, for the libraries among :data:`RESULT_LIBRARIES`
that the closure imports (numpy and scipy everywhere, ortools and pyvrp through
``ceda.planning``, torch for networks, numba for the compiled kernels; ``None`` when not
installed: a fallback path runs instead). Other libraries (plotting, gymnasium's spaces)
do not change the numbers and are left out.

Everything is computed once per process per policy; a checkpoint's own sha256 is hashed
where its :class:`~ceda.experiments.definitions.PolicyRef` is made.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.metadata
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import ceda

# where the sources are read (a test points it at a modified copy)
PACKAGE = Path(ceda.__file__).parent
# third-party distributions whose version can change a result (import name = dist name)
RESULT_LIBRARIES = ("numpy", "scipy", "numba", "torch", "ortools", "pyvrp")
WORLD_PACKAGES = ("ceda.env", "ceda.planning")
WORLD_MODULES = ("ceda.config",)
RECORDERS = {"episodes": "ceda.experiments.evaluate", "trace": "ceda.replay.trace"}
# hashed, imports not followed (see the module docstring)
LEAVES = ("ceda.experiments.jobs",)
CHECKPOINT_ROOT = "ceda.policies.resolve"
FILE_DIGEST = 12  # hex digits per module: enough to tell two versions of one file apart


def module_file(name: str, package: Path) -> Path | None:
    """The source file of ``ceda`` module ``name`` under ``package``, if it is one."""
    parts = name.split(".")
    if parts[0] != "ceda":
        return None
    base = package.joinpath(*parts[1:])
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _nodes(node: ast.AST) -> Iterator[ast.AST]:
    """Every node below ``node``, skipping what only a type checker imports."""
    for child in ast.iter_child_nodes(node):
        if isinstance(child, ast.If) and _is_type_checking(child.test):
            for other in child.orelse:
                yield other
                yield from _nodes(other)
            continue
        yield child
        yield from _nodes(child)


def imported(name: str, path: Path, package: Path) -> Iterator[str]:
    """The modules the source of module ``name`` imports (ceda modules resolved to the
    submodule where a name is one, others by their top-level name)."""
    tree = ast.parse(path.read_bytes(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    for node in _nodes(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from this module's package upwards
                anchor = name.split(".")
                anchor = anchor[: len(anchor) - node.level + int(is_pkg)]
                base = ".".join([*anchor, *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                yield sub if module_file(sub, package) is not None else base


@functools.cache
def module_info(name: str, package: Path) -> tuple[str, str, tuple[str, ...]] | None:
    """``(path relative to the package's parent, sha256 prefix, imported modules)`` of
    ceda module ``name``; ``None`` for a module outside ``package``."""
    path = module_file(name, package)
    if path is None:
        return None
    rel = path.relative_to(package.parent).as_posix()
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:FILE_DIGEST]
    return rel, digest, tuple(imported(name, path, package))


@functools.cache
def closure(roots: tuple[str, ...], package: Path) -> tuple[dict[str, str], frozenset[str]]:
    """``(relative path -> sha256 prefix, imported top-level third-party names)`` of the
    ceda modules reachable from ``roots`` (and the :data:`LEAVES`)."""
    files: dict[str, str] = {}
    libraries: set[str] = set()
    seen: set[str] = set()
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        info = module_info(name, package)
        if info is None:
            if name.split(".")[0] != "ceda":
                libraries.add(name.split(".")[0])
            continue
        rel, digest, imports = info
        files[rel] = digest
        todo.extend(imports)
    for leaf in LEAVES:
        info = module_info(leaf, package)
        if info is not None:
            files[info[0]] = info[1]
    return dict(sorted(files.items())), frozenset(libraries)


@functools.cache
def world_roots(package: Path) -> tuple[str, ...]:
    """Every module of :data:`WORLD_PACKAGES`, and :data:`WORLD_MODULES`."""
    out = list(WORLD_MODULES)
    for pkg in WORLD_PACKAGES:
        folder = package.joinpath(*pkg.split(".")[1:])
        out += [pkg, *(f"{pkg}.{p.stem}" for p in sorted(folder.glob("[!_]*.py")))]
    return tuple(out)


@functools.cache
def policy_module(policy: str) -> str:
    """The root module of ``policy``: a checkpoint runs through :data:`CHECKPOINT_ROOT`,
    a registered name through its class's module."""
    from ceda.policies.base import make_policy
    from ceda.policies.resolve import is_checkpoint

    if is_checkpoint(policy):
        return CHECKPOINT_ROOT
    return type(make_policy(policy)).__module__


@functools.cache
def library_version(dist: str) -> str | None:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return None


def code_identity(policy: str, kind: str = "episodes") -> dict[str, Any]:
    """What code makes a ``kind`` job of ``policy`` (a registered name or a checkpoint):
    part of the job's spec, so of its cache key (see the module docstring)."""
    if kind not in RECORDERS:
        raise ValueError(f"job kind {kind!r} has no code identity: one of {', '.join(RECORDERS)}")
    roots = (policy_module(policy), RECORDERS[kind], *world_roots(PACKAGE))
    files, libraries = closure(tuple(sorted(set(roots))), PACKAGE)
    return {
        "ceda": ceda.__version__,
        "python": f"{sys.version_info.major}.{sys.version_info.minor}",
        "libraries": {lib: library_version(lib) for lib in RESULT_LIBRARIES if lib in libraries},
        "modules": dict(files),  # a copy: specs must not share a mutable cached dict
    }


def why_stale(old: dict[str, Any], new: dict[str, Any]) -> str:
    """Why a cached job made from spec ``old`` does not answer for spec ``new``: the
    config fields, checkpoint, code (files, library versions) or other keys that differ."""
    reasons: list[str] = []
    old_env, new_env = old.get("env") or {}, new.get("env") or {}
    if old_env != new_env:
        changed = sorted(k for k in {*old_env, *new_env} if old_env.get(k) != new_env.get(k))
        reasons.append("config changed: " + _some(changed))
    if old.get("policy_digest") != new.get("policy_digest"):
        reasons.append("checkpoint changed")
    old_code, new_code = old.get("code"), new.get("code") or {}
    if old_code is None and new_code:
        reasons.append("made before the policy code was part of the key")
    elif old_code != new_code:
        old_mods, new_mods = old_code.get("modules", {}), new_code.get("modules", {})
        mods = sorted(m for m in {*old_mods, *new_mods} if old_mods.get(m) != new_mods.get(m))
        if mods:
            reasons.append("policy code changed: " + _some(mods))
        old_libs, new_libs = old_code.get("libraries", {}), new_code.get("libraries", {})
        libs = [
            f"{lib} {old_libs.get(lib)} -> {new_libs.get(lib)}"
            for lib in sorted({*old_libs, *new_libs})
            if old_libs.get(lib) != new_libs.get(lib)
        ]
        if libs:
            reasons.append("library changed: " + _some(libs))
        for what in ("ceda", "python"):
            if old_code.get(what) != new_code.get(what):
                reasons.append(f"{what} {old_code.get(what)} -> {new_code.get(what)}")
    skip = {"env", "policy", "policy_digest", "code"}
    other = sorted(k for k in {*old, *new} - skip if old.get(k) != new.get(k))
    if other:
        reasons.append("changed: " + _some(other))
    return "; ".join(reasons) or "spec changed"


def _some(names: list[str], limit: int = 3) -> str:
    more = f" (+{len(names) - limit} more)" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more
