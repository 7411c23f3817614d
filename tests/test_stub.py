"""``_core.pyi`` describes the compiled module exactly, in both directions, with signatures.

Every public name of ``formation_gym._core`` (classes, functions, exceptions, and the methods,
static methods and properties of each class) is in the stub, and every name of the stub is in
the module. For each callable whose compiled object exposes a signature (PyO3 writes
``__text_signature__``), the parameter names, kinds and defaults are the stub's. The stub read
is the one that sits next to the compiled module, i.e. the pair that is installed together.
"""

from __future__ import annotations

import ast
import inspect
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

import formation_gym._core as core

STUB = Path(core.__file__).with_name("_core.pyi")
with open(STUB, encoding="utf-8") as _f:
    TREE = ast.parse(_f.read(), filename=str(STUB))

# Module-level names the stub declares and the module has, though they start with "_".
DUNDER_NAMES = {"__version__", "__build__"}


def public(name: str) -> bool:
    return not name.startswith("_") or name in DUNDER_NAMES


# ---------------------------------------------------------------------------------------------
# What the stub says


@dataclass
class Param:
    name: str
    kind: str  # one of inspect.Parameter's kind names
    default: Any  # inspect.Parameter.empty: none; Ellipsis: a default the stub leaves unspelled


def stub_params(fn: ast.FunctionDef, drop_first: bool) -> list[Param]:
    a = fn.args
    positional = [(x, "POSITIONAL_ONLY") for x in a.posonlyargs] + [(x, "POSITIONAL_OR_KEYWORD") for x in a.args]
    defaults: list[ast.expr | None] = [None] * (len(positional) - len(a.defaults)) + list(a.defaults)
    out = [Param(x.arg, kind, stub_default(d)) for (x, kind), d in zip(positional, defaults)]
    if a.vararg:
        out.append(Param(a.vararg.arg, "VAR_POSITIONAL", inspect.Parameter.empty))
    out += [Param(x.arg, "KEYWORD_ONLY", stub_default(d)) for x, d in zip(a.kwonlyargs, a.kw_defaults)]
    if a.kwarg:
        out.append(Param(a.kwarg.arg, "VAR_KEYWORD", inspect.Parameter.empty))
    return out[1:] if drop_first and out else out


def stub_default(node: ast.expr | None) -> Any:
    if node is None:
        return inspect.Parameter.empty
    try:
        return ast.literal_eval(node)
    except ValueError:
        return Ellipsis


def decorators(fn: ast.FunctionDef) -> set[str]:
    return {ast.unparse(d) for d in fn.decorator_list}


def stub_kind(fn: ast.FunctionDef) -> str:
    d = decorators(fn)
    if "property" in d:
        return "property"
    if "staticmethod" in d:
        return "staticmethod"
    if "classmethod" in d:
        return "classmethod"
    return "method"


def stub_top_level() -> dict[str, ast.AST]:
    names: dict[str, ast.AST] = {}
    for node in TREE.body:
        if isinstance(node, (ast.ClassDef, ast.FunctionDef)):
            names[node.name] = node
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names[node.target.id] = node
        elif isinstance(node, ast.Assign):
            names.update({t.id: node for t in node.targets if isinstance(t, ast.Name)})
    return {k: v for k, v in names.items() if public(k)}


def stub_members(cls: ast.ClassDef) -> dict[str, ast.FunctionDef]:
    """Public methods and properties of a stub class; a property's setter is the same member."""
    out: dict[str, ast.FunctionDef] = {}
    for node in cls.body:
        if isinstance(node, ast.FunctionDef) and public(node.name) and node.name not in out:
            out[node.name] = node
    return out


def stub_constructor(cls: ast.ClassDef) -> ast.FunctionDef | None:
    for node in cls.body:
        if isinstance(node, ast.FunctionDef) and node.name in ("__init__", "__new__"):
            return node
    return None


STUB_NAMES = stub_top_level()
STUB_CLASSES = {k: v for k, v in STUB_NAMES.items() if isinstance(v, ast.ClassDef)}
STUB_FUNCTIONS = {k: v for k, v in STUB_NAMES.items() if isinstance(v, ast.FunctionDef)}

# ---------------------------------------------------------------------------------------------
# What the compiled module has

MODULE_NAMES = {n for n in dir(core) if public(n)} - {"__all__"}
MODULE_CLASSES = {n for n in MODULE_NAMES if inspect.isclass(getattr(core, n))}
MODULE_FUNCTIONS = {n for n in MODULE_NAMES if n not in MODULE_CLASSES and callable(getattr(core, n))}


def module_kind(raw: Any) -> str:
    if isinstance(raw, (property, types.GetSetDescriptorType, types.MemberDescriptorType)):
        return "property"  # a PyO3 #[getter] is a getset_descriptor
    if isinstance(raw, staticmethod):
        return "staticmethod"
    if isinstance(raw, (classmethod, types.ClassMethodDescriptorType)):
        return "classmethod"
    return "method"


def module_members(cls: type) -> dict[str, Any]:
    """Public attributes defined by the class itself (not inherited from object or Exception)."""
    return {k: v for k, v in vars(cls).items() if public(k)}


