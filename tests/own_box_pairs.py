"""Planted pairs of two vehicles that see each other, each with its own box apart (the tests
of ``freealign.with_own_box`` and of ``freealign align --ego-own-box``)."""

from __future__ import annotations

import numpy as np

from freealign.geometry import se2_inverse, se2_matrix, transform_boxes

OWN = np.array([-0.9, 0.0, -1.0, 4.5, 1.9, 1.5, 0.0])
"""Each vehicle's own box in its frame: its centre 0.9 m behind the sensor."""


def _boxes(centres):
    out = np.zeros((len(centres), 7))
    out[:, :2] = centres
    out[:, 3:6] = (4.4, 1.9, 1.5)
    return out


def vehicles_that_see_each_other(seed: int, n_shared: int):
    """Two vehicles 14 m apart that see each other and ``n_shared`` parked cars, each with
    a few objects of its own; boxes in each vehicle's frame, with its own box apart."""
    rng = np.random.default_rng(seed)
    world = []
    while len(world) < n_shared + 8:
        p = rng.uniform(-40.0, 40.0, 2)
        if np.hypot(*p) > 8.0 and np.hypot(*(p - (14.0, 0.0))) > 8.0 and all(
                np.hypot(*(p - q)) > 6.0 for q in world):
            world.append(p)
    world = _boxes(np.array(world))
    world[:, 6] = rng.uniform(-np.pi, np.pi, len(world))
    P_ego, P_collab = se2_matrix(0.0, 0.0, 0.0), se2_matrix(14.0, 0.0, 0.4)
    # each vehicle's own box, its centre 0.9 m behind its sensor
    own_world = {"ego": transform_boxes(P_ego, OWN[None])[0],
                 "collab": transform_boxes(P_collab, OWN[None])[0]}
    shared, ego_only, collab_only = (world[:n_shared], world[n_shared:n_shared + 4],
                                     world[n_shared + 4:])
    ego_view = np.vstack([shared, ego_only, own_world["collab"][None]])
    collab_view = np.vstack([shared, collab_only, own_world["ego"][None]])
    ego = transform_boxes(se2_inverse(P_ego), ego_view)
    collab = transform_boxes(se2_inverse(P_collab), collab_view)
    for view in (ego, collab):
        view[:, :2] += rng.normal(0.0, 0.05, (len(view), 2))
    return ego, collab, se2_inverse(P_ego) @ P_collab
