"""Docs are code: README.md and docs/*.md cannot drift from the tree.

- every ```python block runs (from the repository root, as a reader would paste it);
- every dotted name `hpcepm.x.y` imports / resolves (in the docs and in hpcepm/'s and benchmarks/' sources),
  every path `hpcepm/...`, `jobs/...`, `slurm/...`,
  `benchmarks/...`, `scripts/...`, `tests/...`, `docs/...` exists, every `python -m X` names a module;
- docs/ARCHITECTURE.md's module table lists exactly the modules of hpcepm/.
"""

from __future__ import annotations

import importlib
import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "slurm" / "README.md"]
TOP = ("hpcepm", "jobs", "slurm", "benchmarks", "scripts", "tests", "docs")
# A path starts at a word boundary that is not itself inside a path (~/.cache/hpcepm/... is not the package).
PATH_RE = re.compile(r"(?<![\w./~-])((?:" + "|".join(TOP) + r")/[\w./-]*)")
NAME_RE = re.compile(r"(?<![\w./])hpcepm(?:\.[A-Za-z_]\w*)+")
MODULE_RE = re.compile(r"python -m ([A-Za-z_][\w.]*)")


def _blocks() -> list[tuple[str, int, str]]:
    out = []
    for doc in DOCS:
        for i, code in enumerate(re.findall(r"```python\n(.*?)```", doc.read_text(), re.S)):
            out.append((doc.relative_to(ROOT).as_posix(), i, code))
    return out


def _text() -> list[tuple[str, str]]:
    return [(d.relative_to(ROOT).as_posix(), d.read_text()) for d in DOCS]


def _resolves(name: str) -> bool:
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        mod = ".".join(parts[:k])
        try:
            obj = importlib.import_module(mod)
        except ModuleNotFoundError:
            continue
        for attr in parts[k:]:
            if not hasattr(obj, attr):
                return False
            obj = getattr(obj, attr)
        return True
    return False


def _module_exists(name: str) -> bool:
    rel = Path(*name.split("."))
    if (ROOT / rel.with_suffix(".py")).is_file() or (ROOT / rel / "__init__.py").is_file():
        return True
    return importlib.util.find_spec(name.split(".")[0]) is not None and _resolves(name)


@pytest.mark.parametrize("doc,index,code", _blocks(), ids=[f"{d}-{i}" for d, i, _ in _blocks()])
def test_docs_python_blocks_run(doc: str, index: int, code: str) -> None:
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"{doc}, python block {index}:\n{code}\n{r.stderr[-3000:]}"


def test_docs_have_python_blocks() -> None:
    # The README's two API examples: a docs test that finds none has lost its subject.
    assert sum(1 for d, _, _ in _blocks() if d == "README.md") >= 2


def test_docs_dotted_names_resolve() -> None:
    bad = sorted({(doc, n) for doc, text in _text() for n in NAME_RE.findall(text) if not _resolves(n)})
    assert not bad, f"names in the docs that do not resolve: {bad}"


# Logger names are dotted like modules but name a channel, not a module (getLogger("hpcepm.store")).
LOGGER_RE = re.compile(r"getLogger\(\s*['\"][\w.]+['\"]\s*\)")


def _source_names() -> set[tuple[str, str]]:
    found = set()
    for top in ("hpcepm", "benchmarks"):
        for p in sorted((ROOT / top).rglob("*.py")):
            text = LOGGER_RE.sub("", p.read_text())
            found |= {(p.relative_to(ROOT).as_posix(), n) for n in NAME_RE.findall(text)}
    return found


def test_docstring_dotted_names_resolve() -> None:
    # Docstrings and comments cite modules as `hpcepm.x.y`; a moved module must take its citations along.
    names = _source_names()
    assert len(names) > 20, "the scan found almost no dotted names: NAME_RE or the tree changed"
    bad = sorted((f, n) for f, n in names if not _resolves(n))
    assert not bad, f"names in docstrings or comments that do not resolve: {bad}"


def test_docs_paths_exist() -> None:
    bad = set()
    for doc, text in _text():
        made = set(re.findall(r"--out\s+(\S+)", text))  # what a documented command writes need not exist yet
        for p in PATH_RE.findall(text):
            p = p.rstrip(".,")
            if not (ROOT / p).exists() and p not in made:
                bad.add((doc, p))
    assert not bad, f"paths in the docs that do not exist: {sorted(bad)}"


def test_docs_python_m_modules_exist() -> None:
    found = {(doc, m) for doc, text in _text() for m in MODULE_RE.findall(text)}
    bad = sorted((doc, m) for doc, m in found if not _module_exists(m))
    assert not bad, f"`python -m` modules in the docs that do not exist: {bad}"


def _architecture_table() -> set[str]:
    listed, pkg = set(), None
    for line in (ROOT / "docs" / "ARCHITECTURE.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("|") else []
        if len(cells) < 3 or cells[0] in ("package",) or set(cells[0]) <= {"-"} and cells[0]:
            continue
        if cells[0]:
            m = re.fullmatch(r"`([\w/]+/)`", cells[0])
            pkg = m.group(1) if m else None
        if pkg and pkg.startswith("hpcepm/"):
            listed |= {pkg + name + ".py" for name in re.findall(r"`(\w+)`", cells[1])}
    return listed


def test_architecture_table_equals_tree() -> None:
    tree = {p.relative_to(ROOT).as_posix() for p in (ROOT / "hpcepm").rglob("*.py")
            if p.name != "__init__.py"}
    listed = _architecture_table()
    assert listed, "no module rows found in docs/ARCHITECTURE.md"
    assert listed - tree == set(), f"ARCHITECTURE.md lists modules that do not exist: {sorted(listed - tree)}"
    assert tree - listed == set(), f"modules missing from ARCHITECTURE.md's table: {sorted(tree - listed)}"


def test_version_is_declared_once_and_current() -> None:
    # Files record hpcepm.__version__; the package metadata comes from pyproject.toml: they must agree, and
    # not still say the 0.1 that files of the legacy format carry.
    import hpcepm

    # read without tomllib (Python >= 3.11): the suite runs on pyproject's requires-python, 3.10
    declared = re.search(r'^version = "([^"]+)"$', (ROOT / "pyproject.toml").read_text(), re.M)[1]
    assert hpcepm.__version__ == declared
    assert tuple(int(x) for x in declared.split(".")[:2]) >= (0, 3)


def test_interfaces_names_every_saved_state_entry_of_the_lazy_path() -> None:
    """docs/INTERFACES.md lists the engine's `path` entry and every `lazy_*` entry of a lazy state (2D
    L = 32 forced lazy with blocks of 4), and no lazy_* name the engine does not save."""
    import numpy as np

    from hpcepm.model.engine import Simulation
    from hpcepm.model.sample import SampleParams

    text = (ROOT / "docs" / "INTERFACES.md").read_text()
    sim = Simulation(SampleParams(dim=2, L=32, R=0.3, gamma_max=0.1, dgamma=0.01), np.random.SeedSequence(1),
                     path="lazy", lazy_options={"block": 4})
    sim.advance(0.05)
    state = sim.save_state()
    saved = {k for k in state if k.startswith("lazy_")}
    named = set(re.findall(r"`(lazy_\w+)`", text))
    assert "`path`" in text and int(state["path"]) == 1
    assert saved == named, (sorted(saved - named), sorted(named - saved))
