"""The client implements every operation of openapi/openapi.json, and no other."""

from __future__ import annotations

import ast
import inspect
import json

from conftest import REPO_ROOT

from apprentice_client import Operation
from apprentice_client import client as client_module

HTTP_METHODS = {"get", "put", "post", "delete", "patch", "head", "options"}


def documented_operations() -> set[tuple[str, str]]:
    document = json.loads((REPO_ROOT / "openapi" / "openapi.json").read_text())
    return {
        (method.upper(), path)
        for path, item in document["paths"].items()
        for method in item
        if method in HTTP_METHODS
    }


def test_every_documented_operation_is_in_the_registry() -> None:
    registered = {(op.method, op.path) for op in Operation}
    missing = documented_operations() - registered
    assert not missing, f"operations of openapi.json the client lacks: {sorted(missing)}"
    unknown = registered - documented_operations()
    assert not unknown, f"client operations openapi.json does not document: {sorted(unknown)}"


def test_every_registered_operation_has_a_client_method() -> None:
    tree = ast.parse(inspect.getsource(client_module))
    (client_class,) = [n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Client"]
    used: dict[str, list[str]] = {}
    for method in client_class.body:
        if isinstance(method, ast.FunctionDef) and not method.name.startswith("_"):
            for node in ast.walk(method):
                if (
                    isinstance(node, ast.Attribute)
                    and isinstance(node.value, ast.Name)
                    and node.value.id == "Operation"
                ):
                    used.setdefault(node.attr, []).append(method.name)
    unused = [op.name for op in Operation if op.name not in used]
    assert not unused, f"registered operations no public Client method sends: {unused}"


def test_only_idempotent_operations_are_retried() -> None:
    retried = {op.name for op in Operation if op.retry}
    gets = {op.name for op in Operation if op.method == "GET"}
    assert retried == (gets - {"READYZ"}) | {"TELL", "FAIL"}
