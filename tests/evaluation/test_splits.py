"""The fixed splits and the sensor grid (freealign.evaluation.splits, freealign.evaluation.grid):
disjoint, fixed, valid cells that vary what their names say, occlusion on and off, and pair
cases of a small simulated scene."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from freealign.datasets.cases import count_common
from freealign.datasets.labels import CAR
from freealign.evaluation import splits
from freealign.evaluation.grid import (
    AGENT_PAIRS,
    BASE_CELL,
    BASE_SENSOR,
    GRID,
    GridCell,
    grid_cells,
)
from freealign.evaluation.splits import (
    SIM_TEST_NETWORKS,
    SIM_TEST_SEEDS,
    SIM_TUNE_NETWORKS,
    SIM_TUNE_SEEDS,
    V2XSIM_SCENES,
    V2XSIM_TEST_SCENES,
    V2XSIM_TUNE_SCENES,
    V2XSIM_VALIDATION_SCENES,
    SimScene,
    sim_scenes,
    split_cases,
    v2xsim_cases,
)
from freealign.sim.network import NETWORKS
from freealign.sim.presets import PRESETS
from freealign.sim.sensor import SensorModel, detect

# --- the splits ---------------------------------------------------------------------------------


def test_v2xsim_scenes_split_once_and_fixed():
    assert V2XSIM_TEST_SCENES == (27, 28)
    assert V2XSIM_TUNE_SCENES == (1, 3, 4, 5, 8, 19)
    assert set(V2XSIM_TUNE_SCENES).isdisjoint(V2XSIM_TEST_SCENES)
    for scene in V2XSIM_SCENES:
        assert (scene in V2XSIM_TUNE_SCENES) + (scene in V2XSIM_TEST_SCENES) == 1
    assert sorted(V2XSIM_TUNE_SCENES + V2XSIM_TEST_SCENES) == sorted(V2XSIM_SCENES)
    assert set(V2XSIM_VALIDATION_SCENES) <= set(V2XSIM_TUNE_SCENES)


def test_gnn_data_uses_the_split_constants():
    from freealign.gnn import data

    assert data.V2XSIM_TEST_SCENES is splits.V2XSIM_TEST_SCENES
    assert data.V2XSIM_VALIDATION_SCENES is splits.V2XSIM_VALIDATION_SCENES


def test_real_data_scenes_are_the_split_scenes():
    folder = Path(__file__).resolve().parents[3] / "shared" / "data" / "v2xsim"
    if not folder.is_dir():
        pytest.skip("shared/data/v2xsim is not beside the checkout")
    found = sorted(int(re.fullmatch(r"scene_(\d+)\.jsonl", p.name).group(1))
                   for p in folder.glob("scene_*.jsonl"))
    assert found == sorted(V2XSIM_SCENES)


def test_sim_split_disjoint_and_fixed():
    assert SIM_TEST_NETWORKS == ("DRT", "corridor")
    assert SIM_TEST_SEEDS == range(900_000, 1_000_000)
    assert set(SIM_TUNE_NETWORKS).isdisjoint(SIM_TEST_NETWORKS)
    assert set(SIM_TUNE_NETWORKS + SIM_TEST_NETWORKS) <= set(NETWORKS)
    assert set(SIM_TUNE_SEEDS).isdisjoint(SIM_TEST_SEEDS)
    # no preset draws a test network
    for preset in PRESETS.values():
        assert set(preset.networks).isdisjoint(SIM_TEST_NETWORKS)
    assert sim_scenes("sim-test", 3) == (SimScene("DRT", 900_000), SimScene("corridor", 900_001),
                                         SimScene("DRT", 900_002))
    tune = sim_scenes("sim-tune", 40)
    assert {s.network for s in tune} == set(SIM_TUNE_NETWORKS)
    assert all(s.seed in SIM_TUNE_SEEDS for s in tune)
    assert len({s.seed for s in tune}) == 40
    assert sim_scenes("sim-tune", 2, start=5) == tune[5:7]


def test_split_arguments_checked():
    with pytest.raises(ValueError, match="split"):
        sim_scenes("sim-dev", 1)
    with pytest.raises(ValueError, match="split"):
        sim_scenes("v2xsim-test", 1)
    with pytest.raises(ValueError, match="n_scenes"):
        sim_scenes("sim-test", len(SIM_TEST_SEEDS) + 1)
    with pytest.raises(ValueError, match="split"):
        split_cases("test")
    with pytest.raises(ValueError, match="data"):
        split_cases("v2xsim-test")
    with pytest.raises(ValueError, match="cell"):
        split_cases("v2xsim-test", data=".", cell=BASE_CELL)
    with pytest.raises(ValueError, match="data"):
        split_cases("sim-test", data=".")


def _write_scene(folder: Path, scene: int) -> None:
    """One frame of two agents 10 m apart that see three cars."""
    cars = np.array([[5.0, 2.0], [12.0, -3.0], [-4.0, 6.0]])

    def agent(x: float) -> dict:
        T = np.eye(4)
        T[0, 3] = x
        boxes = [[cx - x, cy, -0.8, 4.5, 1.9, 1.6, 0.3 * k] for k, (cx, cy) in enumerate(cars)]
        return {"T_global_from_agent": T.tolist(), "gt_boxes": [[*b, 1] for b in boxes],
                "pred_boxes": boxes, "pred_scores": [0.9] * 3, "pred_labels": [1] * 3}

    line = {"scene": scene, "frame": 0, "agents": {"1": agent(0.0), "2": agent(10.0)}}
    (folder / f"scene_{scene:03d}.jsonl").write_text(json.dumps(line) + "\n")


def test_v2xsim_cases_read_only_their_scenes(tmp_path):
    for scene in V2XSIM_SCENES:
        _write_scene(tmp_path, scene)
    test = list(split_cases("v2xsim-test", data=tmp_path))
    tune = list(v2xsim_cases("v2xsim-tune", tmp_path))
    scene_of = [int(re.match(r"scene (\d+) ", c.name).group(1)) for c in test + tune]
    assert sorted(set(scene_of[:len(test)])) == list(V2XSIM_TEST_SCENES)
    assert sorted(set(scene_of[len(test):])) == list(V2XSIM_TUNE_SCENES)
    assert len(test) == 2 * len(V2XSIM_TEST_SCENES)  # two ordered pairs per frame
    assert all(c.n_common == 3 for c in test + tune)
    (tmp_path / "scene_028.jsonl").unlink()
    with pytest.raises(ValueError, match=r"data: .* lacks the v2xsim-test scenes \[28\]"):
        v2xsim_cases("v2xsim-test", tmp_path)


# --- the grid -----------------------------------------------------------------------------------

_UNITS = {"m": "centre_noise_m", "deg": "heading_noise_deg", "pct": "flip_probability",
          "fp": "false_positives_per_frame"}


def _named_changes(name: str) -> tuple[dict, str]:
    """What a cell's name says it changes: (SensorModel fields, agent pairs)."""
    if name == "base":
        return {}, "all"
    if name.startswith("agents-"):
        return {}, name.removeprefix("agents-")
    if name == "occlusion-off":
        return {"occlusion": False}, "all"
    if name == "range-misses-off":
        return {"recall_half_range_m": None}, "all"
    if m := re.fullmatch(r"range-misses-([\d.]+)m", name):
        return {"recall_half_range_m": float(m.group(1))}, "all"
    axis = {"centre": "m", "yaw": "deg", "flips": "pct", "fp": ""}
    head, _, value = name.partition("-")
    if head in axis:
        unit = axis[head]
        number = float(value.removesuffix(unit)) if unit else float(value)
        field = _UNITS[unit or "fp"]
        return {field: number / 100 if unit == "pct" else number}, "all"
    assert head == "hard", name
    tokens = value.split("-")
    agents = "rsu" if tokens[-1] == "rsu" else "all"
    changes: dict = {}
    for token in tokens:
        m = re.fullmatch(r"([\d.]+)(m|deg|pct|fp)", token)
        if m is None:
            continue
        number, unit = float(m.group(1)), m.group(2)
        if unit == "m" and "centre_noise_m" in changes:  # the second length: the miss range
            changes["recall_half_range_m"] = number
        else:
            changes[_UNITS[unit]] = number / 100 if unit == "pct" else number
    return changes, agents


