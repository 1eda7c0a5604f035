"""Every default a public docstring states ("Defaults to X") is the default of the signature.

The public API is everything ``torchrl_sileo.__all__`` exports (classes: their ``__init__``), plus the agents'
and the skills' subpackages. A stated default that is a Python literal (``3``, ``0.1``, ``"stereographic"``,
``None``, ``True``) must equal the signature's; one that is a formula (``sqrt(d)``, "the library's") is left to
the prose.
"""

from __future__ import annotations

import ast
import inspect
import re

import pytest

import torchrl_sileo
import torchrl_sileo.agents
import torchrl_sileo.geometry
import torchrl_sileo.skills

MODULES = (torchrl_sileo, torchrl_sileo.agents, torchrl_sileo.geometry, torchrl_sileo.skills)
_ARG = re.compile(r"^\s{4,}(\w+(?:, \w+)*): (.*)$")


def _public():
    seen = {}
    for module in MODULES:
        for name in module.__all__:
            obj = getattr(module, name)
            if inspect.isclass(obj) or inspect.isfunction(obj):
                seen[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return seen


def _stated_defaults(doc: str) -> dict[str, str]:
    """``{argument: stated default}`` from the ``Args``/``Keyword Args`` entries of a docstring."""
    out, current, text = {}, None, []
    for line in (doc or "").splitlines() + [""]:
        match = _ARG.match(line)
        if match or not line.strip() or line.strip().endswith(":"):
            if current is not None:
                stated = re.search(r"Defaults to (.+?)\.(?:\s|$)", " ".join(text))
                if stated:
                    for arg in current:
                        out[arg] = stated.group(1)
            current, text = (match.group(1).split(", "), [match.group(2)]) if match else (None, [])
        elif current is not None:
            text.append(line.strip())
    return out


def _literal(text: str):
    text = text.strip().strip("`")
    try:
        return True, ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return False, None


PUBLIC = _public()


def test_the_public_api_states_defaults():
    stated = sum(len(_stated_defaults(obj.__doc__)) for obj in PUBLIC.values())
    assert stated >= 25, f"only {stated} documented defaults found: the parser is off"


@pytest.mark.parametrize("name", sorted(PUBLIC))
def test_documented_defaults_are_the_signature_s(name):
    obj = PUBLIC[name]
    doc = obj.__doc__ or ""
    if inspect.isclass(obj):
        doc += "\n" + (obj.__init__.__doc__ or "")
        signature = inspect.signature(obj.__init__)
    else:
        signature = inspect.signature(obj)
    for arg, text in _stated_defaults(doc).items():
        if arg not in signature.parameters:
            continue  # an attribute or a key documented in the same list
        ok, value = _literal(text)
        if ok:
            default = signature.parameters[arg].default
            assert default == value and isinstance(default, bool) == isinstance(value, bool), (
                f"{name}: the docstring says {arg} defaults to {text}, the signature to {default!r}"
            )
