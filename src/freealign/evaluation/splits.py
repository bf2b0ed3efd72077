"""The fixed tuning and test splits that every benchmark names, and their pair cases.

Nothing that tunes a threshold may read a test split; a benchmark table names its split.

**V2X-Sim** (the eight scenes of the V2X-Sim export (docs/datasets.md): 1, 3, 4, 5, 8, 19, 27, 28) is split
by scene, never by pair or frame (the frames of one scene share their objects and layout):
:data:`V2XSIM_TUNE_SCENES` = 1, 3, 4, 5, 8, 19 and :data:`V2XSIM_TEST_SCENES` = 27, 28. The
edge-feature network (:mod:`freealign.gnn.data`) trains on the tuning scenes except
:data:`V2XSIM_VALIDATION_SCENES` (19) and holds out the same test scenes.

**Simulator** scenes are split by road network *and* seed. The presets draw six networks
(``grid``, ``spider``, ``bs3d``, ``fkk_in``, ``A10KW``, ``fokr_bs_demo``), all of them looked at
while the defaults were tuned, so none of them can be a clean test. SUMO ships more real
networks under its ``tools/game/``; two of them need no work beyond what
:func:`freealign.sim.network.prepare_network` already does (``corridor``'s player-driven traffic
lights are rebuilt as fixed-time ones, ``DRT`` is used as shipped) and host a roadside unit and
2-5 agent vehicles at a signalised junction. They are the test networks
(:data:`SIM_TEST_NETWORKS`: ``DRT``, an OpenStreetMap town, and ``corridor``, an arterial with a
row of signalised junctions); no preset draws them. The tuning networks
(:data:`SIM_TUNE_NETWORKS`) are five of the six; ``A10KW``, a motorway, is left out, unlike the
urban junctions that the scenes' roadside unit watches. The seeds are disjoint too: scene ``k``
of a split runs on network ``k mod len(networks)`` with seed ``first seed + k``
(:data:`SIM_TUNE_SEEDS`, :data:`SIM_TEST_SEEDS`).

Every simulator scene is simulated once (:func:`simulate_truth`, traffic and agents by
:data:`SIM_CONFIG`, everything each agent could sense kept as its ground truth); each cell of
the sensor grid (:mod:`freealign.evaluation.grid`) then runs its own detector model over the
same truth (:func:`cell_cases`), so the cells differ in the sensor alone.
"""

from __future__ import annotations

import dataclasses
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from freealign.datasets.cases import PairCase, count_common, frame_cases
from freealign.datasets.labels import CAR
from freealign.datasets.records import AgentFrame, agent_pairs
from freealign.datasets.v2xsim import load_v2xsim
from freealign.evaluation.grid import BASE_CELL, GridCell
from freealign.own_box import with_own_box
from freealign.sim.presets import SimConfig, make_config
from freealign.sim.records import SimFrame
from freealign.sim.sensor import detect

__all__ = [
    "SIM_CONFIG",
    "SIM_FRAMES_PER_SCENE",
    "SIM_TEST_NETWORKS",
    "SIM_TEST_SEEDS",
    "SIM_TUNE_NETWORKS",
    "SIM_TUNE_SEEDS",
    "SPLITS",
    "V2XSIM_SCENES",
    "V2XSIM_TEST_SCENES",
    "V2XSIM_TUNE_SCENES",
    "V2XSIM_VALIDATION_SCENES",
    "SimScene",
    "cell_cases",
    "sending_own_box",
    "sim_scenes",
    "simulate_truth",
    "split_cases",
    "v2xsim_cases",
    "v2xsim_files",
]

V2XSIM_SCENES: tuple[int, ...] = (1, 3, 4, 5, 8, 19, 27, 28)
"""The V2X-Sim scenes of the V2X-Sim export (docs/datasets.md)."""
V2XSIM_TUNE_SCENES: tuple[int, ...] = (1, 3, 4, 5, 8, 19)
"""V2X-Sim scenes that tuning and training may use."""
V2XSIM_VALIDATION_SCENES: tuple[int, ...] = (19,)
"""The tuning scene that the edge-feature network validates on (not trained on)."""
V2XSIM_TEST_SCENES: tuple[int, ...] = (27, 28)
"""V2X-Sim scenes never seen in tuning, training or calibration."""

SIM_TUNE_NETWORKS: tuple[str, ...] = ("grid", "spider", "bs3d", "fkk_in", "fokr_bs_demo")
"""Road networks of the simulator's tuning split."""
SIM_TEST_NETWORKS: tuple[str, ...] = ("DRT", "corridor")
"""Road networks of the simulator's test split (no preset draws them)."""
SIM_TUNE_SEEDS = range(1_000, 100_000)
"""Seeds of the simulator's tuning scenes."""
SIM_TEST_SEEDS = range(900_000, 1_000_000)
"""Seeds of the simulator's test scenes (disjoint from the tuning seeds)."""
SIM_FRAMES_PER_SCENE = 5
"""Frames per simulator scene, one second apart."""

