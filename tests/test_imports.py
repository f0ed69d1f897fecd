"""No module of hpcepm uses another package's private names (the house rule; issue 18).

Convention (test_no_module_uses_another_packages_private_names): a dotted name is private to the package
that holds its first `_name` component (dunders such as `__version__` are public):

    hpcepm.model.engine._sparse_steps   private to hpcepm.model: only modules of hpcepm/model/ may use it
    hpcepm.plan._x.y                     private to hpcepm.plan
    hpcepm._numba                        private to hpcepm itself: every module of hpcepm may use it (every
                                         sub-package is part of hpcepm; users outside it may not)

"Use" is `from X import _name`, `import X._y`, and `N._name` where N is bound by an import to a module or
object of hpcepm (the attribute chain `a.b._c` of an imported `a` too), or `getattr(N, "_name")`.
Attributes of other objects (instances) cannot be resolved by reading the source and are not checked.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "hpcepm"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_private(part: str) -> bool:
    return part.startswith("_") and not (part.startswith("__") and part.endswith("__"))


def owner_of(dotted: str) -> str | None:
    """The package a dotted hpcepm name is private to (module docstring), or None if it is public."""
    parts = dotted.split(".")
    if parts[0] != "hpcepm":
        return None
    for i, p in enumerate(parts[1:], start=1):
        if _is_private(p):
            return ".".join(parts[: min(i, 2)])
    return None


def allowed(importer: str, owner: str) -> bool:
    """Whether module `importer` may use a name private to package `owner`: it is inside it."""
    return importer == owner or importer.startswith(owner + ".")


def _resolve(importer: str, is_pkg: bool, module: str | None, level: int) -> str:
    if level == 0:
        return module or ""
    base = importer.split(".")
    if not is_pkg:
        base = base[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def _dotted(node: ast.AST) -> str | None:
    chain = []
    while isinstance(node, ast.Attribute):
        chain.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    return ".".join([node.id, *reversed(chain)])


def violations_of(source: str, importer: str, is_pkg: bool = False) -> list[str]:
    """Every use of another package's private name in one module's source (module docstring)."""
    tree = ast.parse(source)
    bound: dict[str, str] = {}  # local name -> the hpcepm dotted name it stands for
    found: list[str] = []

    def check(dotted: str, line: int) -> None:
        owner = owner_of(dotted)
        if owner is not None and not allowed(importer, owner):
            found.append(f"{importer}:{line}: {dotted} (private to {owner})")

    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            mod = _resolve(importer, is_pkg, node.module, node.level)
            for a in node.names:
                full = f"{mod}.{a.name}"
                check(full, node.lineno)
                if mod.split(".")[0] == "hpcepm":
                    bound[a.asname or a.name] = full
        elif isinstance(node, ast.Import):
            for a in node.names:
                check(a.name, node.lineno)
                if a.name.split(".")[0] == "hpcepm":
                    if a.asname:
                        bound[a.asname] = a.name
                    else:
                        bound["hpcepm"] = "hpcepm"
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _is_private(node.attr):
            d = _dotted(node)
            if d is not None and d.split(".")[0] in bound:
                head, _, rest = d.partition(".")
                check(f"{bound[head]}.{rest}", node.lineno)
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "getattr"
              and len(node.args) >= 2 and isinstance(node.args[1], ast.Constant)
              and isinstance(node.args[1].value, str) and _is_private(node.args[1].value)):
            d = _dotted(node.args[0])
            if d is not None and d.split(".")[0] in bound:
                head, _, rest = d.partition(".")
                check(".".join(filter(None, (bound[head], rest, node.args[1].value))), node.lineno)
    return sorted(set(found))


def all_violations() -> list[str]:
    out = []
    for path in sorted(PKG.rglob("*.py")):
        out += violations_of(path.read_text(), _module_name(path), path.name == "__init__.py")
    return out


def test_no_module_uses_another_packages_private_names():
    assert all_violations() == []


def test_the_rule_sees_each_kind_of_use():
    """The checker itself: each form of use is caught, the allowed ones pass."""
    cases = {
        "from ..model.engine import _sparse_steps": 1,
        "from hpcepm.model.engine import _sparse_steps": 1,
        "from ..model import engine\nengine._sparse_steps(1)": 1,
        "import hpcepm.model.engine as e\ne._sparse_steps": 1,
        "import hpcepm.model.engine\nhpcepm.model.engine._sparse_steps": 1,
        "from ..model import engine\ngetattr(engine, '_sparse_steps')": 1,
        "from ..model._private import thing": 1,
        "from .windows import _measured": 0,  # same package
        "from .. import _numba": 0,  # private to hpcepm: every sub-package is inside it
        "from ..model import engine\nengine.__name__": 0,  # dunders are public
        "x = object()\nx._y": 0,  # not an import: not resolvable
    }
    for src, n in cases.items():
        assert len(violations_of(src, "hpcepm.plan.calibrate")) == n, src
    assert violations_of("from ..model.engine import _sparse_steps", "hpcepm.model.sparse") == []
