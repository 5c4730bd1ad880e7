"""The DART authors' published model of their car, scored on the diagnosis's held-out windows.

A reference for `rover-gcs bench dart`: what the best model anyone has published for the car of
the shared DART logs predicts, on exactly the windows, start-state estimate and metric the
diagnosis scores ours on (`core.held_out_windows`, `core.score`), so "how much of our gap could a
model close" is a measurement, not a guess. The structure is the one the authors describe for
"car_1" (github.com/Lorenzo-Lyons/DART, `dart_dynamic_models.py`, MIT License, Copyright (c) 2024
Lorenzo Lyons), written here from its equations; their fitted values live in
`dart_authors.yaml` (`model:`). Fitted by them on their own recordings, which may include these
logs: a reference, not a cross-validated result.

The model (body frame at the CoG, `vx` forward, `vy` left, yaw rate `r`):

- commands: the normalized throttle and steering each pass a first-order lag
  (`throttle_lag_s`, `steer_lag_s`); the steering angle is an asymmetric tanh map of the lagged
  steering (`steering_angle_rad`);
- longitudinal force: a motor `(motor_gain_n - motor_falloff_n_s_per_m * vx) * (u - deadband)`
  above the throttle dead band, rolling friction
  `-(coulomb_n tanh(coulomb_sharpness_s_per_m vx) + linear_n_s_per_m vx + quadratic_n_s2_per_m2 vx^2)`
  and a steering-induced drag (`steering_drag_n`), shared by the axles in proportion to their
  static loads (the car is four-wheel driven);
- lateral forces: Pacejka's magic formula per axle, `F = -m_axle g peak sin(shape atan(stiffness
  alpha))` of the slip angle, whose longitudinal speed has a low-speed term `exp(-3 vx^2)` added;
- the pose is that of the Vicon point (`marker_ahead_of_rear_axle_m`, `marker_left_m`) and the
  Vicon yaw is the car's less `yaw_offset_rad`.

`ABLATIONS` name the structure one term at a time (each replaced by what our nominal model has
instead, or removed, with the catalogue entry that stands for it), for the table of how much
each term is worth on each log.

Pure numpy: no I/O, no clocks.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from . import fit as F
from .core import (Options, Score, burnin_guess, fixed_internal, gauss_newton_states, held_out_windows, score,
                   scored_errors)
from .data import GridLog

G_MPS2 = 9.81
SUBSTEPS = 5
"""RK4 substeps per grid step (0.01 s on the diagnosis's 0.05 s grid; halving it moves a 2-s
prediction by well under a millimetre: `tests/test_dart_reference.py`)."""


@dataclass(frozen=True)
class ReferenceParams:
    """The authors' car_1 model. Forces in N, speeds in m/s, angles in rad, commands normalized."""

    mass_kg: float
    mass_front_kg: float
    mass_rear_kg: float
    wheelbase_m: float
    width_m: float
    marker_ahead_of_rear_axle_m: float
    marker_left_m: float
    yaw_offset_rad: float
    motor_gain_n: float
    motor_falloff_n_s_per_m: float
    throttle_deadband: float
    throttle_lag_s: float
    coulomb_n: float
    coulomb_sharpness_s_per_m: float
    linear_n_s_per_m: float
    quadratic_n_s2_per_m2: float
    steer_slope_left: float
    steer_limit_left_rad: float
    steer_offset: float
    steer_limit_right_rad: float
    steer_slope_right: float
    steer_lag_s: float
    front_peak: float
    front_shape: float
    front_stiffness_per_rad: float
    rear_peak: float
    rear_shape: float
    rear_stiffness_per_rad: float
    steering_drag_offset: float
    steering_drag_per_rad: float
    steering_drag_speed_n_s_per_m: float
    steering_drag_n: float
    linear_tyres: bool = False
    """Ablation switch: each axle's force is linear in its slip angle, with the magic formula's
    slope at zero (`peak * shape * stiffness_per_rad * m_axle g`)."""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.type in ("float", float) and not math.isfinite(v):
                raise ValueError(f"{f.name}: not a finite number ({v})")
        for name in ("mass_kg", "mass_front_kg", "mass_rear_kg", "wheelbase_m", "width_m",
                     "throttle_lag_s", "steer_lag_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: must be > 0 (got {getattr(self, name)})")

    @property
    def l_r_m(self) -> float:
        """CoG to rear axle (m): wheelbase times the front axle's share of the load."""
        return self.wheelbase_m * self.mass_front_kg / (self.mass_front_kg + self.mass_rear_kg)

    @property
    def l_f_m(self) -> float:
        return self.wheelbase_m - self.l_r_m

    @property
    def steer_map_slope_rad(self) -> float:
        """The steering map's slope at zero (rad per unit command), the mean of its two sides'
        `limit * slope`."""
        return 0.5 * (self.steer_limit_left_rad * self.steer_slope_left
                      + self.steer_limit_right_rad * self.steer_slope_right)

    @property
    def marker_ahead_of_cog_m(self) -> float:
        return self.marker_ahead_of_rear_axle_m - self.l_r_m

    @property
    def yaw_inertia_kg_m2(self) -> float:
        """The authors' uniform rectangle: m (wheelbase^2 + width^2) / 12."""
        return self.mass_kg * (self.wheelbase_m ** 2 + self.width_m ** 2) / 12.0


