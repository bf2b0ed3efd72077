"""A CoAlign-style local pose refinement (Lu et al., ICRA 2023), as a baseline.

CoAlign corrects noisy agent poses with an agent-object pose graph: every agent's boxes are
placed in a common frame with the (noisy) reported poses, boxes of different agents closer than
an association radius (1.5 m) are taken to be one object, and the agent poses and object poses
are solved jointly by robust least squares, the ego's pose held fixed. It starts from the
reported poses, so it corrects what the radius can bridge and nothing more: beyond a few metres
of pose error the associations are wrong or missing and the poses stay where they were (the
point of comparing it with a global method).

Here an object node has a BEV position and a heading; each detection contributes a residual on
the object's position in the observing agent's frame (``position_sigma_m``) and on its heading
modulo pi (``heading_sigma_deg``); scipy's ``least_squares`` minimises them under a Huber loss.
An agent keeps its reported pose unless a chain of agents, each pair sharing at least
``min_associations`` objects, links it to the ego (agents tied only to each other could move
together freely).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from freealign._validation import as_boxes, check_positive
from freealign.geometry import SE2, se2_matrix, transform_boxes

__all__ = ["CoAlignConfig", "CoAlignResult", "coalign_refine"]


@dataclass(frozen=True, kw_only=True)
class CoAlignConfig:
    """Parameters of :func:`coalign_refine`.

    Attributes:
        association_radius_m: boxes of two agents closer than this (m, under the reported
            poses) are one object (CoAlign: 1.5 m).
        min_associations: two agents are linked when they share at least this many objects;
            an agent is refined when linked to the ego, directly or through other agents.
        position_sigma_m: standard deviation of a detected centre (m).
        heading_sigma_deg: standard deviation of a detected heading (deg, modulo 180).
        huber_scale: Huber loss threshold, in standard deviations.
        max_iterations: function evaluations of ``least_squares`` per variable (x 100).
    """

    association_radius_m: float = 1.5
    min_associations: int = 3
    position_sigma_m: float = 0.2
    heading_sigma_deg: float = 5.0
    huber_scale: float = 2.0
    max_iterations: int = 100

    def __post_init__(self) -> None:
        for name in ("association_radius_m", "position_sigma_m", "heading_sigma_deg",
                     "huber_scale"):
            check_positive(name, getattr(self, name))
        if self.min_associations < 1:
            raise ValueError(f"min_associations: expected >= 1, got {self.min_associations}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations: expected >= 1, got {self.max_iterations}")


@dataclass(frozen=True)
class CoAlignResult:
    """The outcome of :func:`coalign_refine`.

    Attributes:
        transforms: ``(3, 3)`` refined ``T_ego_from_agent`` per agent (index 0 the ego: the
            identity).
        refined: ``(A,)`` bool, whether each agent's pose was changed by the solve.
        n_associations: ``(A,)`` objects each agent shares with the others.
        cost: final least-squares cost (lower is better; 0 when nothing was solved).
    """

    transforms: list[NDArray[np.float64]]
    refined: NDArray[np.bool_]
    n_associations: NDArray[np.int64]
    cost: float


def _associate(placed: list[NDArray[np.float64]], radius_m: float
               ) -> list[list[tuple[int, int]]]:
    """Greedy clustering of every agent's placed centres: each cluster is a list of
    (agent, box) with at most one box per agent, within ``radius_m`` of the cluster's seed."""
    owner = np.concatenate([np.full(len(p), a) for a, p in enumerate(placed)])
    index = np.concatenate([np.arange(len(p)) for p in placed])
    xy = np.concatenate([p[:, :2] for p in placed]) if owner.size else np.zeros((0, 2))
    if len(xy) == 0:
        return []
    tree = cKDTree(xy)
    used = np.zeros(len(xy), dtype=bool)
    clusters = []
    for i in range(len(xy)):
        if used[i]:
            continue
        near = sorted(tree.query_ball_point(xy[i], radius_m),
                      key=lambda j: float(np.sum((xy[j] - xy[i]) ** 2)))
        members, agents = [], set()
        for j in near:
            if used[j] or int(owner[j]) in agents:
                continue
            members.append(j)
            agents.add(int(owner[j]))
        used[members] = True
        if len(members) >= 2:
            clusters.append([(int(owner[j]), int(index[j])) for j in members])
    return clusters


def _connected_to_ego(clusters: list, n_agents: int, min_shared: int) -> list[int]:
    """Agents (other than the ego, 0) linked to the ego through a chain of agents that share at
    least ``min_shared`` objects pairwise: only those are fixed by the pose graph (agents tied
    only to each other could move together freely)."""
    shared = np.zeros((n_agents, n_agents), dtype=np.int64)
    for cl in clusters:
        members = sorted({a for a, _ in cl})
        for i, a in enumerate(members):
            for b in members[i + 1:]:
                shared[a, b] += 1
                shared[b, a] += 1
    linked = shared >= min_shared
    reached = {0}
    frontier = [0]
    while frontier:
        a = frontier.pop()
        for b in np.flatnonzero(linked[a]).tolist():
            if b not in reached:
                reached.add(b)
                frontier.append(b)
    return sorted(reached - {0})


