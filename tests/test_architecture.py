"""The house: the package tree agrees with docs/ARCHITECTURE.md, layers never import upward, there is
no import cycle, no function is a pipeline in disguise, every public name resolves, and the tracked
tree fits beside the carried wheels on a device machine."""

from __future__ import annotations

import ast
import pathlib
import re
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PKG = ROOT / "gadget_jax"
# lower never imports higher; planning, baselines and sim stand beside each other and import none of the others
LAYERS = {"errors": 0, "robot": 1, "scene": 2, "perception": 3, "check": 4, "model": 5, "sampling": 6,
          "planning": 7, "baselines": 7, "sim": 7}
MAX_FUNCTION_LINES = 80
MAX_TREE_MIB = 40.0


def modules() -> dict[str, pathlib.Path]:
    """Dotted name -> file of every module in the package (subpackage `__init__`s included)."""
    out = {}
    for path in sorted(PKG.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def imports(path: pathlib.Path, module_level_only: bool) -> set[str]:
    """The gadget_jax modules a file imports (`from gadget_jax.a.b import c` -> `gadget_jax.a.b`, or
    `gadget_jax.a.b.c` when that is a module); function-level imports too unless `module_level_only`."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if module_level_only else list(ast.walk(tree))
    if module_level_only:  # `if TYPE_CHECKING:` / `with ...:` blocks at module level import at module level too
        nodes = [n for top in tree.body for n in ([top] + [c for c in ast.walk(top)] if not isinstance(
            top, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) else [])]
    known = modules()
    out = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module and node.module.startswith("gadget_jax"):
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                out.add(sub if sub in known else node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("gadget_jax"))
    return out


def layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_every_subpackage_has_a_layer():
    subpackages = {layer(m) for m in modules() if layer(m)}
    assert subpackages == set(LAYERS), f"subpackages {sorted(subpackages)} vs layers {sorted(LAYERS)}"


def test_no_module_imports_a_higher_layer():
    bad = []
    for name, path in modules().items():
        if name == "gadget_jax":  # the lazy re-exports of the public API
            continue
        here = layer(name)
        for dep in imports(path, module_level_only=False):
            there = layer(dep)
            if there is None:
                bad.append(f"{name} imports the package root")
            elif there != here and LAYERS[there] >= LAYERS[here]:
                bad.append(f"{name} ({here}, layer {LAYERS[here]}) imports {dep} ({there}, layer {LAYERS[there]})")
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    graph = {name: {d for d in imports(path, module_level_only=True) if d != name} for name, path in modules().items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for d in sorted(graph.get(n, ())):
            if state.get(d) == 1:
                return stack[stack.index(d):] + [d]
            if d not in state and (cycle := visit(d)):
                return cycle
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(graph):
        if n not in state:
            cycle = visit(n)
            assert cycle is None, " -> ".join(cycle)


def test_architecture_doc_lists_every_module_and_no_other():
    doc = (ROOT / "docs" / "ARCHITECTURE.md").read_text()
    listed = set(re.findall(r"`((?:[a-z_]+/)?[a-z_0-9]+\.py)`", doc))
    present = {str(p.relative_to(PKG)) for p in PKG.rglob("*.py") if p.name != "__init__.py"}
    assert not present - listed, f"modules missing from docs/ARCHITECTURE.md: {sorted(present - listed)}"
    # names that look like package modules (a subpackage path) must exist
    stale = {m for m in listed if "/" in m and m.split("/")[0] in LAYERS} - present
    assert not stale, f"docs/ARCHITECTURE.md lists modules that do not exist: {sorted(stale)}"


def test_no_function_is_longer_than_the_limit():
    long = []
    for path in PKG.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, "\n".join(long)


def test_every_public_name_resolves():
    import gadget_jax as gj

    missing = [n for n in gj.__all__ if not hasattr(gj, n)]
    assert not missing, missing
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        gj.not_a_name  # noqa: B018


def test_the_tracked_tree_fits_a_device_call():
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    files = [ROOT / f for f in out.decode().split("\0") if f]
    mib = sum(f.stat().st_size for f in files if f.is_file()) / 2**20
    assert mib < MAX_TREE_MIB, f"the tracked tree is {mib:.1f} MiB, over {MAX_TREE_MIB} MiB"


def test_the_readme_is_a_short_manual():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines; the provenance belongs in docs/results.md"
