"""Fuzz: random, adversarial and malformed inputs to align() / align_temporal() give a result or
a ValueError, never another exception; and the documented worst-case time bound.

The time bound (README, "Time bound"; no other test times its calls, typical timings are
``benchmarks/speed.py``'s):

* :data:`BOUND_SMALL_S` per ``align`` call with at most :data:`SMALL_MAX_BOXES` boxes per side.
  Measured on the 2-core development machine (OMP_NUM_THREADS=1), the slowest inputs these tests
  draw (boxes stacked within 0.05-0.3 m of one point: every edge agrees with every other) take
  about 0.1 s at 48 boxes and 0.25 s at 64; random layouts 5-10 ms. 2 s is 20 times the worst,
  room for a busy shared machine without hiding a change in complexity.
* :data:`BOUND_MAX_BOXES_S` per call at ``max_boxes`` = 512 boxes per side: the README's worst
  case is 0.48-1.3 s (a self-similar parking-lot grid seen by both agents); 10 s is ~8 times
  that.
* ``align_temporal`` over ``L`` buffered frames: ``L`` times the per-call bound.

A hang is caught by an interval timer (SIGALRM) at twice the bound in-process, and, for the
512-box inputs, whose numpy calls can run for many seconds without returning to Python, by
running the call in a child process whose ``faulthandler`` watchdog kills it at the bound.
"""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays

from freealign import AlignConfig, AlignResult, TemporalResult, align, align_temporal
from freealign.evaluation.planted import make_layout, make_pair
from freealign.geometry import se2_matrix

SMALL_MAX_BOXES = 48
BOUND_SMALL_S = 2.0
BOUND_MAX_BOXES_S = 10.0
FUZZ = settings(max_examples=40, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.fixture(scope="module", autouse=True)
def _compiled_kernels():
    """The bounds time the search, not numba compiling it: a machine's first run compiles the
    kernels (about 35 s) into the on-disk cache that the timed calls, and their child
    processes, then load."""
    pair = make_pair(12, 6, 6, 0.05, 0)
    align(pair.ego_boxes, pair.collab_boxes)
    align_temporal([pair.ego_boxes, pair.ego_boxes], pair.collab_boxes, [np.eye(3), np.eye(3)],
                   period_s=0.1)


class _Hang(Exception):
    """Raised by the interval timer: the call ran past twice its bound."""


@contextlib.contextmanager
def _time_limit(seconds: float):
    """Interrupt the block (SIGALRM, main thread) after ``seconds``; restore the old handler."""
    def _raise(signum, frame):
        raise _Hang(f"still running after {seconds:.1f} s")

    old = signal.signal(signal.SIGALRM, _raise)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, old)


def _bounded(call, bound_s: float):
    """``call()``'s result, or None for a ValueError; fails on any other exception, a hang,
    or a wall time above ``bound_s``."""
    start = time.perf_counter()
    try:
        with _time_limit(2.0 * bound_s):
            out = call()
    except ValueError:
        out = None
    elapsed = time.perf_counter() - start
    assert elapsed <= bound_s, f"took {elapsed:.2f} s, bound {bound_s} s"
    return out


def _check_result(res) -> None:
    assert isinstance(res, AlignResult | TemporalResult)
    assert res.transform.shape == (3, 3) and np.all(np.isfinite(res.transform))
    if not res.success:
        np.testing.assert_array_equal(res.transform, np.eye(3))


def _outcome(call):
    """``call()``'s result, checked, or None for a ValueError (any other exception fails)."""
    try:
        res = call()
    except ValueError:
        return None
    _check_result(res)
    return res


# ---------------------------------------------------------------------------------------------
# strategies

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)
SHAPES = array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=9)
GARBAGE = st.one_of(
    st.none(), st.booleans(), st.integers(), FLOATS, st.text(max_size=4),
    st.complex_numbers(allow_nan=True, allow_infinity=True),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
    st.lists(st.one_of(FLOATS, st.integers(), st.text(max_size=2), st.none()), max_size=8),
    st.lists(st.lists(FLOATS, max_size=8), max_size=6),  # ragged rows
    arrays(np.float64, SHAPES, elements=FLOATS),
    arrays(np.int64, SHAPES),
    arrays(np.bool_, SHAPES),
    arrays(np.complex128, SHAPES),
    arrays(np.float32, st.tuples(st.integers(0, 9), st.just(7)),
           elements=st.floats(-1e3, 1e3, width=32)),
)
LAYOUTS = ("random", "cluster", "line", "grid", "duplicates")