def steering_angle_rad(steer: np.ndarray, p: ReferenceParams) -> np.ndarray:
    """The asymmetric map: `limit * tanh(slope (s + offset))`, the left limit and slope for
    `s + offset > 0`, blended over +-0.03 by a tanh weight (the authors' smooth switch)."""
    x = steer + p.steer_offset
    w = 0.5 * (np.tanh(30.0 * x) + 1.0)
    return (w * p.steer_limit_left_rad * np.tanh(p.steer_slope_left * x)
            + (1.0 - w) * p.steer_limit_right_rad * np.tanh(p.steer_slope_right * x))


def longitudinal_force_n(vx, throttle_f, delta, p: ReferenceParams):
    """Motor above the dead band (smoothed switch), rolling friction and the steering-induced
    drag (the authors' 'additional velocity drop in curves': zero below about 0.3 m/s)."""
    e = throttle_f - p.throttle_deadband
    on = 0.5 * (np.tanh(100.0 * e) + 1.0)
    f = (p.motor_gain_n - p.motor_falloff_n_s_per_m * vx) * on * e
    f = f - (p.coulomb_n * np.tanh(p.coulomb_sharpness_s_per_m * vx) + p.linear_n_s_per_m * vx
             + p.quadratic_n_s2_per_m2 * vx ** 2)
    gate = 0.5 + 0.5 * np.tanh(20.0 * (vx - 0.3))
    return f - gate * (p.steering_drag_n + p.steering_drag_speed_n_s_per_m * (vx - 0.5)) * \
        (p.steering_drag_offset + p.steering_drag_per_rad * delta * np.tanh(30.0 * delta))


def _axle_force(alpha, m_axle, peak, shape, stiff, linear: bool):
    if linear:
        return -m_axle * G_MPS2 * peak * shape * stiff * alpha
    return -m_axle * G_MPS2 * peak * np.sin(shape * np.arctan(stiff * alpha))


