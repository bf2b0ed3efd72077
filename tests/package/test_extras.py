"""The optional extras: the check that names the one to install, its agreement with
``pyproject.toml``, and (in CI) which extras an install really holds.

CI sets ``FREEALIGN_EXPECT_EXTRAS``: ``all`` in the full stage (every extra installed, so the
tests that skip without one cannot skip there) and ``none`` in the core-only stage (``pip install
.`` pulled in none of them: no SUMO, no torch, no matplotlib, no zenoh).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

import pytest

from freealign._extras import EXTRAS, MODULE_EXTRAS, MissingExtraError, missing_extra, require

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"
DISTRIBUTIONS = {"matplotlib": "matplotlib", "libsumo": "libsumo", "sumolib": "sumolib",
                 "sumo": "eclipse-sumo", "pygmtools": "pygmtools", "torch": "torch",
                 "rosbags": "rosbags", "zenoh": "eclipse-zenoh",
                 "numba": "numba"}
"""Module -> the distribution that installs it."""


def test_missing_extra_message_is_one_line(hide_modules):
    hide_modules("libsumo")
    assert missing_extra("sim") == "libsumo"
    with pytest.raises(MissingExtraError) as info:
        require("freealign simulate", "sim")
    assert str(info.value) == ("freealign simulate needs the simulator (SUMO): "
                               "pip install 'freealign[sim]'")
    assert info.value.extra == "sim" and info.value.name == "libsumo"
    assert isinstance(info.value, ImportError)
    require("numpy only", "sim", ())  # nothing asked: nothing missing
    with pytest.raises(ValueError, match="extra: expected one of"):
        missing_extra("gm")


def test_extras_match_pyproject():
    if not PYPROJECT.is_file():
        pytest.skip("no pyproject.toml beside the tests (an installed copy)")
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    optional = project["optional-dependencies"]
    core = " ".join(project["dependencies"])
    for extra, (_, modules) in EXTRAS.items():
        listed = " ".join(optional[extra])
        for module in modules:
            assert DISTRIBUTIONS[module] in listed, (extra, module)
            assert DISTRIBUTIONS[module] not in core, module
    assert set(MODULE_EXTRAS) == set(DISTRIBUTIONS)
    everything, *tools = optional["test"]
    assert [tool.split(">=")[0] for tool in tools] == ["playwright"]  # the browser test
    assert everything.startswith("freealign[") and everything.endswith("]")
    assert set(everything[len("freealign["):-1].split(",")) == {*EXTRAS, "test-tools"}
    assert all(tool.split(">=")[0] not in core for tool in optional["test-tools"])
    for requirement in optional["baselines"] + optional["train"]:
        assert "==" not in requirement, requirement  # lower bounds, not pins


@pytest.mark.skipif("FREEALIGN_EXPECT_EXTRAS" not in os.environ,
                    reason="CI states which extras the install holds")
def test_the_install_holds_the_expected_extras():
    expected = os.environ["FREEALIGN_EXPECT_EXTRAS"]
    assert expected in ("all", "none"), expected
    for extra, (_, modules) in EXTRAS.items():
        for module in modules:
            installed = missing_extra(extra, (module,)) is None
            assert installed == (expected == "all"), (extra, module)
