"""Thesis 5.3.1 / 5.4.1 synthetic datasets: shapes, determinism, the disturbance contents."""
from __future__ import annotations

import numpy as np
import pytest

from gcs import datasets as D


@pytest.mark.parametrize("kind", D.KINDS)
def test_shapes_and_contents(kind):
    ds = D.make_dataset(kind, "outliers", trials=20, steps=300, seed=1)
    assert ds.truth.shape == (20, 300, 3) and ds.y.shape == (20, 300, 3)
    assert ds.u.shape == (20, 300, 2) and ds.x0.shape == (20, 3) and ds.t.shape == (300,)
    np.testing.assert_allclose(ds.t[:3], [0.1, 0.2, 0.3])
    assert np.all((ds.steer_rad >= -0.3) & (ds.steer_rad <= 0.3))
    assert 0.03 < ds.obs.outlier.mean() < 0.07
    r_c = D.OUTLIER_VAR[kind]
    big = (ds.y - ds.truth)[ds.obs.outlier]
    assert np.std(big[:, :2]) == pytest.approx(np.sqrt(r_c), rel=0.2)
    nominal = (ds.y - ds.truth)[~ds.obs.outlier][:, :2]
    assert np.std(nominal) == pytest.approx(np.sqrt(1e-3), rel=0.1)
    if kind == "identified":
        assert ds.state.shape == (20, 300, 8)
        assert np.all(ds.u[:, :, 1] > 1500)  # throttle for 0.4 m/s
        v = ds.state[:, :, 3]
        assert v[:, 0].max() < 0.3 and abs(v[:, -1].mean() - 0.4) < 0.03  # starts from rest
    else:
        np.testing.assert_allclose(ds.u[:, :, 1], 0.4)
        np.testing.assert_allclose(ds.u[:, 0, 0], ds.steer_rad)


def test_packet_loss_has_gaps_and_stale_frames():
    ds = D.make_dataset("kinematic", "packet_loss", trials=30, steps=500, seed=2)
    assert ds.obs.lost.any() and ds.obs.stale.any()
    assert np.all(np.isnan(ds.y[ds.obs.lost]))
    assert np.all(np.isfinite(ds.y[~ds.obs.lost]))
    b, k = np.argwhere(ds.obs.stale)[0]
    assert ds.obs.lost[b, k - 14:k].all()  # 1.5 s at 10 Hz


@pytest.mark.parametrize("kind", D.KINDS)
def test_deterministic_per_seed(kind):
    a = D.make_dataset(kind, "packet_loss", trials=8, steps=200, seed=3)
    D._truth.cache_clear()
    b = D.make_dataset(kind, "packet_loss", trials=8, steps=200, seed=3)
    c = D.make_dataset(kind, "packet_loss", trials=8, steps=200, seed=4)
    np.testing.assert_array_equal(a.truth, b.truth)
    np.testing.assert_array_equal(a.y, b.y)
    np.testing.assert_array_equal(a.u, b.u)
    assert not np.array_equal(a.truth, c.truth)
    g = D.make_dataset(kind, "gaussian", trials=8, steps=200, seed=3)
    np.testing.assert_array_equal(g.truth, a.truth)  # disturbances share the trajectories


def test_kinematic_truth_follows_the_bicycle():
    from rover_model.dynamics import kinematic_bicycle_step

    ds = D.make_dataset("kinematic", "gaussian", trials=5, steps=100, seed=0)
    pred = kinematic_bicycle_step(ds.truth[:, :-1], 0.4, ds.steer_rad[:, None], 0.1, 0.33)
    np.testing.assert_allclose(ds.truth[:, 1:], pred, atol=6 * np.sqrt(1e-6))


def test_datasets_command_writes_json(tmp_path):
    import json

    from gcs.cli import main

    out = tmp_path / "d.json"
    assert main(["datasets", "--trials", "4", "--steps", "50", "--json", str(out),
                 "--save", str(tmp_path / "npz")]) == 0
    r = json.loads(out.read_text())
    assert len(r["datasets"]) == 6 and r["generation_s"] > 0
    assert (tmp_path / "npz" / "identified_outliers.npz").exists()


def test_bad_names_are_rejected():
    with pytest.raises(ValueError, match="unknown dataset kind"):
        D.make_dataset("dynamic", "gaussian")
    with pytest.raises(ValueError, match="unknown disturbance"):
        D.make_dataset("kinematic", "snow")
