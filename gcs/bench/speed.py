"""`rover-gcs bench speed`: microseconds per filter step, ours against filterpy, in one run.

The problem: the 3-state kinematic bicycle with [X, Y, psi] observations (thesis 5.3), Q and R
of the kinematic scenario, the thesis's kinematic/Gaussian parameters for the thesis filters
(EKF-B-adp at i = 2, the value of Tables 5.6/5.8). Single: B = 1 (the live GCS's call), one
step per call. Batched: B = 100 trials per call, time per trial-step. Reference: filterpy's
`ExtendedKalmanFilter` on the same problem (bicycle predict, Jacobian F, wrapped yaw residual,
Q scaled by dt as ours), timed in the same process. Best of `--repeats` runs. Wall time
(`perf_counter`) and CPU time of the process (`process_time`) are both reported: on a shared
machine the wall time includes the time other processes hold the cores.
"""
from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from filters import registry
from rover_common.angles import wrap_pi
from filters.params import FilterParams
from rover_common.cli import int_range


class FilterpyBicycleEKF:
    """filterpy's ExtendedKalmanFilter on our bicycle problem (reference and test oracle)."""

    def __init__(self, params: FilterParams, x0, p0):
        from filterpy.kalman import ExtendedKalmanFilter

        self.params = params
        f = ExtendedKalmanFilter(dim_x=3, dim_z=3)
        f.x = np.asarray(x0, float).reshape(3, 1).copy()
        f.P = np.asarray(p0, float).copy()
        f.R = params.r_matrix().copy()
        self._q = params.q_matrix()
        self._h = np.eye(3)
        self.kf = f
        p = params

        def predict_x(u=0):
            x = f.x
            delta, v = u
            if p.model == "rc_kinematic":
                delta, v = p.k_delta * delta + p.delta0, p.k_v * v + p.v0
            a = v * self._dt
            psi = x[2, 0]
            f.x = x + np.array([[a * math.cos(psi)], [a * math.sin(psi)],
                                [a * math.tan(delta) / p.wheelbase_m]])

        f.predict_x = predict_x

    def _hj(self, x):
        return self._h

    def _hx(self, x):
        return x

    @staticmethod
    def _residual(a, b):
        d = a - b
        d[2] = wrap_pi(d[2])
        return d

    def step(self, y, u, dt):
        f, p = self.kf, self.params
        self._dt = dt
        delta, v = u
        if p.model == "rc_kinematic":
            delta, v = p.k_delta * delta + p.delta0, p.k_v * v + p.v0
        a = v * dt
        psi = f.x[2, 0]
        f.F = np.array([[1.0, 0.0, -a * math.sin(psi)], [0.0, 1.0, a * math.cos(psi)],
                        [0.0, 0.0, 1.0]])
        f.Q = self._q * (dt / p.q_dt_ref_s if p.q_dt_ref_s else 1.0)
        f.predict(u=(u[0], u[1]))
        if y is not None and np.all(np.isfinite(y)):
            f.update(np.asarray(y, float).reshape(3, 1), self._hj, self._hx,
                     residual=self._residual)

    @property
    def x(self):
        return self.kf.x.ravel()

    @property
    def P(self):
        return self.kf.P


def _problem(n: int, b: int, seed: int):
    rng = np.random.default_rng(seed)
    from rover_model.dynamics import kinematic_bicycle_step

    steer = rng.uniform(-0.3, 0.3, b)
    x = np.zeros((b, 3))
    ys = np.empty((n, b, 3))
    for k in range(n):
        x = kinematic_bicycle_step(x, 0.4, steer, 0.1, 0.33)
        ys[k] = x + rng.normal(0, math.sqrt(1e-3), (b, 3))
    ys[:, :, 2] = wrap_pi(ys[:, :, 2])
    u = np.stack([steer, np.full(b, 0.4)], axis=1)
    return ys, u


def bench_params(name: str) -> FilterParams:
    p = registry.default_params(name, "kinematic", "gaussian")
    if name == "ekf_b_adp":
        p = p.replace(i=2.0)
    return p


def _best(fn, repeats: int) -> tuple[float, float]:
    """Best wall and best CPU (process) time of `fn()` over `repeats` runs (s)."""
    wall, cpu = math.inf, math.inf
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu


def time_single(name: str, ys, u, repeats: int) -> tuple[float, float]:
    sp, p = registry.get(name), bench_params(name)
    y1 = [ys[k, :1] for k in range(ys.shape[0])]
    u1 = u[0]

    def go():
        bel = sp.init(np.zeros(3), 1e-3, p)
        step = sp.step
        for y in y1:
            bel, _ = step(bel, y, u1, 0.1, p)

    w, c = _best(go, repeats)
    return w / len(y1) * 1e6, c / len(y1) * 1e6


def time_batched(name: str, ys, u, repeats: int) -> tuple[float, float]:
    sp, p = registry.get(name), bench_params(name)
    n, b = ys.shape[0], ys.shape[1]

    def go():
        bel = sp.init(np.zeros((b, 3)), 1e-3, p)
        step = sp.step
        for k in range(n):
            bel, _ = step(bel, ys[k], u, 0.1, p)

    w, c = _best(go, repeats)
    return w / (n * b) * 1e6, c / (n * b) * 1e6