@st.composite
def boxes(draw, max_n: int = SMALL_MAX_BOXES):
    """Valid ``(n, 7)`` boxes in one of :data:`LAYOUTS`, the hard ones for the search."""
    n = draw(st.integers(0, max_n))
    kind = draw(st.sampled_from(LAYOUTS))
    seed = draw(st.integers(0, 2**32 - 1))
    gen = np.random.default_rng(seed)
    out = np.tile([0.0, 0.0, 0.75, 4.5, 1.9, 1.5, 0.0], (n, 1))
    if kind == "random":
        out[:, :2] = gen.uniform(-60.0, 60.0, size=(n, 2))
    elif kind == "cluster":
        out[:, :2] = gen.normal(0.0, draw(st.sampled_from([0.0, 0.05, 0.3, 1.0])), size=(n, 2))
    elif kind == "line":
        out[:, 0] = np.arange(n) * draw(st.sampled_from([0.5, 2.6, 5.5]))
    elif kind == "grid":
        side = max(1, int(np.ceil(np.sqrt(n))))
        out[:, 0] = (np.arange(n) // side) * 5.5
        out[:, 1] = (np.arange(n) % side) * 2.6
        out[:, 6] = np.where(gen.random(n) < 0.5, 0.0, np.pi)
    else:
        out[:, :2] = np.repeat(gen.uniform(-30.0, 30.0, size=(max(1, n // 3 + 1), 2)), 3,
                               axis=0)[:n]
    out[:, 3:6] *= gen.uniform(0.5, 2.0, size=(n, 3)) if draw(st.booleans()) else 1.0
    out[:, 6] += gen.uniform(-np.pi, np.pi, size=n) if draw(st.booleans()) else 0.0
    out[:, :2] += gen.normal(0.0, draw(st.sampled_from([0.0, 0.1])), size=(n, 2))
    return out


def _labels(n_max: int):
    return st.one_of(st.none(), st.lists(st.integers(1, 3), min_size=n_max, max_size=n_max))


POSES = st.builds(se2_matrix, st.floats(-200.0, 200.0), st.floats(-200.0, 200.0),
                  st.floats(-4.0, 4.0))
CONFIGS = st.one_of(st.none(), st.builds(AlignConfig, prior_gate_m=st.sampled_from([2.0, 5.0])),
                    st.builds(AlignConfig, centre_noise_m=st.sampled_from([0.05, 0.3]),
                              fit_method=st.sampled_from(["ransac", "lmeds"])),
                    st.builds(AlignConfig, heading_tolerance_deg=st.none(),
                              max_size_ratio=st.none()))


SANE = st.floats(min_value=-200.0, max_value=200.0, allow_nan=False, width=64)


def _any_boxes(n_max: int):
    """Valid boxes of any size (0.1-20 m long), anywhere within 200 m, any yaw."""
    row = st.tuples(SANE, SANE, SANE, st.floats(0.1, 20.0), st.floats(0.1, 5.0),
                    st.floats(0.1, 5.0), st.floats(-10.0, 10.0))
    return st.lists(row, min_size=0, max_size=n_max).map(
        lambda rows: np.array(rows, dtype=np.float64).reshape(-1, 7))


# ---------------------------------------------------------------------------------------------
# align(): a result or a ValueError


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arrays(np.float64, st.tuples(st.integers(0, 12), st.integers(0, 9)), elements=FLOATS),
       arrays(np.float64, st.tuples(st.integers(0, 12), st.integers(0, 9)), elements=FLOATS))
def test_malformed_arrays_give_a_result_or_value_error(ego, collab):
    _outcome(lambda: align(ego, collab))


@FUZZ
@given(st.one_of(GARBAGE, boxes()), st.one_of(GARBAGE, boxes()),
       st.one_of(st.none(), GARBAGE), st.one_of(st.none(), GARBAGE),
       st.one_of(st.none(), GARBAGE, POSES), st.one_of(st.none(), GARBAGE))
def test_garbage_in_any_argument_gives_a_result_or_a_value_error(ego, collab, labels, scores,
                                                                 prior, config):
    _outcome(lambda: align(ego, collab, ego_labels=labels, collab_scores=scores, prior=prior,
                           config=config))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_any_boxes(25), _any_boxes(25),
       st.one_of(st.none(), st.lists(st.integers(-3, 3), min_size=0, max_size=25)))
def test_random_valid_boxes_give_a_result(ego, collab, labels):
    ego_labels = None if labels is None else np.resize(np.array(labels or [0]), len(ego))
    assert _outcome(lambda: align(ego, collab, ego_labels=ego_labels)) is not None, (
        "valid boxes must not raise")


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_any_boxes(12), st.integers(0, 3))
def test_duplicated_and_degenerate_layouts_give_a_result(boxes, copies):
    """Identical boxes, all on one point or one line: ties and degenerate fits."""
    stacked = np.concatenate([boxes] * (copies + 1)) if len(boxes) else boxes
    line = stacked.copy()
    line[:, 1] = 0.0
    for layout in (stacked, line):
        assert _outcome(lambda layout=layout: align(layout, layout)) is not None


@FUZZ
@given(boxes(), st.sampled_from(["same", "mirror", "shifted"]), POSES)
def test_a_layout_against_itself_accepts_only_a_rigid_map(layout, variant, T):
    """Self-similar and mirrored copies: whatever is accepted must be a rigid motion that maps
    a majority of the matched boxes onto each other."""
    other = layout.copy()
    if variant == "mirror":
        other[:, 1] *= -1.0
        other[:, 6] *= -1.0
    elif variant == "shifted" and len(other):
        other[:, :2] = other[:, :2] @ T[:2, :2].T + T[:2, 2]
        other[:, 6] += np.arctan2(T[1, 0], T[0, 0])
    res = _outcome(lambda: align(layout, other))
    assert res is not None, "valid boxes must not raise"
    if res.success:
        R, t = res.transform[:2, :2], res.transform[:2, 2]
        np.testing.assert_allclose(R @ R.T, np.eye(2), atol=1e-9)
        assert np.linalg.det(R) > 0
        u, v = res.matches[:, 0], res.matches[:, 1]
        residual_m = np.linalg.norm(layout[u, :2] - (other[v, :2] @ R.T + t), axis=1)
        assert np.mean(residual_m <= 1.0) > 0.5, residual_m


_TRIPLED = [(25.93597517, -22.86049376), (3.66725907, -3.28796624), (22.42707916, -19.52063424),
            (14.20546165, 11.80911682), (9.72653586, 25.47789254), (15.4779124, 9.1877625),
            (29.3475223, -21.4123552), (-22.87886037, 17.3450114), (-12.88713154, 13.74022953),
            (-12.21606375, -23.90931533)]


def test_a_tripled_layout_against_its_mirror_accepts_no_reflection():
    """Found by the fuzz test above: with every copy searched, the mirror image was accepted
    at the 0.4 m level with 4 matches, 2 of them 1.8 m off, because the decoy (the layout
    itself) paired each place once and counted the other copies against itself. Each object
    counts once now (``AlignConfig.duplicate_fraction``)."""
    centres = np.array([c for c in _TRIPLED for _ in range(3)] + [(26.2208797, 29.67296201)])
    layout = np.tile([0.0, 0.0, 0.75, 4.5, 1.9, 1.5, 0.0], (len(centres), 1))
    layout[:, :2] = centres
    other = layout.copy()
    other[:, 1] *= -1.0
    res = align(layout, other)
    if res.success:
        R, t = res.transform[:2, :2], res.transform[:2, 2]
        u, v = res.matches[:, 0], res.matches[:, 1]
        residual_m = np.linalg.norm(layout[u, :2] - (other[v, :2] @ R.T + t), axis=1)
        assert np.mean(residual_m <= 1.0) > 0.5, residual_m


def test_far_or_huge_boxes_are_rejected_with_a_message():
    box = np.array([[0.0, 0.0, 0.0, 4.5, 1.9, 1.5, 0.0]] * 3)
    far = box.copy()
    far[0, 0] = 1e300
    with pytest.raises(ValueError, match="centres within"):
        align(far, box)
    huge = box.copy()
    huge[1, 3] = 1e5
    with pytest.raises(ValueError, match="positive sizes"):
        align(box, huge)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_any_boxes(10), min_size=1, max_size=4), _any_boxes(10))
