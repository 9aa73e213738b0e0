"""Robot-time plausibility: far-future and backwards stamps are refused, a restart is recognised."""

from __future__ import annotations

from shared.stamps import StampGuard, StampVerdict, max_rate_for


def test_far_future_stamp_is_refused_and_the_clock_does_not_move() -> None:
    g = StampGuard(max_rate_for("lockstep", 1.0))
    assert g.check(0.0, 7, 0.0) == StampVerdict.OK
    assert g.check(0.05, 7, 0.01) == StampVerdict.OK
    assert g.check(1.0e6, 7, 0.02) == StampVerdict.FUTURE
    assert g.now_s == 0.05
    assert g.check(0.10, 7, 0.03) == StampVerdict.OK, "genuine stamps go on"


def test_backwards_stamp_of_the_same_session_is_refused() -> None:
    g = StampGuard(max_rate_for("realtime", 1.0))
    g.check(10.0, 7, 0.0)
    assert g.check(9.0, 7, 0.1) == StampVerdict.BACKWARDS
    assert g.now_s == 10.0


def test_new_epoch_is_a_restart() -> None:
    g = StampGuard(max_rate_for("realtime", 1.0))
    g.check(300.0, 7, 0.0)
    assert g.check(0.0, 8, 1.0) == StampVerdict.RESET
    assert g.now_s == 0.0 and g.epoch == 8
    assert g.check(0.01, 8, 1.01) == StampVerdict.OK


def test_a_long_silence_allows_a_genuine_jump() -> None:
    """After a partition, robot time went on with the wall clock: that is not a future stamp."""
    g = StampGuard(max_rate_for("realtime", 2.0))
    g.check(5.0, 7, 100.0)
    assert g.check(5.0 + 2.0 * 10.0, 7, 110.0) == StampVerdict.OK
    assert g.check(1.0e6, 7, 110.5) == StampVerdict.FUTURE