SIM_CONFIG: SimConfig = make_config(
    "v2xsim", name="trust", frame_rate_hz=1.0, frames_per_scene=SIM_FRAMES_PER_SCENE,
    n_vehicle_agents=(2, 5), with_rsu=True, prefer_signalised=True, rsu_height_m=(5.0, 7.0),
    agent_radius_m=35.0, comm_range_m=None,
    gt_limits_m=(-80.0, 80.0, -80.0, 80.0))
"""Traffic and agents of a simulator scene: a roadside unit 5-7 m high at a signalised
junction and 2-5 connected vehicles within 35 m of it, frames 1 s apart. Its ground truth keeps
every object within 80 m of an agent, more than any grid cell's detector senses (its range plus
the 10 m margin of occluders)."""

SPLITS: tuple[str, ...] = ("v2xsim-tune", "v2xsim-test", "sim-tune", "sim-test")
"""The named splits."""


@dataclass(frozen=True)
class SimScene:
    """One simulator scene of a split: its road network and seed."""

    network: str
    seed: int


def _part(split: str, kind: str) -> str:
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    source, part = split.split("-")
    if source != kind:
        raise ValueError(f"split: expected a {kind}-* split, got {split!r}")
    return part


def sim_scenes(split: str, n_scenes: int, *, start: int = 0) -> tuple[SimScene, ...]:
    """Scenes ``start .. start + n_scenes - 1`` of the simulator split ``split``
    (``"sim-tune"`` or ``"sim-test"``): scene ``k`` runs on network ``k mod len(networks)``
    with seed ``first seed + k``.

    Raises:
        ValueError: unknown split, a negative count or start, or more scenes than seeds.
    """
    part = _part(split, "sim")
    if n_scenes < 0 or start < 0:
        raise ValueError(f"n_scenes, start: expected >= 0, got {n_scenes}, {start}")
    networks = SIM_TUNE_NETWORKS if part == "tune" else SIM_TEST_NETWORKS
    seeds = SIM_TUNE_SEEDS if part == "tune" else SIM_TEST_SEEDS
    if start + n_scenes > len(seeds):
        raise ValueError(f"n_scenes: the split has {len(seeds)} seeds, asked for scenes up to "
                         f"{start + n_scenes}")
    return tuple(SimScene(networks[k % len(networks)], seeds[k])
                 for k in range(start, start + n_scenes))


def simulate_truth(scene: SimScene, *, n_frames: int = SIM_FRAMES_PER_SCENE,
                   config: SimConfig = SIM_CONFIG) -> list[SimFrame]:
    """Simulate ``scene`` (``n_frames`` frames of ``config`` on the scene's network and seed).

    The frames' ground truth (every object within ``config.gt_limits_m`` of each agent, in
    its frame) is what :func:`cell_cases` runs each cell's detector on.

    Raises:
        RuntimeError: SUMO failed, or no draw of the scene could place its agents.
    """
    from freealign.sim.run import simulate

    return list(simulate(config, n_frames=n_frames, rng=scene.seed, networks=(scene.network,)))


def _keeps(kinds: tuple[str, str], agents: str) -> bool:
    if agents == "vehicles":
        return kinds == ("vehicle", "vehicle")
    if agents == "rsu":
        return "rsu" in kinds
    return True


def cell_cases(frames: Iterable[SimFrame], cell: GridCell = BASE_CELL, *,
               scene: SimScene | None = None, seed: int = 0, send_own_box: bool = False
               ) -> Iterator[PairCase]:
    """The pair cases of simulated ``frames`` seen by the detector of ``cell``.

    Each agent's detections are drawn anew by :func:`freealign.sim.sensor.detect` with
    ``cell.sensor`` from its ground truth (the boxes within the detector's range plus 10 m of
    occluders); the ordered agent pairs that ``cell.agents`` keeps are yielded with their true
    transform and ``n_common`` (:mod:`freealign.datasets.cases`). The detector's generator
    depends on ``seed`` (or the scene's), the cell's name, the frame and the agent only, so a
    case is the same whichever other cells or scenes run.

    Args:
        frames: frames of :func:`simulate_truth`.
        cell: the grid cell.
        scene: the scene the frames come from (names the cases, seeds the detector).
        seed: the detector's seed when ``scene`` is None.
        send_own_box: each vehicle agent sends its own box with its detections
            (:func:`freealign.with_own_box`); ``n_common`` counts the boxes sent, so a pair
            whose agents see each other shares up to two boxes more.
    """
    sensor = cell.sensor
    key = zlib.crc32(cell.name.encode())
    base_seed = scene.seed if scene is not None else int(seed)
    where = f"{scene.network} seed {scene.seed}" if scene is not None else f"seed {base_seed}"
    for sim_frame in frames:
        frame = sim_frame.frame
        agents = {}
        for aid, agent in frame.agents.items():
            gt = agent.gt_boxes
            sensed = np.hypot(gt[:, 0], gt[:, 1]) <= sensor.range_m + 10.0
            rng = np.random.default_rng([base_seed, key, frame.scene, frame.frame,
                                         zlib.crc32(aid.encode())])
            det = detect(gt[sensed], agent.gt_labels[sensed], sensor, rng)
            agents[aid] = dataclasses.replace(agent, boxes=det.boxes, scores=det.scores,
                                              labels=det.labels)
        frame = dataclasses.replace(frame, agents=agents)
        for ego, collab, T in agent_pairs(frame):
            kinds = (sim_frame.truth[ego.agent_id].kind, sim_frame.truth[collab.agent_id].kind)
            if not _keeps(kinds, cell.agents):
                continue
            if send_own_box:
                ego, collab = sending_own_box(ego), sending_own_box(collab)
            n_common = count_common(ego.boxes[:, :2], collab.boxes[:, :2], T)
            yield PairCase(
                ego_boxes=ego.boxes, collab_boxes=collab.boxes,
                ego_labels=ego.labels, collab_labels=collab.labels,
                ego_scores=ego.scores, collab_scores=collab.scores, T_true=T,
                n_common=n_common,
                name=f"{cell.name} {where} scene {frame.scene} frame {frame.frame} "
                     f"ego {ego.agent_id} ({kinds[0]}) collab {collab.agent_id} ({kinds[1]})")