def _differences(sensor: SensorModel) -> dict:
    return {f.name: getattr(sensor, f.name) for f in dataclasses.fields(SensorModel)
            if getattr(sensor, f.name) != getattr(BASE_SENSOR, f.name)}


def test_grid_cells_are_valid_and_vary_what_their_names_say():
    names = [c.name for c in GRID]
    assert len(set(names)) == len(names)
    assert GRID[0] is BASE_CELL
    for cell in GRID:
        assert isinstance(cell.sensor, SensorModel)
        changes, agents = _named_changes(cell.name)
        assert _differences(cell.sensor) == pytest.approx(changes), cell.name
        assert cell.agents == agents, cell.name


def test_grid_spans_the_axes():
    def values(field: str) -> set:
        return {getattr(c.sensor, field) for c in GRID}

    assert min(values("centre_noise_m")) == 0.05 and max(values("centre_noise_m")) == 0.4
    assert min(values("heading_noise_deg")) == 1.0 and max(values("heading_noise_deg")) == 6.0
    assert min(values("flip_probability")) == 0.0 and max(values("flip_probability")) == 0.2
    assert values("false_positives_per_frame") >= {0.0, 3.0}
    assert values("occlusion") == {True, False}
    assert None in values("recall_half_range_m") and len(values("recall_half_range_m")) >= 3
    assert {c.agents for c in GRID} == set(AGENT_PAIRS)
    hard = grid_cells(["hard-0.4m-6deg-20pct-3fp"])[0].sensor
    assert (hard.centre_noise_m, hard.heading_noise_deg, hard.flip_probability,
            hard.false_positives_per_frame) == (0.4, 6.0, 0.2, 3.0)