def derivative(s: np.ndarray, throttle_f, steer_f, p: ReferenceParams) -> np.ndarray:
    """d/dt of the CoG state `[x, y, yaw, vx, vy, r]` (..., 6) under the lagged commands."""
    yaw, vx, vy, r = s[..., 2], s[..., 3], s[..., 4], s[..., 5]
    delta = steering_angle_rad(steer_f, p)
    fx = longitudinal_force_n(vx, throttle_f, delta, p)
    m = p.mass_kg
    fxf, fxr = fx * p.mass_front_kg / m, fx * p.mass_rear_kg / m
    lf, lr = p.l_f_m, p.l_r_m
    cd, sd = np.cos(delta), np.sin(delta)
    vx_wf = cd * vx + sd * (vy + lf * r)
    vy_wf = -sd * vx + cd * (vy + lf * r)
    alpha_f = np.arctan2(vy_wf, vx_wf + np.exp(-3.0 * vx_wf ** 2))
    alpha_r = np.arctan2(vy - lr * r, vx + np.exp(-3.0 * vx ** 2))
    on = np.tanh(100.0 * vx ** 2)
    fyf = _axle_force(alpha_f, p.mass_front_kg, p.front_peak, p.front_shape, p.front_stiffness_per_rad,
                      p.linear_tyres) * on
    fyr = _axle_force(alpha_r, p.mass_rear_kg, p.rear_peak, p.rear_shape, p.rear_stiffness_per_rad,
                      p.linear_tyres) * on
    fx_b = fxf * cd + fxr - fyf * sd
    fy_b = fxf * sd + fyf * cd + fyr
    mz = (fxf * sd + fyf * cd) * lf - fyr * lr
    c, s_ = np.cos(yaw), np.sin(yaw)
    return np.stack([vx * c - vy * s_, vx * s_ + vy * c, r, fx_b / m + r * vy, fy_b / m - r * vx,
                     mz / p.yaw_inertia_kg_m2], axis=-1)


def lagged_commands(u: np.ndarray, dt_s: float, p: ReferenceParams, n_sub: int = SUBSTEPS) -> np.ndarray:
    """(N * n_sub * 2 + 1, 2) lagged [throttle, steering] at every half substep of the grid,
    from rest at the log's start; `u` (N, 2) the grid's [steer, throttle], held over each step.
    The lags are exact for a held input."""
    h = dt_s / (2 * n_sub)
    out = np.zeros((u.shape[0] * 2 * n_sub + 1, 2))
    a = np.array([math.exp(-h / p.throttle_lag_s), math.exp(-h / p.steer_lag_s)])
    f = np.zeros(2)
    u2 = np.nan_to_num(u[:, ::-1])
    k = 0
    for j in range(u.shape[0]):
        for _ in range(2 * n_sub):
            out[k] = f
            f = u2[j] + (f - u2[j]) * a
            k += 1
    out[k] = f
    return out


def simulate(x0: np.ndarray, starts: np.ndarray, n_steps: int, lag: np.ndarray, dt_s: float,
             p: ReferenceParams, n_sub: int = SUBSTEPS) -> np.ndarray:
    """RK4 from the CoG states x0 (..., S, 6) at grid indices `starts` (S,) over `n_steps` grid
    steps; `lag` from `lagged_commands` with the same `n_sub`. Returns (..., S, n_steps+1, 6)."""
    h = dt_s / n_sub
    s = np.array(x0, float)
    out = [s]
    with np.errstate(over="ignore", invalid="ignore"):
        for j in range(n_steps):
            for k in range(n_sub):
                i = ((starts + j) * n_sub + k) * 2
                c0, c1, c2 = lag[i], lag[i + 1], lag[i + 2]
                k1 = derivative(s, c0[:, 0], c0[:, 1], p)
                k2 = derivative(s + 0.5 * h * k1, c1[:, 0], c1[:, 1], p)
                k3 = derivative(s + 0.5 * h * k2, c1[:, 0], c1[:, 1], p)
                k4 = derivative(s + h * k3, c2[:, 0], c2[:, 1], p)
                s = s + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            out.append(s)
    return np.stack(out, axis=-2)


def to_pose(s: np.ndarray, p: ReferenceParams) -> np.ndarray:
    """CoG states (..., 6) -> the Vicon pose [x, y, yaw] (..., 3) the log records."""
    yaw_v = s[..., 2] - p.yaw_offset_rad
    f, l_ = p.marker_ahead_of_cog_m, p.marker_left_m
    c, s_ = np.cos(yaw_v), np.sin(yaw_v)
    return np.stack([s[..., 0] + f * c - l_ * s_, s[..., 1] + f * s_ + l_ * c, yaw_v], axis=-1)


