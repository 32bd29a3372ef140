"""When the firmware took up a step: ``taken_up_at`` on 50 Hz telemetry worked out by hand.

The rate target of a 10° (0.1745 rad) step with ATC_INPUT_TC 0.1 s jumps to about amplitude/TC =
1.75 rad/s and decays with the shaping's time constant; a normal uptake moves it at the first sample
after the send (the real firmware: 0.02-0.04 s), a late one (seen at speed-up 10 after a SYSID chirp)
0.2-0.46 s after. The answer is the sample before the first move of 20 % of the peak, to one sample
(0.02 s); a change taken up within 0.05 s, or a target that only shows a hover's noise (under half
of the change per s), leaves the send time.
"""

from __future__ import annotations

import numpy as np
import pytest

from assistant.vehicles.arducopter.flight import taken_up_at

DT = 0.02  # s, 50 Hz PID_TUNING
AMPLITUDE = 0.1745  # rad
TC = 0.1  # s, ATC_INPUT_TC


def _rate_target(t_up: float, sign: float = 1.0, noise: float = 0.01, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, 3.0, DT)
    rng = np.random.default_rng(seed)
    target = np.where(t >= t_up, sign * AMPLITUDE / TC * np.exp(-(t - t_up) / TC), 0.0)
    return t, target + noise * rng.standard_normal(t.size)


@pytest.mark.parametrize("delay", [0.0, 0.02, 0.04])
def test_a_prompt_uptake_keeps_the_send_time(delay):
    t, target = _rate_target(1.0 + delay)
    assert taken_up_at(t, target, 1.0, AMPLITUDE, 2.5) == 1.0


@pytest.mark.parametrize("delay", [0.1, 0.26, 0.46])
def test_a_late_uptake_is_timed_from_the_firmware(delay):
    t, target = _rate_target(1.0 + delay)
    got = taken_up_at(t, target, 1.0, AMPLITUDE, 2.5)
    assert got == pytest.approx(1.0 + delay, abs=DT + 1e-9)  # to one sample
    assert got < 1.0 + delay + 1e-9  # never after the move: the step's IAE keeps its first sample


def test_the_return_is_found_in_its_own_sign():
    t, target = _rate_target(1.3, sign=-1.0)
    assert taken_up_at(t, target, 1.0, -AMPLITUDE, 2.5) == pytest.approx(1.3, abs=DT + 1e-9)
    # the other sign: the move is not this change's, so the send time stays
    assert taken_up_at(t, target, 1.0, AMPLITUDE, 2.5) == 1.0


@pytest.mark.parametrize("seed", range(5))
def test_hover_noise_alone_is_not_an_uptake(seed):
    # level hover: ATC_ANG_P 4.5 x ~0.002 rad of attitude error, ~0.01 rad/s; twice that here
    t, target = _rate_target(10.0, noise=0.02, seed=seed)  # never moves inside the record
    assert taken_up_at(t, target, 1.0, AMPLITUDE, 2.5) == 1.0


def test_too_few_samples_keep_the_send_time():
    t, target = _rate_target(1.3)
    assert taken_up_at(t, target, 1.0, AMPLITUDE, 1.03) == 1.0
