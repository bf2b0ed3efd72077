"""TUM trajectories (freealign.streams.tum): hand-computed rows, round trips, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.geometry import se2_matrix
from freealign.streams.tum import read_tum, se2_from_tum_row, tum_row, write_tum


def test_row_of_a_planar_pose_by_hand():
    row = tum_row(12.5, se2_matrix(3.0, -4.0, np.pi / 2))
    # rotation about z by 90 deg: q = (0, 0, sin 45, cos 45)
    np.testing.assert_allclose(row, [12.5, 3.0, -4.0, 0.0, 0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)],
                               atol=1e-12)


def test_half_turn_and_general_rotation_quaternions():
    np.testing.assert_allclose(tum_row(0.0, se2_matrix(0, 0, np.pi))[4:], [0, 0, 1, 0],
                               atol=1e-12)
    # 90 deg about x: q = (sin 45, 0, 0, cos 45)
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    np.testing.assert_allclose(tum_row(0.0, T)[4:], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)],
                               atol=1e-12)


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    poses = [se2_matrix(*rng.uniform(-50, 50, 2), rng.uniform(-np.pi, np.pi)) for _ in range(6)]
    stamps = 1_700_000_000.0 + 0.1 * np.arange(6)
    path = write_tum(tmp_path / "t.tum", stamps, poses, comment="a link\nsecond line")
    lines = path.read_text().splitlines()
    assert lines[:2] == ["# a link", "# second line"] and len(lines) == 8
    assert all(len(line.split()) == 8 for line in lines[2:])
    t, T = read_tum(path)
    np.testing.assert_allclose(t, stamps, atol=1e-9)
    assert T.shape == (6, 4, 4)
    for k, P in enumerate(poses):
        np.testing.assert_allclose(T[k][:2, :2], P[:2, :2], atol=1e-8)
        np.testing.assert_allclose(T[k][:2, 3], P[:2, 2], atol=1e-7)
        assert T[k][2, 3] == 0.0
        row = np.concatenate([[t[k]], T[k][:3, 3], tum_row(0, T[k])[4:]])
        np.testing.assert_allclose(se2_from_tum_row(row), P, atol=1e-7)


def test_empty_trajectory(tmp_path):
    path = write_tum(tmp_path / "e.tum", [], [])
    assert path.read_text() == ""
    t, T = read_tum(path)
    assert t.shape == (0,) and T.shape == (0, 4, 4)


@pytest.mark.parametrize(("text", "match"), [
    ("1 2 3\n", "expected 8 numbers"),
    ("1 2 3 4 5 6 7 x\n", "expected 8 numbers"),
    ("1 0 0 0 0 0 0 2\n", "norm 2"),
    ("1 0 0 nan 0 0 0 1\n", "finite"),
])
def test_bad_lines_name_the_line(tmp_path, text, match):
    path = tmp_path / "bad.tum"
    path.write_text("# header\n" + text)
    with pytest.raises(ValueError, match=f"bad.tum:2: .*{match}"):
        read_tum(path)


def test_bad_input_to_the_writer(tmp_path):
    with pytest.raises(ValueError, match="timestamps_s"):
        write_tum(tmp_path / "x.tum", [0.0, 1.0], [np.eye(3)])
    with pytest.raises(ValueError, match=r"transforms\[0\]"):
        write_tum(tmp_path / "x.tum", [0.0], [np.diag([2.0, 1.0, 1.0])])
    with pytest.raises(ValueError, match="transform"):
        tum_row(0.0, np.eye(2))
    with pytest.raises(ValueError, match="timestamp_s"):
        tum_row(float("inf"), np.eye(3))
    with pytest.raises(ValueError, match="file not found"):
        read_tum(tmp_path / "missing.tum")