def from_pose_state(est: np.ndarray, p: ReferenceParams) -> np.ndarray:
    """A data-derived state of the Vicon point `[x, y, yaw, vx, vy, r]` (..., 6) -> CoG state."""
    f, l_ = p.marker_ahead_of_cog_m, p.marker_left_m
    yaw_v = est[..., 2]
    c, s_ = np.cos(yaw_v), np.sin(yaw_v)
    r = est[..., 5]
    return np.stack([est[..., 0] - f * c + l_ * s_, est[..., 1] - f * s_ - l_ * c,
                     yaw_v + p.yaw_offset_rad, est[..., 3] + r * l_, est[..., 4] - r * f, r], axis=-1)


def burnin_states(g: GridLog, sb: np.ndarray, nb: int, lag: np.ndarray, p: ReferenceParams,
                  guess: np.ndarray, iters: int = 3) -> np.ndarray:
    """(S, 6) CoG states at `sb` fitted to the `nb` steps of poses after them, from `guess`
    (S, 6) data-derived states of the Vicon point: the diagnosis's burn-in
    (`core.gauss_newton_states`, without a prior) on this model."""
    meas = g.pose[sb[:, None] + np.arange(nb + 1)[None, :]]
    return gauss_newton_states(from_pose_state(guess, p),
                               lambda xs: to_pose(simulate(xs, sb, nb, lag, g.dt, p), p), meas,
                               np.full(6, 1e-3), np.full(6, 0.5), np.zeros((sb.size, 6)), iters)


def held_out_errors(w: F.Windows, guess: np.ndarray, p: ReferenceParams, burn_steps: int) -> np.ndarray:
    """(S, K+1, 3) pose errors of the model on windows `w`, counted as the held-out score
    counts them (`core.scored_errors`), each from a burn-in over the `burn_steps` before it,
    started from `guess` (S, 6) at the burn-in start."""
    g = w.g
    lag = lagged_commands(g.u, g.dt, p)
    sb = w.starts - burn_steps
    x0 = burnin_states(g, sb, burn_steps, lag, p, guess)
    pred = to_pose(simulate(x0, sb, burn_steps + w.k_steps, lag, g.dt, p), p)[:, burn_steps:]
    return scored_errors(pred, w.measured())


def _mean_stiffness(p: ReferenceParams) -> dict:
    """Both axles at the load-weighted mean cornering stiffness per unit load (N/rad per N),
    peaks and shapes kept: the per-axle balance our nominal model (one C_alpha) does not have."""
    kf = p.front_peak * p.front_shape * p.front_stiffness_per_rad
    kr = p.rear_peak * p.rear_shape * p.rear_stiffness_per_rad
    mean = (kf * p.mass_front_kg + kr * p.mass_rear_kg) / (p.mass_front_kg + p.mass_rear_kg)
    return {"front_stiffness_per_rad": mean / (p.front_peak * p.front_shape),
            "rear_stiffness_per_rad": mean / (p.rear_peak * p.rear_shape)}


def _symmetric_map(p: ReferenceParams) -> dict:
    lim = 0.5 * (p.steer_limit_left_rad + p.steer_limit_right_rad)
    slope = p.steer_map_slope_rad
    return {"steer_limit_left_rad": lim, "steer_limit_right_rad": lim, "steer_slope_left": slope / lim,
            "steer_slope_right": slope / lim}


STEERING_DRAG_AT_MPS = 1.5
"""The speed (m/s) at which the authors' speed-dependent steering drag is taken as the catalogue's
constant one (as `dart_authors.yaml` compares it)."""


def axle_stiffness_n_per_rad(p: ReferenceParams) -> tuple[float, float]:
    """The magic-formula slopes at zero slip, `m_axle g D C B` (front, rear; N/rad)."""
    return (p.mass_front_kg * G_MPS2 * p.front_peak * p.front_shape * p.front_stiffness_per_rad,
            p.mass_rear_kg * G_MPS2 * p.rear_peak * p.rear_shape * p.rear_stiffness_per_rad)