def time_filterpy(ys, u, repeats: int) -> tuple[float, float]:
    p = bench_params("ekf")
    y1 = [ys[k, 0] for k in range(ys.shape[0])]
    u1 = (float(u[0, 0]), float(u[0, 1]))

    def go():
        f = FilterpyBicycleEKF(p, np.zeros(3), 1e-3 * np.eye(3))
        for y in y1:
            f.step(y, u1, 0.1)

    w, c = _best(go, repeats)
    return w / len(y1) * 1e6, c / len(y1) * 1e6


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--steps", type=int_range(1, 10**8), default=2000, help="single-filter steps per run")
    parser.add_argument("--batched-steps", type=int_range(1, 10**8), default=300, help="batched steps per run")
    parser.add_argument("--trials", type=int_range(1, 10**6), default=100, help="batch size B")
    parser.add_argument("--repeats", type=int_range(1, 1000), default=3, help="best of this many runs")
    parser.add_argument("--seed", type=int_range(0, 2**32 - 1), default=0)


def run(args) -> int:
    from rover_common.jsonout import write_json

    t_start = time.perf_counter()
    ys1, u1 = _problem(args.steps, 1, args.seed)
    ysb, ub = _problem(args.batched_steps, args.trials, args.seed + 1)
    res: dict = {"filters": {}, "reference": {}}
    fp, fp_cpu = time_filterpy(ys1, u1, args.repeats)
    res["reference"]["filterpy_ekf_us_per_step"] = fp
    res["reference"]["filterpy_ekf_cpu_us_per_step"] = fp_cpu
    print(f"load average at start: {os.getloadavg()[0]:.1f} (2 cores); wall / CPU microseconds")
    print(f"{'filter':<12} {'i':>3} {'us/step (B=1)':>16} {'us/trial-step (B=%d)' % args.trials:>22}"
          f" {'filterpy/this':>14}")
    for name in registry.names():
        s, s_cpu = time_single(name, ys1, u1, args.repeats)
        bt, bt_cpu = time_batched(name, ysb, ub, args.repeats)
        n_iter = bench_params(name).n_iter if name not in ("ekf", "wolf", "ekf_aqr") else 1
        res["filters"][name] = {"us_per_step": s, "us_per_trial_step_batched": bt, "i": n_iter,
                                "cpu_us_per_step": s_cpu,
                                "cpu_us_per_trial_step_batched": bt_cpu}
        print(f"{name:<12} {n_iter:>3} {s:>7.2f} / {s_cpu:6.2f} {bt:>11.3f} / {bt_cpu:6.3f}"
              f" {fp / s:>14.2f}", flush=True)
    print(f"{'filterpy EKF':<12} {1:>3} {fp:>7.2f} / {fp_cpu:6.2f}")
    f = res["filters"]
    ratios = {"filterpy_over_ekf": fp / f["ekf"]["us_per_step"],
              "ekf_b_adp_i2_over_filterpy": f["ekf_b_adp"]["us_per_step"] / fp,
              "ekf_batched_us_per_trial_step": f["ekf"]["us_per_trial_step_batched"],
              "ekf_batched_cpu_us_per_trial_step": f["ekf"]["cpu_us_per_trial_step_batched"]}
    targets = {"ekf_3x_faster_than_filterpy": ratios["filterpy_over_ekf"] >= 3.0,
               "ekf_b_adp_i2_not_slower_than_filterpy": ratios["ekf_b_adp_i2_over_filterpy"] <= 1.0,
               "ekf_batched_le_1us": ratios["ekf_batched_us_per_trial_step"] <= 1.0,
               "ekf_batched_cpu_le_1us": ratios["ekf_batched_cpu_us_per_trial_step"] <= 1.0}
    res["ratios"] = ratios
    res["targets"] = targets
    res["load_average"] = os.getloadavg()[0]
    res["elapsed_s"] = time.perf_counter() - t_start

    def met(k):
        return "met" if targets[k] else "NOT met"

    print(f"\nfilterpy EKF / our EKF (B=1): {ratios['filterpy_over_ekf']:.2f}x (target >= 3: "
          f"{met('ekf_3x_faster_than_filterpy')})")
    print(f"our EKF-B-adp (i=2) / filterpy EKF: {ratios['ekf_b_adp_i2_over_filterpy']:.2f} "
          f"(target <= 1: {met('ekf_b_adp_i2_not_slower_than_filterpy')})")
    print(f"our EKF batched: {ratios['ekf_batched_us_per_trial_step']:.3f} us wall, "
          f"{ratios['ekf_batched_cpu_us_per_trial_step']:.3f} us CPU per trial-step (target <= 1: "
          f"wall {met('ekf_batched_le_1us')}, CPU {met('ekf_batched_cpu_le_1us')})")
    write_json(args, res)
    return 0
