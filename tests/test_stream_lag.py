"""`gcs.ident.stream_lag`: the lag of a held on-board stream behind the mocap, and its interval."""
import numpy as np
import pytest
from scipy.signal import lfilter

from gcs.ident.stream_lag import pose_rates, stream_lag

RATE_HZ = 100.0


def _signal(rng, t):
    """A random rate signal like a driven car's: white noise through two first-order lags of
    0.3 s on a 1 kHz grid, interpolated (a callable of time)."""
    fine = np.arange(t[0] - 2.0, t[-1] + 2.0, 1e-3)
    a = np.exp(-1e-3 / 0.3)
    x = lfilter([1 - a], [1, -a], lfilter([1 - a], [1, -a], rng.standard_normal(fine.size)))
    x = x / np.std(x[2000:])
    return lambda tt: np.interp(tt, fine, x)


def _held_stream(rng, t, sig, delay_s, period_s, noise):
    """Sampled every `period_s` (random phase), received `delay_s` later and held: what a row
    of the log shows at each stamp of `t`; and the rows' mean age (s), the lag a smooth signal
    sees (the delay, the wait for the next row, and the hold)."""
    sample_t = np.arange(t[0] - 1.0 + rng.uniform(0, period_s), t[-1], period_s)
    values = sig(sample_t) + noise * rng.standard_normal(sample_t.size)
    arrive = sample_t + delay_s
    k = np.clip(np.searchsorted(arrive, t, side="right") - 1, 0, None)
    return values[k], float(np.mean(t - sample_t[k]))


def test_a_stream_on_every_row_recovers_its_delay():
    rng = np.random.default_rng(1)
    t = np.arange(0, 60, 1 / RATE_HZ)
    sig = _signal(rng, t)
    est = stream_lag(t, sig(t), sig(t - 0.07), np.random.default_rng(2))
    assert abs(est.lag_s - 0.07) < 2e-3
    assert est.lo_s <= 0.07 <= est.hi_s
    assert est.corr > 0.999


def test_the_interval_covers_delay_plus_half_the_hold_on_held_noisy_streams():
    # a 10 Hz stream received 40 ms after sampling and held: its rows lag by the delay, the
    # wait for the next 100 Hz row and the hold (about 40 + 5 + 45 ms; exactly the rows' mean age)
    hits, widths, errs = 0, [], []
    n = 30
    for seed in range(n):
        rng = np.random.default_rng(100 + seed)
        t = np.arange(0, 60, 1 / RATE_HZ)
        sig = _signal(rng, t)
        ref = sig(t) + 0.02 * rng.standard_normal(t.size)
        s, truth = _held_stream(rng, t, sig, 0.04, 0.1, 0.05)
        est = stream_lag(t, ref, s, np.random.default_rng(seed))
        hits += est.lo_s <= truth <= est.hi_s
        widths.append(est.hi_s - est.lo_s)
        errs.append(est.lag_s - truth)
    assert hits >= 0.85 * n, (hits, errs, widths)
    assert np.max(np.abs(errs)) < 0.005 and np.median(widths) < 0.01


def test_a_negative_lag_means_the_stream_leads():
    rng = np.random.default_rng(3)
    t = np.arange(0, 40, 1 / RATE_HZ)
    sig = _signal(rng, t)
    est = stream_lag(t, sig(t), sig(t + 0.05), np.random.default_rng(0))
    assert est.lag_s == pytest.approx(-0.05, abs=2e-3)


def test_missing_rows_are_skipped_and_bad_input_is_a_clear_error():
    rng = np.random.default_rng(4)
    t = np.arange(0, 40, 1 / RATE_HZ)
    sig = _signal(rng, t)
    s = sig(t - 0.03)
    s[::7] = np.nan
    ref = sig(t)
    ref[::11] = np.nan
    est = stream_lag(t, ref, s, np.random.default_rng(0))
    assert abs(est.lag_s - 0.03) < 3e-3
    with pytest.raises(ValueError, match="constant"):
        stream_lag(t, np.ones_like(t), s, np.random.default_rng(0))
    with pytest.raises(ValueError, match="blocks"):
        stream_lag(t[:300], ref[:300], s[:300], np.random.default_rng(0))
    with pytest.raises(ValueError, match="increasing"):
        stream_lag(t[::-1], ref, s, np.random.default_rng(0))


def test_pose_rates_of_a_circle():
    t = np.arange(0, 10, 1 / RATE_HZ)
    w, r = 0.5, 2.0
    x, y = r * np.cos(w * t), r * np.sin(w * t)
    yaw = np.angle(np.exp(1j * (w * t + np.pi / 2)))     # wrapped
    speed, rate = pose_rates(t, x, y, yaw)
    assert np.allclose(speed[10:-10], w * r, rtol=1e-3)
    assert np.allclose(rate[10:-10], w, rtol=1e-3)


def test_a_log_with_duplicated_and_backward_rows_still_gets_its_lag():
    from gcs.ident.stream_lag import pose_stream_lags
    rng = np.random.default_rng(8)
    t = np.arange(0, 40, 1 / RATE_HZ)
    w = 0.6 * np.sin(0.7 * t) + 0.3 * np.sin(1.9 * t)
    yaw = np.cumsum(w) / RATE_HZ
    x, y = np.cumsum(np.cos(yaw)) / RATE_HZ, np.cumsum(np.sin(yaw)) / RATE_HZ
    imu = np.interp(t - 0.05, t, w)
    order = np.insert(np.arange(t.size), [500, 900, 900], [499, 898, 100])   # two repeats, one jump back
    out = pose_stream_lags(t[order], x[order], y[order], yaw[order], {"imu_yaw_rate": imu[order],
                                                                      "other": imu[order]}, rng)
    assert set(out) == {"imu_yaw_rate"}
    assert abs(out["imu_yaw_rate"].lag_s - 0.05) < 0.005