def catalogue_effects(p: ReferenceParams) -> dict[str, dict[str, float]]:
    """The authors' model as catalogue entries (contracts section 3, `rover-sitl --effects`
    parameters), for our integrator with its nominal parameters refitted around them.

    Their map `L tanh(a (s + c))` is ours `L tanh(d / L)` with `d = K_delta s` and `K_delta = L a`
    (the two sides' `L a` differ by a few per cent; one K_delta takes their mean), so their
    command offset c is the trim offset `c L a`; each axle keeps its shape factor (`shape_c`,
    `shape_c_rear`) and the axles' slopes set `rear_bias`; the motor's fall-off speed is `a_m / b_m`;
    the steering drag is their `b_stfr (e_stfr + d_stfr (vx - 0.5))` at `STEERING_DRAG_AT_MPS`.
    Not carried over: the yaw offset (no catalogue entry), the negative quadratic friction (our
    nominal drag), the steering drag's speed dependence and straight-ahead part, and the
    steering lag (a nominal parameter: `catalogue_vehicle`)."""
    kf, kr = axle_stiffness_n_per_rad(p)
    return {
        "steering_asymmetric": {"delta_left_max_rad": p.steer_limit_left_rad,
                                "delta_right_max_rad": p.steer_limit_right_rad,
                                "trim_offset_rad": p.steer_offset * p.steer_map_slope_rad},
        "tire_pacejka": {"mu_front": p.front_peak, "mu_rear": p.rear_peak,
                         "shape_c": p.front_shape, "curvature_e": 0.0, "shape_c_rear": p.rear_shape},
        "tire_balance": {"rear_bias": (kr - kf) / (kr + kf)},
        "drivetrain": {"lag_s": p.throttle_lag_s, "v_free_mps": p.motor_gain_n / p.motor_falloff_n_s_per_m},
        "motor_force": {"gain_n_per_unit": p.motor_gain_n},
        "throttle_deadband": {"deadband_us": p.throttle_deadband},
        "rolling_friction": {"force_n": p.coulomb_n},
        "viscous_friction": {"coeff_n_s_per_m": p.linear_n_s_per_m},
        "steering_drag": {"force_n_per_rad": p.steering_drag_per_rad
                          * (p.steering_drag_n + p.steering_drag_speed_n_s_per_m * (STEERING_DRAG_AT_MPS - 0.5))},
        "marker_offset": {"forward_m": p.marker_ahead_of_cog_m, "left_m": p.marker_left_m},
    }


CATALOGUE_WHEEL_LAG_S = 0.005
"""Our wheel-speed actuator's lag when it stands for the authors' drivetrain (s): far below the
grid step, so the `drivetrain` lag (theirs) is the only one."""


def catalogue_vehicle(base, p: ReferenceParams):
    """`base` (a `VehicleParams`) with the authors' mass, yaw inertia and axle distances, and
    their values for our nominal parameters beside `catalogue_effects`: one C_alpha the mean of the
    axles' zero-slip slopes (`rear_bias` splits it), K_delta their map's mean slope, tau_delta
    their steering lag, the wheel-speed lag `CATALOGUE_WHEEL_LAG_S`, no quadratic drag (their
    small negative one is left out). C_sigma and K_omega do not act under `motor_force`."""
    kf, kr = axle_stiffness_n_per_rad(p)
    return dataclasses.replace(base, m=p.mass_kg, I_z=p.yaw_inertia_kg_m2, l_f=p.l_f_m, l_r=p.l_r_m,
                               C_alpha=0.5 * (kf + kr), K_delta=p.steer_map_slope_rad, tau_delta=p.steer_lag_s,
                               tau_omega=CATALOGUE_WHEEL_LAG_S, mu=0.0, steer_trim=0.0, throttle_trim=0.0)


