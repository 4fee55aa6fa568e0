"""The fusion core's history for a rollback (kns_service.rollback): snapshots every period,
the samples pushed after each by push order (a late aiding sample included), the horizon,
and copies that share only what they are told to."""
from kns_service.rollback import History


def test_snapshots_and_samples_by_push_order_within_the_horizon():
    h = History(horizon_s=10.0, period_s=2.0)
    shared = object()
    state = {"x": [0], "shared": shared}
    memo = {id(shared): shared}
    t = 0.0
    for k in range(100):                                 # 0.2 s steps: 20 s
        t = 0.2 * k
        if h.due(t):
            state["x"][0] = k
            h.snapshot(t, state, memo)
        h.record(("imu", k), t)
        if k == 60:
            h.record(("late aiding", k), t - 0.5)        # valid before the last IMU sample
    # the latest snapshot at or before 12.1 s: the one of 12.0 s, and what was pushed since
    t_snap, restored, samples = h.before(12.1, memo)
    assert t_snap == 12.0 and restored["x"] == [60]
    assert samples[0] == (12.0, ("imu", 60)) and samples[1] == (11.5, ("late aiding", 60))
    assert samples[-1] == (t, ("imu", 99)) and len(samples) == 41
    # a copy: changing it changes nothing stored; the shared object is the same one
    restored["x"][0] = -1
    assert h.before(12.1, memo)[1]["x"] == [60] and restored["shared"] is shared
    # older than the horizon: only the latest snapshot before it is kept
    t_old, _, old = h.before(0.0, memo)
    assert t_old == 8.0 and old[0] == (8.0, ("imu", 40)) and len(old) == 61
    h.clear()
    assert h.before(19.0, memo) is None


def test_nothing_is_kept_before_the_first_snapshot():
    h = History(horizon_s=10.0, period_s=2.0)
    for k in range(5):
        h.record(("imu", k), 0.1 * k)
    assert h.before(1.0, {}) is None
    h.snapshot(0.5, {"x": 1}, {})
    h.record(("imu", 5), 0.5)
    assert h.before(1.0, {})[2] == [(0.5, ("imu", 5))]