def test_grid_cell_arguments_checked():
    with pytest.raises(ValueError, match="changes"):
        GridCell("x", {"no_such_field": 1})
    with pytest.raises(ValueError, match="agents"):
        GridCell("x", agents="pedestrians")
    with pytest.raises(ValueError, match="names"):
        grid_cells(["base", "nope"])
    assert [c.name for c in grid_cells(["fp-3", "base"])] == ["fp-3", "base"]


def test_occlusion_off_detects_the_hidden_box():
    """A car 20 m ahead stands right behind a van 8 m ahead: hidden with occlusion on."""
    boxes = np.array([[8.0, 0.0, -0.6, 5.0, 2.2, 2.6, 0.0],     # van, top 0.7 m above the lidar
                      [20.0, 0.0, -1.0, 4.5, 1.9, 1.5, 0.0],    # the hidden car
                      [0.0, 15.0, -1.0, 4.5, 1.9, 1.5, 0.0]])   # a car in plain view
    labels = np.ones(3, dtype=np.int64)
    sure = dataclasses.replace(BASE_SENSOR, recall_max=1.0, recall_half_range_m=None,
                               score_threshold=0.0, false_positives_per_frame=0.0)
    on, off = sure, dataclasses.replace(sure, occlusion=False)
    for seed in range(20):
        seen_on = detect(boxes, labels, on, np.random.default_rng(seed))
        seen_off = detect(boxes, labels, off, np.random.default_rng(seed))
        assert 1 not in seen_on.source and {0, 2} <= set(seen_on.source)
        assert set(seen_off.source) == {0, 1, 2}
        assert seen_on.visibility[1] < on.min_visible_fraction
        assert np.all(seen_off.visibility == 1.0)
    assert SensorModel().occlusion  # the default is unchanged


# --- pair cases of a simulated scene --------------------------------------------------------------


@pytest.fixture(scope="module")
def test_scene():
    pytest.importorskip("libsumo")
    scene = sim_scenes("sim-test", 1)[0]
    return scene, splits.simulate_truth(scene, n_frames=2)


def test_cell_cases_share_the_truth(test_scene):
    scene, frames = test_scene
    assert all(f.network == scene.network for f in frames)
    base = list(splits.cell_cases(frames, BASE_CELL, scene=scene))
    again = list(splits.cell_cases(frames, BASE_CELL, scene=scene))
    n_agents = [len(f.frame.agents) for f in frames]
    assert len(base) == sum(n * (n - 1) for n in n_agents)
    for a, b in zip(base, again, strict=True):  # the same cell draws the same detections
        assert np.array_equal(a.ego_boxes, b.ego_boxes) and a.name == b.name
    assert all(c.n_common == count_common(c.ego_boxes[:, :2], c.collab_boxes[:, :2], c.T_true)
               for c in base)
    assert all(c.name.startswith(f"base {scene.network} seed {scene.seed}") for c in base)
    off = list(splits.cell_cases(frames, grid_cells(["occlusion-off"])[0], scene=scene))
    assert [c.T_true.tolist() for c in off] == [c.T_true.tolist() for c in base]
    assert sum(len(c.ego_boxes) for c in off) > sum(len(c.ego_boxes) for c in base)
    rsu = list(splits.cell_cases(frames, grid_cells(["agents-rsu"])[0], scene=scene))
    vehicles = list(splits.cell_cases(frames, grid_cells(["agents-vehicles"])[0], scene=scene))
    assert rsu and vehicles and len(rsu) + len(vehicles) == len(base)
    assert all("(rsu)" in c.name for c in rsu)
    assert all("(rsu)" not in c.name for c in vehicles)
    noisy = list(splits.cell_cases(frames, grid_cells(["centre-0.4m"])[0], scene=scene))
    assert np.median([c.n_common for c in noisy]) <= np.median([c.n_common for c in base])


def test_cell_cases_sending_own_boxes_add_each_vehicle_once(test_scene):
    scene, frames = test_scene
    base = list(splits.cell_cases(frames, BASE_CELL, scene=scene))
    own = list(splits.cell_cases(frames, BASE_CELL, scene=scene, send_own_box=True))
    assert [c.name for c in own] == [c.name for c in base]
    seen = 0
    for b, o in zip(base, own, strict=True):
        for side in ("ego", "collab"):
            is_rsu = re.search(rf"{side} \S+ \((\w+)\)", b.name).group(1) == "rsu"
            added = len(getattr(o, f"{side}_boxes")) - len(getattr(b, f"{side}_boxes"))
            assert added == (0 if is_rsu else 1)
            if added:
                assert getattr(o, f"{side}_labels")[-1] == CAR
                assert getattr(o, f"{side}_scores")[-1] == 1.0
        # the same detections first; n_common counts the boxes sent
        assert np.array_equal(o.ego_boxes[:len(b.ego_boxes)], b.ego_boxes)
        assert o.n_common == count_common(o.ego_boxes[:, :2], o.collab_boxes[:, :2], o.T_true)
        assert o.n_common >= b.n_common
        seen += o.n_common > b.n_common
    assert seen  # some vehicles see each other