def score_catalogue(g: GridLog, base, p: ReferenceParams, opts=None) -> dict:
    """All of the authors' values in our integrator (`catalogue_vehicle` with `catalogue_effects`,
    nothing fitted) on the held-out windows of `score_log`: {"rmse_xy", "rmse_yaw"}."""
    opts = opts or Options()
    ew, _ = held_out_windows(g, opts)
    sc = score(catalogue_vehicle(base, p), fixed_internal(catalogue_effects(p)), [ew], opts.burn_s)
    return {"rmse_xy": sc.rmse_xy, "rmse_yaw": sc.rmse_yaw}


ABLATIONS: dict[str, tuple[str, object]] = {
    "steering_drag": ("steering-induced drag removed (catalogue: steering_drag, on request)",
                      lambda p: {"steering_drag_per_rad": 0.0, "steering_drag_offset": 0.0}),
    "motor_falloff": ("motor fall-off with speed removed (catalogue: drivetrain.v_free_mps)",
                      lambda p: {"motor_falloff_n_s_per_m": 0.0}),
    "coulomb_friction": ("Coulomb rolling friction removed (catalogue: rolling_friction)",
                         lambda p: {"coulomb_n": 0.0}),
    "viscous_friction": ("linear + quadratic friction as one quadratic drag equal at 1.5 m/s (our nominal "
                         "mu vx|vx|; catalogue: viscous_friction, on request)",
                         lambda p: {"linear_n_s_per_m": 0.0,
                                    "quadratic_n_s2_per_m2": p.linear_n_s_per_m / 1.5 + p.quadratic_n_s2_per_m2}),
    "deadband": ("throttle dead band removed (catalogue: throttle_deadband)",
                 lambda p: {"throttle_deadband": 0.0}),
    "throttle_lag": ("throttle lag removed (catalogue: drivetrain.lag_s)",
                     lambda p: {"throttle_lag_s": 1e-3}),
    "steer_lag": ("steering lag removed (nominal: tau_delta)", lambda p: {"steer_lag_s": 1e-3}),
    "asymmetric_map": ("steering map made symmetric (mean limit and slope; catalogue: steering_asymmetric)",
                       _symmetric_map),
    "steer_offset": ("steering offset removed (catalogue: steering_offset / trim_offset_rad)",
                     lambda p: {"steer_offset": 0.0}),
    "pacejka": ("magic-formula tyres made linear at their zero-slip slope (catalogue: tire_pacejka)",
                lambda p: {"linear_tyres": True}),
    "axle_balance": ("both axles at one cornering stiffness per unit load (our nominal one C_alpha; "
                     "catalogue: tire_balance, on request)",
                     _mean_stiffness),
    "marker": ("Vicon point at the CoG, no yaw offset (catalogue: marker_offset)",
               lambda p: {"marker_ahead_of_rear_axle_m": p.l_r_m, "marker_left_m": 0.0,
                          "yaw_offset_rad": 0.0}),
}
"""Term -> (what the ablation does, params -> the fields it replaces)."""


def ablated(p: ReferenceParams, name: str) -> ReferenceParams:
    return dataclasses.replace(p, **ABLATIONS[name][1](p))


def score_log(g: GridLog, p: ReferenceParams, opts=None, ablations=tuple(ABLATIONS)) -> dict:
    """The model's held-out error on all of log `g` (the windows a pair validated on `g`
    scores: `core.held_out_windows`), and with each term of `ablations` ablated in turn:
    {"windows", "rmse_xy", "rmse_yaw", "ablations": {name: {"rmse_xy", "rmse_yaw"}}}."""
    opts = opts or Options()
    ew, _ = held_out_windows(g, opts)
    nb = int(round(opts.burn_s / g.dt)) if opts.burn_s > 0 else 0
    guess = burnin_guess(g, ew.starts - nb)
    sc = Score.of_errors(held_out_errors(ew, guess, p, nb))
    out = {"windows": int(ew.starts.size), "rmse_xy": sc.rmse_xy, "rmse_yaw": sc.rmse_yaw, "ablations": {}}
    for name in ablations:
        a = Score.of_errors(held_out_errors(ew, guess, ablated(p, name), nb))
        out["ablations"][name] = {"rmse_xy": a.rmse_xy, "rmse_yaw": a.rmse_yaw}
    return out