def coalign_refine(boxes: Sequence[ArrayLike], T_ego_from_agent: Sequence[ArrayLike], *,
                   config: CoAlignConfig | None = None) -> CoAlignResult:
    """Refine reported agent poses with an agent-object pose graph.

    Args:
        boxes: per agent, its ``(N_a, 7)`` boxes in its own frame; agent 0 is the ego.
        T_ego_from_agent: per agent, its reported ``(3, 3)`` pose in the ego frame (agent 0:
            the identity); the starting point of the solve.
        config: :class:`CoAlignConfig`.

    Returns:
        :class:`CoAlignResult`; agents with too few associations keep their reported pose.
    """
    cfg = config if config is not None else CoAlignConfig()
    if len(boxes) != len(T_ego_from_agent) or len(boxes) == 0:
        raise ValueError(f"boxes, T_ego_from_agent: expected one entry per agent (>= 1), got "
                         f"{len(boxes)} and {len(T_ego_from_agent)}")
    B = [as_boxes(b, f"boxes[{a}]") for a, b in enumerate(boxes)]
    poses = [SE2.from_matrix(T) for T in T_ego_from_agent]
    if not np.allclose(poses[0].as_matrix(), np.eye(3), atol=1e-9):
        raise ValueError(f"T_ego_from_agent[0]: expected the identity (the ego), got "
                         f"{poses[0].as_matrix().tolist()}")
    start = [se2_matrix(p.x, p.y, p.yaw) for p in poses]
    placed = [transform_boxes(T, b) for T, b in zip(start, B, strict=True)]
    clusters = _associate(placed, cfg.association_radius_m)
    n_agents = len(B)
    n_assoc = np.zeros(n_agents, dtype=np.int64)
    for cl in clusters:
        for a, _ in cl:
            n_assoc[a] += 1
    free = _connected_to_ego(clusters, n_agents, cfg.min_associations)
    if not free:
        return CoAlignResult(start, np.zeros(n_agents, dtype=bool), n_assoc, 0.0)
    free_set = set(free)
    clusters = [cl for cl in clusters if sum(a == 0 or a in free_set for a, _ in cl) >= 2]
    if not clusters:
        return CoAlignResult(start, np.zeros(n_agents, dtype=bool), n_assoc, 0.0)
    obs = [(c, a, i) for c, cl in enumerate(clusters) for a, i in cl if a == 0 or a in free_set]
    slot = {a: k for k, a in enumerate(free)}
    n_obj = len(clusters)
    agent_of = np.array([a for _, a, _ in obs])
    obj_of = np.array([c for c, _, _ in obs])
    local = np.stack([B[a][i] for _, a, i in obs])
    x0_agents = np.array([[poses[a].x, poses[a].y, poses[a].yaw] for a in free])
    x0_obj = np.zeros((n_obj, 3))
    for c, cl in enumerate(clusters):
        pts = np.stack([placed[a][i] for a, i in cl])
        x0_obj[c, :2] = pts[:, :2].mean(axis=0)
        x0_obj[c, 2] = pts[0, 6]
    sig_p, sig_h = cfg.position_sigma_m, np.radians(cfg.heading_sigma_deg)

    def residuals(x: NDArray[np.float64]) -> NDArray[np.float64]:
        agents = np.zeros((n_agents, 3))
        agents[free] = x[: 3 * len(free)].reshape(-1, 3)
        objs = x[3 * len(free):].reshape(-1, 3)
        pa = agents[agent_of]
        c, s = np.cos(pa[:, 2]), np.sin(pa[:, 2])
        gx = c * local[:, 0] - s * local[:, 1] + pa[:, 0]
        gy = s * local[:, 0] + c * local[:, 1] + pa[:, 1]
        o = objs[obj_of]
        dyaw = local[:, 6] + pa[:, 2] - o[:, 2]
        return np.concatenate([(gx - o[:, 0]) / sig_p, (gy - o[:, 1]) / sig_p,
                               np.sin(2.0 * dyaw) / (2.0 * sig_h)])

    x0 = np.concatenate([x0_agents.reshape(-1), x0_obj.reshape(-1)])
    sol = least_squares(residuals, x0, loss="huber", f_scale=cfg.huber_scale,
                        max_nfev=cfg.max_iterations * len(x0), method="trf")
    out = list(start)
    refined = np.zeros(n_agents, dtype=bool)
    for a in free:
        px, py, pyaw = sol.x[3 * slot[a]: 3 * slot[a] + 3]
        out[a] = se2_matrix(float(px), float(py), float(pyaw))
        refined[a] = True
    return CoAlignResult(out, refined, n_assoc, float(sol.cost))
