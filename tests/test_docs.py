"""Documentation that runs: every ```python runnable block in docs/ and README.md is executed.

Blocks of one file share a namespace and run in order, like a notebook, in a temporary working
directory. Relative links inside docs/ must point at files that exist.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
BLOCK = re.compile(r"^```python runnable[^\n]*\n(.*?)^```", re.S | re.M)
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def runnable_blocks(path: Path) -> list[str]:
    return BLOCK.findall(path.read_text())


@pytest.mark.parametrize("path", [p for p in DOCS if runnable_blocks(p)], ids=lambda p: p.name)
def test_runnable_blocks_execute(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": f"docs_{path.stem}"}
    for i, code in enumerate(runnable_blocks(path)):
        try:
            exec(compile(code, f"{path.name}[block {i}]", "exec"), namespace)
        except Exception as err:  # say which block failed
            raise AssertionError(f"{path.name}, runnable block {i} failed: {err!r}") from err


@pytest.mark.parametrize("path", DOCS, ids=lambda p: p.name)
def test_relative_links_resolve(path):
    broken = []
    for target in LINK.findall(path.read_text()):
        if re.match(r"^[a-z]+://|^mailto:|^#", target):
            continue
        file_part = target.split("#", 1)[0]
        if file_part and not (path.parent / file_part).exists():
            broken.append(target)
    assert not broken, f"{path.name}: broken relative links {broken}"


def test_docs_exist_and_have_runnable_examples():
    names = {p.name for p in DOCS}
    assert "README.md" in names
    assert sum(len(runnable_blocks(p)) for p in DOCS) >= 1
    assert os.path.isdir(ROOT / "docs")


def test_api_reference_is_current_and_every_public_name_has_an_example():
    import importlib
    import sys

    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import gen_api
    finally:
        sys.path.pop(0)
    assert (ROOT / "docs" / "api.md").read_text() == gen_api.render(), (
        "docs/api.md is stale: run python docs/gen_api.py"
    )
    missing = [
        f"{module}.{name}"
        for module, names in gen_api.SECTIONS.items()
        for name in names
        if ">>>" not in (getattr(importlib.import_module(module), name).__doc__ or "")
    ]
    assert not missing, f"public names without a docstring example: {missing}"


# ---- docstring examples that run --------------------------------------------------------------
SOURCES = ("policyprune", "adapters", "benchmarks")
# A `>>>` prompt holding only a comment: doctest drops it silently, so it reads as an example but
# never runs (and a docstring made of such lines passes the "has an example" check vacuously).
COMMENT_PROMPT = re.compile(r"^\s*>>>\s*#")


def comment_only_examples(source: str, filename: str = "<string>") -> list[str]:
    """``"name:line"`` of every docstring line in ``source`` that is a comment-only ``>>>``."""
    import ast

    found = []
    tree = ast.parse(source, filename)
    nodes = [tree, *ast.walk(tree)]
    for node in nodes:
        if not isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            continue
        doc = ast.get_docstring(node, clean=False)
        if not doc:
            continue
        name = getattr(node, "name", "<module>")
        first = node.body[0].lineno  # where the docstring starts
        found += [
            f"{name}:{first + i}"
            for i, line in enumerate(doc.splitlines())
            if COMMENT_PROMPT.match(line)
        ]
    return sorted(set(found), key=lambda s: (s.split(":")[0], int(s.split(":")[1])))


def test_comment_only_examples_are_detected():
    good = 'def f():\n    """Sum.\n\n    >>> 1 + 1  # a comment after code is fine\n    2\n    """\n'
    bad = 'def g():\n    """Sum.\n\n    >>> # g(1) == 2\n    """\n'
    mixed = 'class C:\n    """C.\n\n    >>> x = 1\n    >>> # x + 1 == 2\n    """\n'
    assert comment_only_examples(good) == []
    assert comment_only_examples(bad) == ["g:4"]
    assert comment_only_examples(mixed) == ["C:5"]


def test_docstring_examples_are_not_comment_only():
    offenders = [
        f"{path.relative_to(ROOT)}::{where}"
        for package in SOURCES
        for path in sorted((ROOT / package).rglob("*.py"))
        for where in comment_only_examples(path.read_text(), str(path))
    ]
    assert not offenders, (
        "docstring lines `>>> # ...` never run (doctest skips comment-only examples): make them "
        f"real examples or prose: {offenders}"
    )
