"""Every exported function and class documents each of its arguments (numpydoc
``Parameters``), and documents none it does not take."""

from __future__ import annotations

import enum
import inspect

import pytest

import nmp_jax as nj

#: the exported functions, and the exported classes (whose constructors' arguments are
#: their fields, for the modules and result types); enums list their members instead
FUNCTIONS = [
    (name, obj)
    for name, obj in sorted(vars(nj).items())
    if not name.startswith("_")
    and (
        inspect.isfunction(inspect.unwrap(obj))
        or (inspect.isclass(obj) and not issubclass(obj, enum.Enum))
    )
]


def _documented(doc: str) -> set[str]:
    """The names the ``Parameters`` section lists (``a, b`` lists two): its unindented
    lines, up to the next section (a title over a ``---`` rule)."""
    lines = inspect.cleandoc(doc).splitlines() + [""]
    i = lines.index("Parameters") + 2  # past the rule
    names: set[str] = set()
    while i < len(lines) - 1 and not set(lines[i + 1]) == {"-"}:
        if lines[i] and not lines[i].startswith(" "):
            names.update(n.strip() for n in lines[i].split(":")[0].split(","))
        i += 1
    return names


@pytest.mark.parametrize("name,fn", FUNCTIONS, ids=[name for name, _ in FUNCTIONS])
def test_every_argument_is_documented(name, fn):
    params = {
        p.name
        for p in inspect.signature(fn).parameters.values()
        if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    }
    doc = inspect.getdoc(fn) or ""
    assert "Parameters\n----------" in doc, f"nj.{name} has no Parameters section"
    assert _documented(doc) == params, f"nj.{name}: documented vs signature"