def test_temporal_search_on_valid_boxes_gives_a_result(history, collab):
    odometry = [np.eye(3)] * len(history)
    res = _outcome(lambda: align_temporal(history, collab, odometry))
    assert res is not None, "valid boxes must not raise"
    assert (res.lag >= 0) == res.success


@pytest.mark.parametrize("argument, value", [
    ("ego_history", None), ("ego_history", 3), ("ego_odometry", None), ("ego_odometry", 1.5),
    ("ego_labels_history", 3), ("period_s", None), ("period_s", "x")])
def test_temporal_non_sequence_arguments_raise_value_error(argument, value):
    kwargs = {"ego_history": [np.zeros((0, 7))], "collab_boxes": np.zeros((0, 7)),
              "ego_odometry": [np.eye(3)], argument: value}
    with pytest.raises(ValueError):
        align_temporal(**kwargs)


# ---------------------------------------------------------------------------------------------
# the documented time bound: align() up to SMALL_MAX_BOXES


@FUZZ
@given(boxes(), boxes(), _labels(SMALL_MAX_BOXES), st.one_of(st.none(), POSES), CONFIGS)
def test_hard_layouts_stay_within_the_time_bound(ego, collab, labels, prior, config):
    ego_labels = None if labels is None else np.array(labels[:len(ego)], dtype=np.int64)
    collab_labels = None if labels is None else np.array(labels[:len(collab)], dtype=np.int64)
    res = _bounded(lambda: align(ego, collab, ego_labels=ego_labels, collab_labels=collab_labels,
                                 prior=prior, config=config), BOUND_SMALL_S)
    assert res is not None, "valid boxes must not raise"
    _check_result(res)


