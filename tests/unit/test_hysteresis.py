"""hal.sim.hysteresis: play and Prandtl-Ishlinskii properties (return-point memory, rate
independence, monotone branches, wiping-out) and the tendon channel's load laws and drift."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hal.sim.hysteresis import (
    PrandtlIshlinskii,
    TendonHysteresis,
    TendonHysteresisParams,
    play,
)
from hal.sim.twin import TwinParams


def make_pi(n_channels: int = 1) -> PrandtlIshlinskii:
    pi = PrandtlIshlinskii([0.1, 0.3, 0.6, 1.0], [0.4, 0.3, 0.2, 0.1], n_channels, p0=0.2)
    pi.reset(0.0)
    return pi


def polyline(vertices: list[float], per_segment: int) -> np.ndarray:
    """Piecewise-linear path through the vertices, ``per_segment`` samples per segment."""
    out = [vertices[0]]
    for a, b in zip(vertices[:-1], vertices[1:]):
        out.extend(np.linspace(a, b, per_segment + 1)[1:])
    return np.array(out)


def test_play_operator_basics() -> None:
    assert float(play(0.5, 0.0, 0.2)) == pytest.approx(0.3)       # pushed from below
    assert float(play(0.1, 0.3, 0.2)) == pytest.approx(0.3)       # inside the dead band
    assert float(play(-0.5, 0.3, 0.2)) == pytest.approx(-0.3)     # pushed from above
    np.testing.assert_allclose(play([1.0, -1.0], [0.0, 0.0], [0.5, 0.25]), [0.5, -0.75])


def test_return_point_memory_minor_loop_closes_on_the_same_branch() -> None:
    pi = make_pi()
    for x in polyline([0.0, 4.0, 1.5], 40):          # major ascent, then descend to 1.5
        y_at_reversal = pi.update(x)
    state = pi.state()
    for x in polyline([1.5, 3.0, 1.5], 30):           # minor loop inside (1.5, 4)
        y_back = pi.update(x)
    assert y_back == pytest.approx(y_at_reversal, abs=1e-12)
    np.testing.assert_allclose(pi.state(), state, atol=1e-12)
    # continuing the descent follows the branch as if the minor loop never happened
    after = pi.run(np.linspace(1.5, -2.0, 50))
    ref = make_pi()
    ref.run(polyline([0.0, 4.0, 1.5], 40))
    np.testing.assert_allclose(after, ref.run(np.linspace(1.5, -2.0, 50)), atol=1e-12)


def test_rate_independence_resampled_path_gives_the_same_outputs() -> None:
    vertices = [0.0, 3.0, -1.0, 2.0, 0.5, 1.5, -2.5]
    coarse, fine = 4, 36                                 # fine = 9 x coarse
    a = make_pi().run(polyline(vertices, coarse))
    b = make_pi().run(polyline(vertices, fine))
    np.testing.assert_allclose(a, b[::fine // coarse], atol=1e-12)
    # only the turning points matter: sampling just the vertices gives the vertex outputs
    c = make_pi().run(np.array(vertices))
    np.testing.assert_allclose(c, b[::fine], atol=1e-12)


def test_branches_are_monotone() -> None:
    pi = make_pi()
    pi.run(polyline([0.0, 2.0, -1.0, 1.0], 20))          # arbitrary history
    up = pi.run(np.linspace(1.0, 5.0, 200))
    down = pi.run(np.linspace(5.0, -5.0, 401))
    assert np.all(np.diff(up) >= -1e-15)
    assert np.all(np.diff(down) <= 1e-15)
    # the loop has positive width: descending branch above the ascending one at the same input
    up2 = pi.run(np.linspace(-5.0, 5.0, 401))
    assert np.all(down[::-1][1:-1] >= up2[1:-1] - 1e-12)
    assert float(np.max(down[::-1] - up2)) > 0.1


def test_wiping_out_a_larger_extremum_erases_earlier_minor_loops() -> None:
    history_a = polyline([0.0, 4.0, 1.0, 3.0, 2.0], 25)
    history_b = polyline([0.0, 2.0], 25)
    pa, pb = make_pi(), make_pi()
    pa.run(history_a)
    pb.run(history_b)
    assert not np.allclose(pa.state(), pb.state())        # different memories so far
    tail = polyline([2.0, 5.0, -3.0, 1.0], 60)            # 5 exceeds every earlier maximum
    ya, yb = pa.run(tail), pb.run(tail)
    wiped = int(np.argmax(tail >= 4.0))                   # first sample past the old maximum 4
    assert not np.allclose(ya[:wiped], yb[:wiped])        # memory of A's loops still shows
    np.testing.assert_allclose(ya[wiped:], yb[wiped:], atol=1e-12)
    np.testing.assert_allclose(pa.state(), pb.state(), atol=1e-12)


def test_vectorised_channels_are_independent() -> None:
    pi = make_pi(3)
    xs = np.stack([polyline([0, 2, -1], 10), polyline([0, -3, 1], 10), np.zeros(21)], axis=1)
    out = pi.run(xs)
    for ch in range(3):
        np.testing.assert_allclose(out[:, ch], make_pi().run(xs[:, ch]), atol=1e-12)
    assert np.all(out[:, 2] == 0.0)


def test_state_roundtrip_and_validation() -> None:
    pi = make_pi(2)
    pi.run(np.array([[1.0, -1.0], [0.2, 0.3]]))
    s = pi.state()
    y1 = pi.update([2.0, 2.0])
    pi.set_state(s)
    assert np.array_equal(pi.update([2.0, 2.0]), y1)
    with pytest.raises(ValueError):
        pi.set_state(np.zeros((3, 4)))
    with pytest.raises(ValueError):
        PrandtlIshlinskii([0.1, -0.2], [0.5, 0.5])
    with pytest.raises(ValueError):
        PrandtlIshlinskii([0.1, 0.2], [0.5, -0.5])


# ------------------------------------------------------------------------------------------
# Tendon channel (parameters from config/twin.toml)
# ------------------------------------------------------------------------------------------

TENDON = TwinParams.from_toml().tendon


def test_tendon_load_laws_follow_the_table_trends() -> None:
    assert TENDON.play_width(100.0) > TENDON.play_width(50.0) > TENDON.play_width(0.0) > 0.0
    assert TENDON.stroke_gain(0.0) > TENDON.stroke_gain(50.0) > TENDON.stroke_gain(100.0) > 0.0
    assert TENDON.drift_limit(100.0) > TENDON.drift_limit(50.0) > TENDON.drift_limit(0.0) > 0.0


def test_tendon_drift_is_bounded_and_driven_by_motion() -> None:
    th = TendonHysteresis(TENDON, 2, drift_direction=[1.0, -1.0])
    for _ in range(5):                                   # standing still: nothing drifts
        out = th.update([0.0, 0.0], 10.0)
    np.testing.assert_allclose(out, 0.0, atol=1e-15)
    path = polyline([0.0, 7.0, -7.0, 0.0] * 20, 20)      # 20 full-range cycles
    for x in path:
        th.update([x, x], 0.05)
    z = th.state()["drift"]
    bound = TENDON.drift_limit(0.0)
    assert 0.5 * bound < z[0] <= bound and -bound <= z[1] < -0.5 * bound
    for _ in range(100):                                 # slow recovery at rest
        th.update([0.0, 0.0], 60.0)
    assert np.all(np.abs(th.state()["drift"]) < 1e-3 * bound)


def test_tendon_channel_is_rate_independent_without_recovery() -> None:
    params = dataclasses.replace(TENDON, drift_recovery_s=0.0)
    vertices = [0.0, 6.0, -4.0, 3.0, -7.0, 0.0]
    a = TendonHysteresis(params, 1)
    b = TendonHysteresis(params, 1)
    ya = [float(a.update([x], 0.1, 50.0)[0]) for x in polyline(vertices, 5)]
    yb = [float(b.update([x], 0.01, 50.0)[0]) for x in polyline(vertices, 50)]
    np.testing.assert_allclose(ya, yb[::10], atol=1e-12)


def test_tendon_params_validation() -> None:
    with pytest.raises(ValueError):
        dataclasses.replace(TENDON, weights=(1.0,))
    with pytest.raises(ValueError):
        dataclasses.replace(TENDON, drift_travel_mm=0.0)
    assert isinstance(TENDON, TendonHysteresisParams)
