"""The live runtime's test helpers: a synthetic drive (a street of 30 objects, 8 of them driving
at 10 m/s, seen by agents driving along it, as the detection messages each agent sends) and a
``freealign node`` process started on loopback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from freealign.evaluation.planted import place_centres
from freealign.geometry import se2_inverse, se2_matrix, transform_boxes
from freealign.live import message as m

PERIOD_S = 0.1
"""The drive's frame period (s)."""


def drive(n_frames: int, agents=("a", "b"), *, offsets_s=None, seed=0):
    """A street of 30 objects (8 of them driving at 10 m/s) seen by agents driving along it:
    per agent its messages (capture times on its clock: frame time plus its offset) and its
    true poses (3, 3)."""
    rng = np.random.default_rng(seed)
    centres = place_centres(30, rng, [-60.0, -15.0], [60.0, 15.0], min_separation_m=4.0)
    world = np.column_stack([centres, np.zeros(30), np.tile([4.5, 1.9, 1.6], (30, 1)),
                             rng.uniform(-np.pi, np.pi, 30)])
    labels = np.zeros(30, dtype=np.int64)
    offsets_s = offsets_s or {}
    out = {}
    for i, agent in enumerate(agents):
        start = se2_matrix(-20.0 + 12.0 * i, 3.0 * (-1) ** i, 0.3 * i)
        poses = [start @ se2_matrix(0.8 * k, 0.0, 0.01 * k) for k in range(n_frames)]
        msgs = []
        for k, G in enumerate(poses):
            now = world.copy()
            now[:8, 0] += 10.0 * np.cos(now[:8, 6]) * k * PERIOD_S
            now[:8, 1] += 10.0 * np.sin(now[:8, 6]) * k * PERIOD_S
            local = transform_boxes(se2_inverse(G), now)
            seen = np.linalg.norm(local[:, :2], axis=1) < 45.0
            boxes = local[seen].copy()
            boxes[:, :2] += rng.normal(0, 0.05, (len(boxes), 2))
            odo = se2_inverse(poses[0]) @ G
            motion = np.eye(3) if k == 0 else se2_inverse(se2_inverse(poses[0]) @ poses[k - 1]) @ odo
            msgs.append(m.DetectionMessage(
                agent=agent, seq=k, capture_time_s=100.0 + k * PERIOD_S + offsets_s.get(agent, 0),
                boxes=boxes, labels=labels[seen], scores=np.full(len(boxes), 0.9),
                motion=motion, odometry_pose=odo))
        out[agent] = (msgs, poses)
    return out


def start_node(agent: str, listen: str, connect: list[str],
               stats: Path | None = None) -> subprocess.Popen:
    """A ``freealign node`` process (this interpreter, these sources) once it says ready.

    Raises:
        AssertionError: it exited or printed something else first (its stderr in the message).
    """
    env = dict(os.environ, OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    cmd = [sys.executable, "-m", "freealign", "node", "--agent", agent, "--listen", listen]
    if connect:
        cmd += ["--connect", *connect]
    if stats is not None:
        cmd += ["--stats", str(stats)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    if "ready" not in proc.stdout.readline():
        proc.kill()
        raise AssertionError(f"freealign node {agent} did not start: {proc.stderr.read()}")
    return proc
