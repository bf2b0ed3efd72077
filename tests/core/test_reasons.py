"""Reason codes (freealign.reasons): every reason the package can produce has one, every code
is produced somewhere, each acceptance test maps to its own, and docs/formats.md lists them."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import pytest

import freealign
from freealign import ReasonCode
from freealign.acceptance import AcceptanceConfig, Evidence, judge

PACKAGE = Path(freealign.__file__).parent
ROOT = Path(__file__).resolve().parents[2]


def _heads(node: ast.expr) -> list[str]:
    """The literal text a reason expression starts with, for each way it can come out
    (both arms of ``a if c else b``, each operand of ``a or b``); nothing for a reason passed
    on from elsewhere (a name, an attribute, an f-string that starts with a value)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return [node.value]
    if isinstance(node, ast.JoinedStr) and node.values and isinstance(node.values[0],
                                                                      ast.Constant):
        return [str(node.values[0].value)]
    if isinstance(node, ast.IfExp):
        return _heads(node.body) + _heads(node.orelse)
    if isinstance(node, ast.BoolOp):
        return [h for v in node.values for h in _heads(v)]
    return []


def _called(node: ast.Call) -> str:
    func = node.func
    return func.id if isinstance(func, ast.Name) else (
        func.attr if isinstance(func, ast.Attribute) else "")


def _builds_a_result(function: ast.FunctionDef) -> bool:
    return any(isinstance(n, ast.Call) and _called(n).endswith(("Result", "rejected", "_nothing"))
               for n in ast.walk(function))


def produced_reasons() -> dict[str, str]:
    """Every literal reason in the package's source -> where it is: the first argument of a
    ``*rejected(...)`` / ``_nothing(...)`` call, a ``reason=`` keyword, an assignment to
    ``reason`` or ``dropped`` in a function that builds a result, and what ``judge``
    returns."""
    found: dict[str, str] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        exprs: list[ast.expr] = []
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                if _called(node).endswith(("rejected", "_nothing")) and node.args:
                    exprs.append(node.args[0])
                exprs += [k.value for k in node.keywords if k.arg == "reason"]
            elif isinstance(node, ast.FunctionDef) and node.name == "judge":
                exprs += [r.value for r in ast.walk(node)
                          if isinstance(r, ast.Return) and r.value is not None]
            elif isinstance(node, ast.FunctionDef) and _builds_a_result(node):
                exprs += [a.value for a in ast.walk(node) if isinstance(a, ast.Assign) and any(
                    isinstance(t, ast.Name) and t.id in ("reason", "dropped")
                    for t in a.targets)]
        for expr in exprs:
            for head in _heads(expr):
                found.setdefault(head, f"{path.relative_to(PACKAGE)}:{expr.lineno}")
    return found


def test_every_reason_the_package_produces_has_a_code_and_every_code_is_produced():
    found = produced_reasons()
    assert len(found) >= 20  # the scan sees the reasons (align, acceptance, baselines, ...)
    codes = {}
    for head, where in found.items():
        try:
            codes[head] = ReasonCode.of(head)
        except ValueError:
            pytest.fail(f"{where}: the reason {head!r} has no ReasonCode")
    assert set(codes.values()) == set(ReasonCode), set(ReasonCode) - set(codes.values())


def test_the_source_scan_sees_a_reason_without_a_code(tmp_path, monkeypatch):
    module = tmp_path / "freealign"
    module.mkdir()
    (module / "x.py").write_text('def f():\n    return _rejected(f"made_up: {1}")\n')
    monkeypatch.setattr(f"{__name__}.PACKAGE", module)
    assert produced_reasons() == {"made_up: ": "x.py:2"}
    with pytest.raises(ValueError, match="made_up"):
        ReasonCode.of("made_up: ")


def _evidence(**changes) -> Evidence:
    base = {"n_matches": 10, "rmse_m": 0.1, "heading_residual_deg": 1.0, "n_unexplained": 0,
            "log_likelihood_ratio": 60.0, "margin": 40.0, "noise_m": 0.1,
            "decoy_log_likelihood_ratio": 5.0, "decoy_scale_nats": 2.0}
    return Evidence(**{**base, **changes})


@pytest.mark.parametrize(("changes", "code"), [
    ({}, ReasonCode.OK),
    ({"n_matches": 2}, ReasonCode.TOO_FEW_MATCHES),
    ({"rmse_m": 0.6}, ReasonCode.HIGH_RESIDUAL),
    ({"heading_residual_deg": 20.0}, ReasonCode.INCONSISTENT_HEADINGS),
    ({"log_likelihood_ratio": 3.0, "margin": 3.0}, ReasonCode.WEAK_EVIDENCE),
    ({"margin": 2.0}, ReasonCode.AMBIGUOUS),
    ({"decoy_log_likelihood_ratio": 58.0}, ReasonCode.LIKE_DECOY),
])
def test_each_acceptance_test_has_its_code(changes, code):
    assert ReasonCode.of(judge(_evidence(**changes), AcceptanceConfig())) is code


def test_codes_are_strings_and_parse_the_first_word():
    assert ReasonCode.AMBIGUOUS == "ambiguous" and isinstance(ReasonCode.OK, str)
    assert json.dumps({"code": ReasonCode.LIKE_DECOY}) == '{"code": "like_decoy"}'
    assert str(ReasonCode.TOO_FEW_BOXES) == "too_few_boxes"
    assert ReasonCode.of("ok") is ReasonCode.OK
    assert ReasonCode.of("ambiguous: margin 4.2 nats < 9.0") is ReasonCode.AMBIGUOUS
    assert ReasonCode.of("dropped: a different pose overtook the accepted one; ok") is (
        ReasonCode.DROPPED)
    for bad in ("", "okay", "Ambiguous: x", 3):
        with pytest.raises(ValueError, match="^reason: "):
            ReasonCode.of(bad)


def test_docs_list_every_code():
    text = (ROOT / "docs" / "formats.md").read_text()
    section = text.split("## Reason codes", 1)[1].split("\n## ", 1)[0]
    listed = re.findall(r"^\| `([a-z_]+)` \|", section, flags=re.MULTILINE)
    assert listed == [c.value for c in ReasonCode]
