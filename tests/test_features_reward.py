"""The paper's state vector on a hand-built section, the reward's breakpoints, sleep model."""

import numpy as np
import pytest

from envs.gym.features import FeatureCarry, count_accel_cycles, state_vector
from envs.gym.reward import reward
from envs.infant.sleep import WindowMaxSleepModel
from envs.maps.route import Junction, Route, SectionInfo, Segment


def test_state_vector_on_hand_built_section():
    # command: accel, brake, accel (1 cycle), brake, neutral, accel (2nd cycle)
    u = np.array([0.5, 0.5, -1.0, -1.0, 0.8, 0.8, -0.6, 0.0, 0.1, 0.9])
    sig = np.array([0, 1, 1, 0, 0, 1, 0, 0, 1, 1])  # three activations
    steer = np.array([0.0, 0.1, -0.4, 0.2, 0, 0, 0, 0, 0, 0])
    speed = np.arange(10, dtype=float)
    wrist = np.array([0.1, 0.2, 0.3, 1.5, 0.2, 0.1, 0.1, 0.1, 0.2, 0.2])
    this = SectionInfo(0, 300, 11.0, 2, 1, 0)
    nxt = SectionInfo(300, 600, 15.0, 0, 1, 3)
    v, carry = state_vector(wrist, u, sig, steer, speed, this, nxt, FeatureCarry())
    expected = [1.5, 0.3, 2, 3, 0.4, 4.5, 11.0, 2, 1, 0, 15.0, 0, 1, 3]
    np.testing.assert_allclose(v, expected)
    assert carry == FeatureCarry(pedal_mode=1, turn_signal=True)


def test_counters_carry_across_checkpoints():
    # braking at the end of one section, accelerating at the start of the next: one cycle
    n1, mode = count_accel_cycles(np.array([0.5, -1.0]), 0)
    n2, _ = count_accel_cycles(np.array([0.0, 0.7]), mode)
    assert (n1, n2) == (0, 1)
    v, _ = state_vector(
        np.zeros(2),
        np.zeros(2),
        np.array([1, 1]),
        np.zeros(2),
        np.zeros(2),
        SectionInfo(0, 1, 1, 0, 0, 0),
        SectionInfo(0, 1, 1, 0, 0, 0),
        FeatureCarry(turn_signal=True),
    )
    assert v[3] == 0, "a signal already on at the checkpoint is not a new activation"


def test_section_info_counts_junctions_and_weights_limits():
    route = Route(
        segments=(Segment(0, 100, 0, 10.0, 1), Segment(100, 200, 0, 20.0, 1)),
        junctions=(
            Junction(50, "stop", "left"),
            Junction(150, "none", "straight"),
            Junction(250, "signal", "right"),
        ),
        checkpoints_m=np.array([0.0, 200.0, 300.0]),
    )
    info = route.section_info(0)
    assert info.speed_limit_mps == pytest.approx((10 * 100 + 20 * 100) / 200)
    assert (info.n_left, info.n_right, info.n_straight) == (1, 0, 1)
    assert route.section_info(1).n_right == 1
    assert route.section_info(2) == SectionInfo(0, 0, 0, 0, 0, 0)


@pytest.mark.parametrize("eps_th, beta", [(0.5, 4.0), (0.2, 1.0), (0.8, 10.0)])
def test_reward_breakpoints(eps_th, beta):
    assert reward(0.0, eps_th, beta) == 0.0
    assert reward(eps_th, eps_th, beta) == 0.0
    assert reward(1.0, eps_th, beta) == pytest.approx(1.0)
    assert reward(1.7, eps_th, beta) == 1.0
    mid = eps_th + 0.5 * (1 - eps_th)
    # exponential rise: below the straight line between the breakpoints
    assert 0 < reward(mid, eps_th, beta) < 0.5
    assert reward(mid, eps_th, beta) == pytest.approx(np.expm1(beta / 2) / np.expm1(beta))
    e = np.linspace(0, 1.2, 200)
    assert np.all(np.diff(reward(e, eps_th, beta)) >= 0)


def test_paper_sleep_model_window():
    m = WindowMaxSleepModel(threshold_mps2=2.0, window_s=3.0)
    x = np.full(1000, 1.0)
    x[400] = 2.5
    assert m.update(x, 0.01) == 400
    assert m.update(np.full(10, 1.99), 0.01) == -1
    w = m.window_max(x, 0.01)
    assert w[399] == 1.0 and w[400] == 2.5 and w[699] == 2.5 and w[700] == 1.0