def module_params(obj: Any, drop_self: bool) -> list[Param] | None:
    """The parameters of a compiled callable, or None if it exposes no signature."""
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return None
    params = list(sig.parameters.values())
    if drop_self and params and params[0].name in ("self", "cls", "$self", "$cls"):
        params = params[1:]
    return [Param(p.name, p.kind.name, p.default) for p in params]


def show(params: list[Param]) -> str:
    parts = []
    for p in params:
        s = {"VAR_POSITIONAL": "*", "VAR_KEYWORD": "**"}.get(p.kind, "") + p.name
        if p.default is Ellipsis:
            s += "=..."
        elif p.default is not inspect.Parameter.empty:
            s += f"={p.default!r}"
        parts.append(f"{s}[{p.kind.lower()}]" if p.kind in ("POSITIONAL_ONLY", "KEYWORD_ONLY") else s)
    return "(" + ", ".join(parts) + ")"


def compare_params(item: str, compiled: list[Param] | None, stub: list[Param]) -> list[str]:
    if compiled is None:
        return []  # nothing to compare against
    same = len(compiled) == len(stub) and all(
        c.name == s.name
        and c.kind == s.kind
        and (c.default is inspect.Parameter.empty) == (s.default is inspect.Parameter.empty)
        and (s.default is Ellipsis or c.default is Ellipsis or c.default == s.default)
        for c, s in zip(compiled, stub)
    )
    return [] if same else [f"{item}: module has {show(compiled)}, stub has {show(stub)}"]


# ---------------------------------------------------------------------------------------------
# The tests


def test_every_public_name_of_the_module_is_in_the_stub():
    missing = sorted(MODULE_NAMES - set(STUB_NAMES))
    assert not missing, f"in formation_gym._core but not in {STUB.name}: {missing}"


def test_every_name_of_the_stub_is_in_the_module():
    extra = sorted(set(STUB_NAMES) - MODULE_NAMES)
    assert not extra, f"in {STUB.name} but not in formation_gym._core: {extra}"


def test_classes_and_functions_are_the_same_kind_of_object():
    wrong = [
        f"{n}: {'a class' if n in MODULE_CLASSES else 'not a class'} in the module, "
        f"{'a class' if n in STUB_CLASSES else 'not a class'} in the stub"
        for n in sorted(MODULE_NAMES & set(STUB_NAMES))
        if (n in MODULE_CLASSES) != (n in STUB_CLASSES)
    ]
    assert not wrong, "\n".join(wrong)


@pytest.mark.parametrize("name", sorted(set(STUB_CLASSES) & MODULE_CLASSES))
def test_class_members_and_signatures_match(name):
    cls, node = getattr(core, name), STUB_CLASSES[name]
    problems = []

    stub_bases = [ast.unparse(b) for b in node.bases]
    module_bases = [b.__name__ for b in cls.__bases__ if b is not object]
    if stub_bases != module_bases:
        problems.append(f"{name}: bases are {module_bases} in the module, {stub_bases} in the stub")

    members, stubbed = module_members(cls), stub_members(node)
    problems += [f"{name}.{m}: in the module but not in the stub" for m in sorted(set(members) - set(stubbed))]
    problems += [f"{name}.{m}: in the stub but not in the module" for m in sorted(set(stubbed) - set(members))]

    for m in sorted(set(members) & set(stubbed)):
        kind, skind = module_kind(members[m]), stub_kind(stubbed[m])
        if kind != skind:
            problems.append(f"{name}.{m}: a {kind} in the module, a {skind} in the stub")
            continue
        if kind != "property":
            problems += compare_params(
                f"{name}.{m}",
                module_params(getattr(cls, m), drop_self=kind != "staticmethod"),
                stub_params(stubbed[m], drop_first=kind != "staticmethod"),
            )

    if not issubclass(cls, BaseException):  # exceptions inherit their constructor
        init = stub_constructor(node)
        constructible = "__new__" in vars(cls)
        if constructible and init is None:
            problems.append(f"{name}(...): the module's class has a constructor, the stub has no __init__")
        elif init is not None and not constructible:
            problems.append(f"{name}.__init__: in the stub, but the module's class cannot be constructed")
        elif init is not None:
            problems += compare_params(f"{name}.__init__", module_params(cls, False), stub_params(init, True))

    assert not problems, f"{STUB.name} and formation_gym._core differ:\n" + "\n".join(problems)


def test_function_signatures_match():
    problems = []
    for name in sorted(set(STUB_FUNCTIONS) & MODULE_FUNCTIONS):
        problems += compare_params(
            name, module_params(getattr(core, name), False), stub_params(STUB_FUNCTIONS[name], False)
        )
    assert not problems, f"{STUB.name} and formation_gym._core differ:\n" + "\n".join(problems)


def test_the_stub_is_not_empty():
    # A guard against a parse that finds nothing and so compares nothing.
    assert len(STUB_CLASSES) >= 8 and len(STUB_FUNCTIONS) >= 4, sorted(STUB_NAMES)


@pytest.mark.parametrize("name", sorted(MODULE_CLASSES))
def test_every_class_says_it_lives_in_formation_gym_core(name):
    # pickle finds a class by __module__; "_core" alone cannot be imported, so an exception
    # raised in a worker process (vector envs, the Ray backend) could not be sent back.
    cls = getattr(core, name)
    assert cls.__module__ == "formation_gym._core", f"{name}.__module__ is {cls.__module__!r}"
