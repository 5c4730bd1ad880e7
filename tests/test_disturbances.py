"""Tests of the observation disturbances (contracts section 4, thesis 5.2, Table 5.1)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from mocap_bridge.disturbances import (PRESETS, disturb_batch, load_disturbance, stream_init,
                                       stream_step, wrap_angle)
from rover_common.config import ConfigError

T = np.arange(1000) * 0.1


def _poses(b=100, n=1000, seed=0):
    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(0, 0.01, (b, n, 3)), axis=1)
    p[..., 2] = wrap_angle(p[..., 2])
    return p


def test_presets_load_with_thesis_values():
    cfgs = {n: load_disturbance(n) for n in PRESETS}
    assert cfgs["clean"].noise_var == (0.0, 0.0, 0.0)
    assert cfgs["gaussian"].noise_var == (1e-3,) * 3
    assert cfgs["outliers"].outlier_prob == 0.05
    assert cfgs["packet_loss"].loss_prob == 0.01 and cfgs["packet_loss"].loss_duration_s == 1.5


def test_config_errors_name_the_key(tmp_path):
    f = tmp_path / "d.yaml"
    f.write_text("disturbance:\n  outlier_prob: 1.5\n")
    with pytest.raises(ConfigError, match="outlier_prob"):
        load_disturbance(f)
    f.write_text("disturbance:\n  noise_std: [1, 1, 1]\n")
    with pytest.raises(ConfigError, match="unknown key 'noise_std'"):
        load_disturbance(f)


def test_clean_passes_through():
    p = _poses(3, 50)
    o = disturb_batch(p, T[:50], load_disturbance("clean"), np.random.default_rng(0))
    np.testing.assert_allclose(o.y, p, atol=1e-15)
    assert not o.lost.any() and not o.stale.any() and not o.outlier.any()


def test_gaussian_noise_level():
    p = _poses()
    o = disturb_batch(p, T, load_disturbance("gaussian"), np.random.default_rng(1))
    r = o.y - p
    r[..., 2] = wrap_angle(r[..., 2])
    std = r.reshape(-1, 3).std(axis=0)
    np.testing.assert_allclose(std, math.sqrt(1e-3), rtol=0.02)


def test_outlier_fraction_within_binomial_bounds():
    p = _poses()
    cfg = load_disturbance("outliers")
    o = disturb_batch(p, T, cfg, np.random.default_rng(2))
    n = o.outlier.size
    k = int(o.outlier.sum())
    lo, hi = stats.binom.ppf([0.005, 0.995], n, cfg.outlier_prob)
    assert lo <= k <= hi
    # and the flagged samples really carry the large noise
    r = (o.y - p)[o.outlier][:, :2]
    assert r.std() == pytest.approx(math.sqrt(0.1), rel=0.05)


def test_packet_loss_state_machine_exact():
    p = _poses(200, 1000)
    cfg = load_disturbance("packet_loss")
    o = disturb_batch(p, T, cfg, np.random.default_rng(3))
    k_loss = int(round(cfg.loss_duration_s / 0.1))
    starts = 0
    connected = 0
    for b in range(p.shape[0]):
        lost, stale = o.lost[b], o.stale[b]
        k = 0
        while k < len(T):
            if lost[k]:
                starts += 1
                j = k
                while j < len(T) and lost[j]:
                    j += 1
                if j < len(T):
                    # exactly k_loss samples with nothing, then one stale frame
                    assert j - k == k_loss
                    assert stale[j]
                    assert o.src_index[b, j] == k  # the frame stored at the loss instant
                    assert o.stamp[b, j] == pytest.approx(T[j])  # stamped at reconnection
                    np.testing.assert_allclose(o.y[b, j, :2], p[b, k, :2], atol=0.2)
                    k = j + 1
                    continue
                k = j
            else:
                connected += 1
                k += 1
    # loss-start rate per connected sample: 1 %, within 99 % binomial bounds
    connected_decisions = connected - int(o.stale.sum())
    lo, hi = stats.binom.ppf([0.005, 0.995], connected_decisions + starts, 0.01)
    assert lo <= starts <= hi
    assert np.isnan(o.y[o.lost]).all()
    assert not np.isnan(o.y[~o.lost]).any()


def test_loss_probability_rescaled_to_rate():
    cfg = load_disturbance("packet_loss")
    # the same loss rate per second at 120 Hz as at 10 Hz
    assert 1 - (1 - cfg.loss_prob_at(1 / 120)) ** 12 == pytest.approx(cfg.loss_prob, rel=1e-9)
    assert cfg.replace(loss_prob_rate_hz=None).loss_prob_at(1 / 120) == cfg.loss_prob


def test_latency_shifts_deliveries():
    p = _poses(2, 100)
    o = disturb_batch(p, T[:100], load_disturbance("clean").replace(latency_s=0.3),
                      np.random.default_rng(0))
    assert o.lost[:, :3].all()
    np.testing.assert_allclose(o.y[:, 3:], p[:, :-3])


def test_seeded_and_deterministic():
    p = _poses(5, 200)
    cfg = load_disturbance("packet_loss").replace(outlier_prob=0.05, outlier_var=(1, 1, 1))
    a = disturb_batch(p, T[:200], cfg, np.random.default_rng(7))
    b = disturb_batch(p, T[:200], cfg, np.random.default_rng(7))
    np.testing.assert_array_equal(a.y, b.y)
    c = disturb_batch(p, T[:200], cfg, np.random.default_rng(8))
    assert not np.array_equal(np.nan_to_num(a.y), np.nan_to_num(c.y))


def test_stream_loss_periods_and_stale_frame():
    cfg = load_disturbance("packet_loss").replace(noise_var=(0.0, 0.0, 0.0))
    rng = np.random.default_rng(4)
    st = stream_init()
    out = []
    rate = 120.0
    for k in range(int(600 * rate)):
        t = k / rate
        st, d = stream_step(st, t, (t, 0.0, 0.0), cfg, rng)
        out += d
    stamps = np.array([d.stamp for d in out])
    gaps = np.diff(stamps)
    big = np.flatnonzero(gaps > 0.5)
    assert st.losses > 20
    # losses per second match the thesis's 1 % per 10 Hz sample
    assert st.losses / 600 == pytest.approx(0.1 * 0.86, rel=0.35)
    for i in big[:-1]:
        d = out[i + 1]
        assert d.stale  # every gap ends with the stale stored frame
        assert gaps[i] == pytest.approx(1.5, abs=1.01 / rate)
        assert d.pose[0] == pytest.approx(d.src_t)  # pose from the loss instant
        assert d.stamp - d.src_t == pytest.approx(1.5, abs=1.01 / rate)  # stamped at reconnection
        assert not out[i + 2].stale
    assert sum(d.stale for d in out) == st.losses or sum(d.stale for d in out) == st.losses - 1


def test_stream_decimation_rate():
    cfg = load_disturbance("clean").replace(rate_hz=50.0)
    st = stream_init()
    n = 0
    for k in range(1200):
        st, d = stream_step(st, k / 120.0, (0, 0, 0), cfg, np.random.default_rng(k))
        n += len(d)
    assert n == pytest.approx(500, abs=2)