def sending_own_box(agent: AgentFrame) -> AgentFrame:
    """``agent`` with its own box among its detections, label car, score 1
    (:func:`freealign.with_own_box`; unchanged without an ``own_box``)."""
    if agent.own_box is None:
        return agent
    boxes, labels, scores = with_own_box(agent.boxes, agent.own_box, labels=agent.labels,
                                         scores=agent.scores, own_label=CAR)
    return dataclasses.replace(agent, boxes=boxes, labels=labels, scores=scores)


def v2xsim_files(split: str, data: str | Path) -> list[Path]:
    """The files (``scene_NNN.jsonl``) of the V2X-Sim scenes of ``split`` (``"v2xsim-tune"``
    or ``"v2xsim-test"``) in the folder ``data``, in scene order.

    Raises:
        ValueError: unknown split, or a split scene missing from ``data``.
    """
    part = _part(split, "v2xsim")
    scenes = V2XSIM_TUNE_SCENES if part == "tune" else V2XSIM_TEST_SCENES
    folder = Path(data)
    files = [folder / f"scene_{s:03d}.jsonl" for s in scenes]
    missing = [s for s, f in zip(scenes, files, strict=True) if not f.is_file()]
    if missing:
        raise ValueError(f"data: {folder} lacks the {split} scenes {missing}")
    return files


def v2xsim_cases(split: str, data: str | Path) -> Iterator[PairCase]:
    """Every ordered agent pair of every frame of the V2X-Sim scenes of ``split``
    (``"v2xsim-tune"`` or ``"v2xsim-test"``) in the folder ``data`` (``scene_*.jsonl``).

    Raises:
        ValueError: unknown split, or a split scene missing from ``data`` (at the call).
    """
    files = v2xsim_files(split, data)
    return (case for f in files for case in frame_cases(load_v2xsim(f)))


def _sim_split_cases(split: str, cell: GridCell, n_scenes: int) -> Iterator[PairCase]:
    for scene in sim_scenes(split, n_scenes):
        yield from cell_cases(simulate_truth(scene), cell, scene=scene)


def split_cases(split: str, *, data: str | Path | None = None, cell: GridCell | None = None,
                n_scenes: int = 8) -> Iterator[PairCase]:
    """The pair cases of a named split (one of :data:`SPLITS`).

    Args:
        split: ``"v2xsim-tune"``, ``"v2xsim-test"``, ``"sim-tune"`` or ``"sim-test"``.
        data: the V2X-Sim folder (V2X-Sim splits only).
        cell: the sensor-grid cell (simulator splits; default the base cell).
        n_scenes: simulator scenes to run (the split's first ``n_scenes``), each simulated
            when the iteration reaches it.

    Raises:
        ValueError: unknown split, or an argument that does not fit it (at the call).
    """
    if split not in SPLITS:
        raise ValueError(f"split: expected one of {SPLITS}, got {split!r}")
    if split.startswith("v2xsim"):
        if data is None:
            raise ValueError(f"data: the V2X-Sim folder is needed for {split!r}")
        if cell is not None:
            raise ValueError(f"cell: V2X-Sim splits have no sensor grid, got {cell.name!r}")
        return v2xsim_cases(split, data)
    if data is not None:
        raise ValueError(f"data: simulator splits read no data folder, got {data!r}")
    sim_scenes(split, n_scenes)  # checks the count
    return _sim_split_cases(split, BASE_CELL if cell is None else cell, n_scenes)