def _hard_layout(kind: str, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` car boxes in one of :data:`LAYOUTS`, deterministic for the explicit worst cases."""
    out = np.tile([0.0, 0.0, 0.75, 4.5, 1.9, 1.5, 0.0], (n, 1))
    if kind == "random":
        return make_layout(n, rng, extent_m=80.0)
    if kind == "cluster":
        out[:, :2] = rng.normal(0.0, 0.3, size=(n, 2))
    elif kind == "line":
        out[:, 0] = np.arange(n) * 5.5
    elif kind == "grid":
        out[:, 0], out[:, 1] = (np.arange(n) // 8) * 5.5, (np.arange(n) % 8) * 2.6
    else:
        out[:, :2] = np.repeat(rng.uniform(-30.0, 30.0, size=(n // 3 + 1, 2)), 3, axis=0)[:n]
    return out


@pytest.mark.parametrize("kind, gate_m", [
    (kind, gate_m) for kind in LAYOUTS for gate_m in (None, 5.0)])
def test_the_largest_small_inputs_stay_within_the_time_bound(kind, gate_m):
    """Each hard layout at :data:`SMALL_MAX_BOXES` against a noisy copy of itself, with and
    without the prior-gated search (the prior is the truth, the identity)."""
    rng = np.random.default_rng(1)
    ego = _hard_layout(kind, SMALL_MAX_BOXES, rng)
    collab = ego.copy()
    collab[:, :2] += rng.normal(0.0, 0.05, size=collab[:, :2].shape)
    config = AlignConfig(prior_gate_m=gate_m)
    res = _bounded(lambda: align(ego, collab, prior=np.eye(3), config=config), BOUND_SMALL_S)
    _check_result(res)


# ---------------------------------------------------------------------------------------------
# the documented time bound: align_temporal(), L times the per-call bound


SEQUENCE_GARBAGE = st.lists(GARBAGE, max_size=6)
"""Odometry / history given as a list of anything, non-sequences included."""


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.one_of(st.lists(boxes(24), min_size=1, max_size=5), SEQUENCE_GARBAGE), boxes(24),
       st.one_of(st.sampled_from(["identity", "rigid"]), SEQUENCE_GARBAGE),
       st.integers(-1, 1), st.one_of(st.just(0.1), FLOATS))
def test_temporal_search_stays_within_the_time_bound(history, collab, odometry_kind, extra,
                                                     period_s):
    n = len(history)
    if isinstance(odometry_kind, str) and odometry_kind == "identity":
        odometry = [np.eye(3)] * max(0, n + extra)
    elif isinstance(odometry_kind, str):
        odometry = [np.eye(3)] + [se2_matrix(-3.0 * k, 0.2 * k, 0.05 * k) for k in range(1, n)]
    else:
        odometry = odometry_kind
    res = _bounded(lambda: align_temporal(history, collab, odometry, period_s=period_s),
                   max(1, n) * BOUND_SMALL_S)
    if res is not None:
        _check_result(res)
        assert (res.lag >= 0) == res.success


# ---------------------------------------------------------------------------------------------
# max_boxes: in a child process, killed at the bound


_CHILD = textwrap.dedent("""
    import faulthandler, os, sys, time
    os.environ["OMP_NUM_THREADS"] = "1"
    import numpy as np
    from freealign import align
    ego, collab, bound_s = np.load(sys.argv[1]), np.load(sys.argv[2]), float(sys.argv[3])
    faulthandler.dump_traceback_later(bound_s, exit=True)  # a C watchdog: no GIL needed
    start = time.perf_counter()
    res = align(ego, collab)
    elapsed = time.perf_counter() - start
    faulthandler.cancel_dump_traceback_later()
    print(elapsed, res.success)
""")


def _child_seconds(tmp_path, ego: np.ndarray, collab: np.ndarray, bound_s: float) -> float:
    """Seconds one ``align`` call took in a fresh process, whose watchdog kills it at
    ``bound_s`` after the imports (numpy calls on 512 boxes can run for many seconds without
    returning to Python, so an in-process timer cannot interrupt them)."""
    paths = [tmp_path / "ego.npy", tmp_path / "collab.npy"]
    np.save(paths[0], ego)
    np.save(paths[1], collab)
    try:
        out = subprocess.run([sys.executable, "-c", _CHILD, *map(str, paths), str(bound_s)],
                             capture_output=True, text=True, timeout=bound_s + 60.0,
                             check=False)
    except subprocess.TimeoutExpired:  # the imports alone hung: the watchdog never started
        pytest.fail(f"align() child on {len(ego)} boxes did not finish in {bound_s + 60} s")
    if out.returncode != 0:
        pytest.fail(f"align() on {len(ego)} boxes killed at the {bound_s} s bound or failed "
                    f"(exit {out.returncode}):\n{out.stderr[-2000:]}")
    return float(out.stdout.split()[0])


def _parking_grid(rng: np.random.Generator) -> np.ndarray:
    """512 cars in 16 rows x 32 slots (2.6 m x 5.5 m), nose in or out: the most self-similar
    layout (as ``benchmarks/speed.py --worst-case``)."""
    rows, cols = np.divmod(np.arange(512), 32)
    out = np.tile([0.0, 0.0, 0.75, 4.5, 1.9, 1.5, 0.0], (512, 1))
    out[:, 0], out[:, 1] = rows * 5.5, cols * 2.6
    out[:, 6] = np.where(rng.random(512) < 0.5, np.pi / 2, -np.pi / 2)
    return out


@pytest.mark.parametrize("layout", ["unrelated_random", "parking_grid"])
def test_max_boxes_inputs_stay_within_the_bound(tmp_path, layout):
    rng = np.random.default_rng(0)
    if layout == "unrelated_random":
        ego, collab = make_layout(512, rng, extent_m=250.0), make_layout(512, rng, extent_m=250.0)
    else:
        ego = _parking_grid(rng)
        collab = ego.copy()
        collab[:, :2] += rng.normal(0.0, 0.1, size=(512, 2))
    assert _child_seconds(tmp_path, ego, collab, BOUND_MAX_BOXES_S) <= BOUND_MAX_BOXES_S


def test_max_boxes_stacked_on_one_point_stays_within_the_bound(tmp_path):
    rng = np.random.default_rng(0)
    stacked = np.tile([0.0, 0.0, 0.75, 4.5, 1.9, 1.5, 0.0], (512, 1))
    stacked[:, :2] += rng.normal(0.0, 0.05, size=(512, 2))
    assert _child_seconds(tmp_path, stacked, stacked, BOUND_MAX_BOXES_S) <= BOUND_MAX_BOXES_S
