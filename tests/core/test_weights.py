"""``freealign._weights``: ``.npz`` weights written and read back by numpy alone, never
unpickled; the shipped weights in that format."""

from __future__ import annotations

import numpy as np
import pytest

from freealign._weights import load_state, save_state
from freealign.baselines.pcagm import weights_path as pcagm_weights
from freealign.gnn import weights_path as gnn_weights


def test_round_trip_keeps_names_dtypes_and_values(tmp_path):
    state = {"layers.0.weight": np.arange(12, dtype=np.float32).reshape(3, 4),
             "layers.0.bias": np.array([0.5, -1.0], dtype=np.float32),
             "steps": np.array(7, dtype=np.int64)}
    out = save_state(tmp_path / "sub" / "w.npz", state)
    assert out == tmp_path / "sub" / "w.npz" and out.is_file()
    back = load_state(out)
    assert list(back) == list(state)
    for name, value in state.items():
        assert back[name].dtype == value.dtype and back[name].shape == value.shape
        np.testing.assert_array_equal(back[name], value)


def test_bad_paths_and_files_are_refused(tmp_path):
    with pytest.raises(ValueError, match="expected a .npz file"):
        save_state(tmp_path / "w.pt", {"a": np.zeros(2)})
    with pytest.raises(ValueError, match="expected a numeric array"):
        save_state(tmp_path / "w.npz", {"a": np.array(["x"])})
    with pytest.raises(FileNotFoundError):
        load_state(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip archive at all")
    with pytest.raises(ValueError, match="not an .npz file of weights"):
        load_state(tmp_path / "junk.npz")
    np.save(tmp_path / "single.npy", np.zeros(3))
    with pytest.raises(ValueError, match="a single array"):
        load_state(tmp_path / "single.npy")
    np.savez(tmp_path / "objects.npz", a=np.array([{"x": 1}], dtype=object))
    with pytest.raises(ValueError, match="not an .npz file of plain arrays"):
        load_state(tmp_path / "objects.npz")


@pytest.mark.parametrize(("path", "first"), [(gnn_weights(), "node_encoder.weight"),
                                             (pcagm_weights(), "gnn_layer_0.gconv.a_fc.weight")])
def test_shipped_weights_are_npz_of_float32(path, first):
    assert path.suffix == ".npz" and path.with_suffix(".json").is_file()
    assert not path.with_suffix(".pt").exists()
    state = load_state(path)
    assert next(iter(state)) == first
    assert all(v.dtype == np.float32 and np.isfinite(v).all() for v in state.values())
