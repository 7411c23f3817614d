"""python/formation_gym/_core.pyi names only what the compiled module has."""

import ast
import os

import formation_gym._core as core

STUB = os.path.join(os.path.dirname(__file__), "..", "python", "formation_gym", "_core.pyi")


def test_stub_matches_the_compiled_module():
    tree = ast.parse(open(STUB, encoding="utf-8").read())
    for node in tree.body:
        if isinstance(node, ast.ClassDef):
            cls = getattr(core, node.name)
            for f in node.body:
                if isinstance(f, ast.FunctionDef) and f.name != "__init__":
                    assert hasattr(cls, f.name), f"{node.name}.{f.name} is in the stub but not in the module"
        elif isinstance(node, ast.FunctionDef):
            assert hasattr(core, node.name), node.name
    for name in ("Scenario", "Simulator", "Env", "BatchEnv", "ScenarioError", "ActionError"):
        assert any(isinstance(n, ast.ClassDef) and n.name == name for n in tree.body), f"{name} missing from the stub"
