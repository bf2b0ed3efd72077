"""freealign.gnn.train and ``freealign train``: a tiny run end to end on simulated pairs,
deterministic for a seed, writing weights that load_pretrained() reads back; the calibration
helpers on planted numbers."""

from __future__ import annotations

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from freealign._weights import load_state
from freealign.align import AlignConfig
from freealign.cli.main import main
from freealign.gnn import load_pretrained
from freealign.gnn.calibrate import calibrate_threshold, downstream
from freealign.gnn.data import augment, sim_training_pairs
from freealign.gnn.train import TrainConfig, train

TINY = TrainConfig(presets=("opv2v",), sim_frames=12, epochs=1, batch_size=8,
                   max_validation_pairs=10, keep_choices=(0.99,), seed=3)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("gnn") / "tiny.npz"
    record = train(out, config=TINY, checkpoint_dir=out.parent / "ckpt", command="test",
                   progress=False)
    return out, record


def test_tiny_training_writes_a_loadable_record(trained):
    out, record = trained
    assert out.is_file() and out.with_suffix(".json").is_file()
    on_disk = json.loads(out.with_suffix(".json").read_text())
    assert on_disk == json.loads(json.dumps(record))
    assert record["training"]["seed"] == 3 and record["training"]["command"] == "test"
    assert record["training"]["data"]["sim"]["train_seeds"] == [3]
    assert record["training"]["data"]["sim"]["validation_seeds"] == [103]
    val = record["validation"]
    assert len(val["history"]) == 1 and val["best_epoch"] == 1
    assert 0.0 <= val["chosen"]["recall"] <= 1.0
    assert (out.parent / "ckpt" / "epoch_001.pt").is_file()
    test = load_pretrained(out)
    assert test.threshold == pytest.approx(record["threshold"])
    assert test.record["architecture"] == record["architecture"]


def test_training_is_deterministic(trained, tmp_path):
    out, record = trained
    again = train(tmp_path / "again.npz", config=TINY, command="test", progress=False)
    first = load_state(out)
    second = load_state(tmp_path / "again.npz")
    assert first.keys() == second.keys()
    for k in first:
        assert first[k].dtype == np.float32
        np.testing.assert_array_equal(first[k], second[k], err_msg=k)
    assert again["threshold"] == record["threshold"]


def test_cli_train(tmp_path, capsys):
    out = tmp_path / "cli.npz"
    code = main(["train", "--out", str(out), "--preset", "dair", "--sim-frames", "10",
                 "--epochs", "1", "--seed", "1", "--no-progress"])
    printed = capsys.readouterr().out
    assert code == 0, printed
    assert out.is_file() and "with_gnn" in printed
    assert json.loads(out.with_suffix(".json").read_text())["training"]["seed"] == 1
    assert main(["train", "--out", str(out), "--preset", "--epochs", "1"]) == 2  # no data


def test_calibration_and_downstream():
    assert calibrate_threshold(np.arange(101.0), 0.9) == pytest.approx(90.0)
    with pytest.raises(ValueError, match="keep"):
        calibrate_threshold(np.ones(3), 0.0)
    with pytest.raises(ValueError, match="at least one positive"):
        calibrate_threshold(np.zeros(0), 0.5)
    pairs = sim_training_pairs(["v2xsim"], 4, seed=5)
    assert pairs and all(p.n_common >= 3 for p in pairs)
    noisy = augment(pairs[0], 0, max_centre_noise_m=0.1)
    np.testing.assert_array_equal(noisy.matches, pairs[0].matches)
    shift = np.linalg.norm(noisy.ego.centres - pairs[0].ego.centres, axis=1)
    assert 0 < shift.max() < 1.0
    result = downstream(pairs, AlignConfig(), None)
    assert result.n_pairs == len(pairs) == result.n_solvable
    assert result.n_correct + result.n_false_accepts <= result.n_pairs
    assert result.n_correct >= 0.5 * len(pairs)  # the aligner recalls most simulated pairs
