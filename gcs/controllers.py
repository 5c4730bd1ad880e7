"""Geometric path-tracking controllers (thesis 2.4): pure pursuit, Stanley, our `stanley_robust`.

Pure functions, batched over B vehicles/trials:

    command, ctrl_state = step(ctrl_state, estimate, path, params)

- `estimate` (B, 3) ``[x, y, yaw]`` of the CoG (what the filters estimate: the mocap pose);
- `command` is ``(delta_rad, v_mps)``, two (B,) arrays (steering angle left +, speed);
- `ctrl_state` is a frozen `CtrlState` (progress along the path, previous estimate, ...) or
  None on the first call (then the progress is found by a global projection).

The live GCS calls it once per frame with B = 1::

    spec = CONTROLLERS["stanley"]
    params = controller_params("stanley", load_vehicle())   # geometry from the profile
    state = None
    (delta, v), state = spec.step(state, est[None, :], path, params)   # each control tick
    delta, v = float(delta[0]), float(v[0])
    done = is_done(state, path)

Sign conventions are made consistent here (the thesis's eq. 2.58 leaves them implicit):
``e`` is the signed lateral offset of the control point from the path, positive LEFT of the path
direction (`gcs.paths.project`); the path lies at ``-e`` in the vehicle's lateral direction, so
steering left (delta > 0) reduces a negative e.

Progress (`CtrlState.s_m`) is searched only around its previous value (`gcs.paths.project`), and
the look-ahead point is searched ahead of it, so the goal never jumps back where the path passes
near itself (figure-eight crossing, hairpins).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple, Optional

import numpy as np

from rover_common.config import field_range, from_mapping

from .paths import Path, project, wrap_angle


@dataclass(frozen=True)
class CtrlState:
    """Controller memory (batched). s_m: progress (m) of the control point's projection;
    prev_pose: last estimate (B, 3) or None; goal: last goal/foot point (B, 2) (diagnostics);
    lateral_m / heading_err_rad: last errors at the control point (diagnostics); delta_prev_rad:
    last steering command; yaw_rate_rad_s: filtered yaw rate from successive estimates."""

    s_m: np.ndarray
    prev_pose: Optional[np.ndarray] = None
    goal: Optional[np.ndarray] = None
    lateral_m: Optional[np.ndarray] = None
    heading_err_rad: Optional[np.ndarray] = None
    delta_prev_rad: Optional[np.ndarray] = None
    yaw_rate_rad_s: Optional[np.ndarray] = None


@dataclass(frozen=True)
class PurePursuitParams:
    """Pure pursuit (thesis 2.4.1). lookahead_m: l_d (Table 6.2: 0.1 m; Table 6.1 best 0.5 m);
    l_r_m/wheelbase_m from the vehicle profile; v_ref_mps: commanded speed; delta_max_rad:
    steering clamp (the rover's full lock)."""

    lookahead_m: float = field_range(0.0, None, lo_open=True, default=0.1)
    v_ref_mps: float = field_range(0.0, None, default=0.4)
    l_r_m: float = field_range(0.0, None, default=0.11)
    wheelbase_m: float = field_range(0.0, None, lo_open=True, default=0.3314)
    delta_max_rad: float = field_range(0.0, 1.5, lo_open=True, default=0.35)
    dt_s: float = field_range(0.0, None, lo_open=True, default=0.1)
    """Control period (s): bounds how far the progress may advance per step."""


@dataclass(frozen=True)
class StanleyParams:
    """Stanley (thesis 2.4.2). gain: k_c (Table 6.2: 1.0); softening_mps: k_s added to the
    speed in eq. 2.61's denominator (no blow-up at low speed); l_f_m from the profile."""

    gain: float = field_range(0.0, None, default=1.0)
    softening_mps: float = field_range(0.0, None, lo_open=True, default=0.1)
    v_ref_mps: float = field_range(0.0, None, default=0.4)
    l_f_m: float = field_range(0.0, None, default=0.2214)
    wheelbase_m: float = field_range(0.0, None, lo_open=True, default=0.3314)
    delta_max_rad: float = field_range(0.0, 1.5, lo_open=True, default=0.35)
    dt_s: float = field_range(0.0, None, lo_open=True, default=0.1)


@dataclass(frozen=True)
class StanleyRobustParams:
    """`stanley_robust` (ours, beyond the thesis): Stanley on a jump-limited estimate.

    Not in the default grid: the filters already remove the outliers it is meant to absorb,
    and `rover-gcs bench tracking --controllers stanley,stanley_robust` compares the two
    (docs/RESULTS.md).

    max_jump_m / max_yaw_jump_rad: per-step limits on how far the estimate used may move away
    from the pose dead-reckoned (kinematic bicycle, previous command) from the previous one;
    smooth: steering low-pass ``delta <- smooth*delta_prev + (1-smooth)*delta`` (0 = off);
    preview_s: path heading taken this far ahead (compensates the 0.1 s command hold);
    yaw_rate_gain: damping of the yaw rate seen in successive estimates (rad per rad/s)."""

    gain: float = field_range(0.0, None, default=1.0)
    softening_mps: float = field_range(0.0, None, lo_open=True, default=0.1)
    max_jump_m: float = field_range(0.0, None, lo_open=True, default=0.03)
    max_yaw_jump_rad: float = field_range(0.0, None, lo_open=True, default=0.05)
    smooth: float = field_range(0.0, 1.0, hi_open=True, default=0.3)
    preview_s: float = field_range(0.0, None, default=0.1)
    yaw_rate_gain: float = field_range(0.0, None, default=0.0)
    v_ref_mps: float = field_range(0.0, None, default=0.4)
    l_f_m: float = field_range(0.0, None, default=0.2214)
    wheelbase_m: float = field_range(0.0, None, lo_open=True, default=0.3314)
    delta_max_rad: float = field_range(0.0, 1.5, lo_open=True, default=0.35)
    dt_s: float = field_range(0.0, None, lo_open=True, default=0.1)


def _offset_point(est: np.ndarray, forward_m: float) -> np.ndarray:
    c, s = np.cos(est[:, 2]), np.sin(est[:, 2])
    return np.stack([est[:, 0] + forward_m * c, est[:, 1] + forward_m * s], axis=1)


def _progress(state: Optional[CtrlState], pt: np.ndarray, path: Path, v_ref: float, dt: float):
    hint = None if state is None else state.s_m
    ahead = max(0.5, 4.0 * v_ref * dt + 0.2)
    return project(path, pt, s_hint=hint, back_m=0.3, ahead_m=ahead)


def init_state(estimate, path: Path) -> CtrlState:
    """Initial controller state: progress from a global projection of the CoG estimate."""
    est = np.atleast_2d(np.asarray(estimate, dtype=float))
    pr = project(path, est[:, :2])
    return CtrlState(s_m=pr.s_m)


def is_done(state: Optional[CtrlState], path: Path, margin_m: float = 0.05) -> np.ndarray:
    """(B,) True where an open path's end is reached (closed paths never end)."""
    if state is None:
        return np.zeros(0, dtype=bool)
    if path.closed:
        return np.zeros_like(state.s_m, dtype=bool)
    return state.s_m >= path.length - margin_m


def _clean(estimate, state: Optional[CtrlState]) -> np.ndarray:
    est = np.atleast_2d(np.asarray(estimate, dtype=float)).copy()
    bad = ~np.all(np.isfinite(est), axis=1)
    if bad.any():  # keep the last good estimate (a NaN pose must not poison the controller)
        if state is not None and state.prev_pose is not None:
            est[bad] = state.prev_pose[bad]
        else:
            est[bad] = 0.0
    return est


def lookahead_point(path: Path, pt: np.ndarray, s0: np.ndarray, l_d: float, yaw_rad=None):
    """Goal point of pure pursuit (thesis 2.4.1 rules) for control points pt (B, 2).

    Walking the path ahead of the progress `s0` (B,) (never behind it), the goal is where the
    path first leaves the circle of radius ``l_d`` about the control point (exact
    segment-circle intersection): a point within ``l_d``, ahead, and as close to ``l_d`` as the
    path allows. When no path point ahead is within ``l_d`` (vehicle far off the path) the point
    ahead closest to the vehicle is the goal; with `yaw_rad` (B,) only points in front of the
    control point count for that fallback (rule 2: aligned with the moving direction), so a
    vehicle knocked off by more than ``l_d`` heads for the path ahead instead of circling a goal
    beside it. At an open path's end, its last point. The search covers ``3 l_d + 0.5 m`` of
    arc. Returns goal (B, 2) and its arc length (B,).
    """
    seg = path.segments()
    bsz = pt.shape[0]
    m_all = len(seg["s0"])
    s0 = np.asarray(s0, dtype=float)
    if path.closed:
        s0 = np.mod(s0, path.length)
    i0 = np.clip(np.searchsorted(seg["s0"], s0, side="right") - 1, 0, m_all - 1)
    ds_min = float(np.min(seg["len"]))
    w = int(math.ceil((3.0 * l_d + 0.5) / ds_min)) + 2
    k = i0[:, None] + 1 + np.arange(w)[None, :]                # waypoint indices ahead
    if path.closed:
        s_k = seg["s0"][i0][:, None] + np.cumsum(seg["len"][np.mod(k - 1, m_all)], axis=1)
        k = np.mod(k, path.n)
        valid = np.ones_like(k, dtype=bool)
    else:
        valid = k <= path.n - 1
        k = np.minimum(k, path.n - 1)
        s_k = path.s[k]
    foot, _ = path.point_at(s0)
    q = np.concatenate([foot[:, None, :], path.xy[k]], axis=1)  # (B, W+1, 2)
    sq = np.concatenate([s0[:, None], s_k], axis=1)
    valid = np.concatenate([np.ones((bsz, 1), bool), valid], axis=1)
    d = np.hypot(q[..., 0] - pt[:, None, 0], q[..., 1] - pt[:, None, 1])
    inside = (d <= l_d) & valid
    exit_ = inside[:, :-1] & ~inside[:, 1:] & valid[:, 1:]
    has_exit = exit_.any(axis=1)
    j = np.argmax(exit_, axis=1)
    b = np.arange(bsz)
    a = q[b, j]
    e = q[b, j + 1]
    f = a - pt
    g = e - a
    qa = np.maximum(np.einsum("bk,bk->b", g, g), 1e-12)
    qb = 2 * np.einsum("bk,bk->b", f, g)
    qc = np.einsum("bk,bk->b", f, f) - l_d * l_d
    disc = np.maximum(qb * qb - 4 * qa * qc, 0.0)
    tau = np.clip((-qb + np.sqrt(disc)) / (2 * qa), 0.0, 1.0)
    goal = a + tau[:, None] * g
    s_goal = sq[b, j] + tau * (sq[b, j + 1] - sq[b, j])
    # no exit: all inside up to the end (open path end) -> last valid point;
    # never inside -> the point ahead closest to the vehicle
    last = np.max(np.where(valid, np.arange(w + 1)[None, :], 0), axis=1)
    any_in = inside.any(axis=1)
    dv = np.where(valid, d, np.inf)
    if yaw_rad is not None:
        c, sn = np.cos(yaw_rad)[:, None], np.sin(yaw_rad)[:, None]
        front = ((q[..., 0] - pt[:, None, 0]) * c + (q[..., 1] - pt[:, None, 1]) * sn) > 0
        dv_f = np.where(front, dv, np.inf)
        dv = np.where(np.isfinite(dv_f).any(axis=1)[:, None], dv_f, dv)
    jc = np.argmin(dv, axis=1)
    jn = np.where(any_in, last, jc)
    goal = np.where(has_exit[:, None], goal, q[b, jn])
    s_goal = np.where(has_exit, s_goal, sq[b, jn])
    if path.closed:
        s_goal = np.mod(s_goal, path.length)
    return goal, s_goal


def pure_pursuit_step(state: Optional[CtrlState], estimate, path: Path,
                      params: PurePursuitParams):
    """Pure pursuit, eq. 2.56-2.59, rear-axle control point.

    ``y_e`` (eq. 2.58) is the goal's lateral coordinate in the vehicle frame (left +) and the
    arc through the goal has curvature ``2 y_e / d^2`` with d the distance to the goal (= l_d
    when the goal lies on the look-ahead circle), so ``delta = atan(2 y_e L / d^2)`` (eq. 2.59).
    """
    est = _clean(estimate, state)
    rear = _offset_point(est, -params.l_r_m)
    pr = _progress(state, rear, path, params.v_ref_mps, params.dt_s)
    goal, _ = lookahead_point(path, rear, pr.s_m, params.lookahead_m, est[:, 2])
    dx, dy = goal[:, 0] - rear[:, 0], goal[:, 1] - rear[:, 1]
    c, s = np.cos(est[:, 2]), np.sin(est[:, 2])
    y_e = -s * dx + c * dy
    d2 = np.maximum(dx * dx + dy * dy, 1e-6)
    delta = np.arctan(2.0 * y_e * params.wheelbase_m / d2)
    delta = np.clip(delta, -params.delta_max_rad, params.delta_max_rad)
    v = np.full(est.shape[0], params.v_ref_mps)
    new = CtrlState(s_m=pr.s_m, prev_pose=est, goal=goal, lateral_m=pr.lateral_m,
                    heading_err_rad=wrap_angle(pr.heading - est[:, 2]), delta_prev_rad=delta)
    return (delta, v), new


def stanley_step(state: Optional[CtrlState], estimate, path: Path, params: StanleyParams):
    """Stanley, eq. 2.60-2.61, front-axle control point:
    ``delta = wrap(Psi_path - Psi_v) + atan(-k_c e / (k_s + v))`` with e the front axle's signed
    lateral offset (left +) and v the commanded speed (the pose estimate carries no speed;
    `v_ref` is the constant-throttle steady speed); k_s softens low speeds."""
    est = _clean(estimate, state)
    front = _offset_point(est, params.l_f_m)
    pr = _progress(state, front, path, params.v_ref_mps, params.dt_s)
    psi_e = wrap_angle(pr.heading - est[:, 2])
    delta = psi_e + np.arctan(-params.gain * pr.lateral_m / (params.softening_mps + params.v_ref_mps))
    delta = np.clip(delta, -params.delta_max_rad, params.delta_max_rad)
    v = np.full(est.shape[0], params.v_ref_mps)
    new = CtrlState(s_m=pr.s_m, prev_pose=est, goal=pr.foot, lateral_m=pr.lateral_m,
                    heading_err_rad=psi_e, delta_prev_rad=delta)
    return (delta, v), new


def stanley_robust_step(state: Optional[CtrlState], estimate, path: Path,
                       params: StanleyRobustParams):
    """`stanley_robust`: eq. 2.60-2.61 (front axle) on a jump-limited estimate.

    The estimate used is ``pred + clip(estimate - pred)`` with ``pred`` the previous used pose
    moved one step by the kinematic bicycle under the previous command: a filter's estimate
    knocked by an outlier or a stale reconnection frame moves the controller's pose by at most
    `max_jump_m` / `max_yaw_jump_rad` per step, while a persistent shift is still followed
    (at that rate), so it can never lock out. Then Stanley with the path heading previewed
    `preview_s` ahead, optional yaw-rate damping, and a steering low-pass.
    """
    est = _clean(estimate, state)
    L = params.wheelbase_m
    v_ref = params.v_ref_mps
    dt = params.dt_s
    r_hat = np.zeros(est.shape[0])
    if state is not None and state.prev_pose is not None and state.delta_prev_rad is not None:
        prev = state.prev_pose
        yaw_p = prev[:, 2]
        # CoG kinematics of the bicycle: speed direction yaw + beta, yaw rate v cos(beta) tan(d)/L
        beta = np.arctan((L - params.l_f_m) / L * np.tan(state.delta_prev_rad))  # l_r / L
        pred = np.stack([prev[:, 0] + v_ref * dt * np.cos(yaw_p + beta),
                         prev[:, 1] + v_ref * dt * np.sin(yaw_p + beta),
                         yaw_p + v_ref * dt * np.cos(beta) * np.tan(state.delta_prev_rad) / L], 1)
        dxy = est[:, :2] - pred[:, :2]
        n = np.hypot(dxy[:, 0], dxy[:, 1])
        scale = np.minimum(1.0, params.max_jump_m / np.maximum(n, 1e-12))
        dyaw = np.clip(wrap_angle(est[:, 2] - pred[:, 2]), -params.max_yaw_jump_rad,
                       params.max_yaw_jump_rad)
        est = np.stack([pred[:, 0] + scale * dxy[:, 0], pred[:, 1] + scale * dxy[:, 1],
                        wrap_angle(pred[:, 2] + dyaw)], axis=1)
        r_hat = wrap_angle(est[:, 2] - yaw_p) / dt
    front = _offset_point(est, params.l_f_m)
    pr = _progress(state, front, path, v_ref, dt)
    if params.preview_s > 0:
        _, h_prev = path.point_at(pr.s_m + v_ref * params.preview_s)
    else:
        h_prev = pr.heading
    psi_e = wrap_angle(h_prev - est[:, 2])
    delta = psi_e + np.arctan(-params.gain * pr.lateral_m / (params.softening_mps + v_ref))
    if params.yaw_rate_gain > 0:
        delta = delta - params.yaw_rate_gain * (r_hat - v_ref * path.curvature_at(pr.s_m))
    if state is not None and state.delta_prev_rad is not None and params.smooth > 0:
        delta = params.smooth * state.delta_prev_rad + (1 - params.smooth) * delta
    delta = np.clip(delta, -params.delta_max_rad, params.delta_max_rad)
    v = np.full(est.shape[0], v_ref)
    new = CtrlState(s_m=pr.s_m, prev_pose=est, goal=pr.foot, lateral_m=pr.lateral_m,
                    heading_err_rad=psi_e, delta_prev_rad=delta, yaw_rate_rad_s=r_hat)
    return (delta, v), new


class ControllerSpec(NamedTuple):
    """A registered controller: `step(ctrl_state, estimate, path, params)` and its params class."""

    name: str
    step: Callable[..., Any]
    params_cls: type
    summary: str


CONTROLLERS: dict[str, ControllerSpec] = {
    "pure_pursuit": ControllerSpec("pure_pursuit", pure_pursuit_step, PurePursuitParams,
                                   "pure pursuit, rear axle, look-ahead l_d (thesis 2.4.1)"),
    "stanley": ControllerSpec("stanley", stanley_step, StanleyParams,
                              "Stanley, front axle, lateral gain k_c (thesis 2.4.2)"),
    "stanley_robust": ControllerSpec("stanley_robust", stanley_robust_step, StanleyRobustParams,
                                     "Stanley on a jump-limited estimate, smoothed (ours)"),
}

SWEEP_PARAM = {"pure_pursuit": "lookahead_m", "stanley": "gain", "stanley_robust": "gain"}
"""The hyper-parameter each controller's Table 6.1 sweep varies."""


def get(name: str) -> ControllerSpec:
    """Registry lookup with a clear error."""
    try:
        return CONTROLLERS[name]
    except KeyError:
        from rover_common.config import ConfigError

        raise ConfigError(f"unknown controller '{name}' (available: {', '.join(CONTROLLERS)})") from None


def controller_params(name: str, vehicle=None, overrides: Optional[dict] = None, **kw):
    """Frozen params for controller `name` with geometry (l_f, l_r, L) and the steering clamp
    from `vehicle` (a `VehicleParams`; default `load_vehicle()`), plus overrides (validated,
    unknown keys are errors). Defaults are thesis Table 6.2 (l_d = 0.1 m, k_c = 1.0)."""
    from rover_model.vehicle import load_vehicle

    spec = get(name)
    veh = vehicle if vehicle is not None else load_vehicle()
    fields = {f.name for f in dataclasses.fields(spec.params_cls)}
    geo: dict[str, Any] = {"wheelbase_m": veh.l_f + veh.l_r, "delta_max_rad": _full_lock(veh)}
    if "l_r_m" in fields:
        geo["l_r_m"] = veh.l_r
    if "l_f_m" in fields:
        geo["l_f_m"] = veh.l_f
    data = {**geo, **(overrides or {}), **kw}
    return from_mapping(spec.params_cls, data)


def _full_lock(veh) -> float:
    """Effective steering angle (rad) at the profile's PWM limit (the steady-state map)."""
    span = min(veh.steer_max - veh.steer_trim, veh.steer_trim - veh.steer_min)
    return float(min(1.2, abs(veh.K_delta) * span))


def load_controller(name_or_path: str, vehicle=None, overrides: Optional[dict] = None):
    """(spec, params) from a registry name (Table 6.2 defaults), a name in
    `config/controllers/`, or a YAML file ``controller: {name: ..., params: {...}}``; unknown
    keys are errors naming the file. For the GCS's ``--controller``/``--config``."""
    from pathlib import Path as _P

    from rover_common.config import CONFIG_DIR, ConfigError, load_yaml

    p = _P(name_or_path)
    if p.suffix not in (".yaml", ".yml") and "/" not in str(name_or_path):
        if name_or_path in CONTROLLERS and not (CONFIG_DIR / "controllers" / f"{p}.yaml").exists():
            return get(name_or_path), controller_params(name_or_path, vehicle, overrides)
        p = CONFIG_DIR / "controllers" / f"{name_or_path}.yaml"
        if not p.exists():
            raise ConfigError(f"unknown controller '{name_or_path}' "
                              f"(available: {', '.join(CONTROLLERS)}; or a YAML file)")
    data = load_yaml(p)
    if not isinstance(data, dict) or not isinstance(data.get("controller"), dict):
        raise ConfigError(f"{p}: missing top-level key 'controller'")
    sec = data["controller"]
    unknown = set(sec) - {"name", "params"}
    if unknown:
        raise ConfigError(f"{p}: unknown key 'controller.{sorted(unknown)[0]}' (allowed: name, params)")
    name = sec.get("name")
    if name not in CONTROLLERS:
        raise ConfigError(f"{p}: key 'controller.name': must be one of {list(CONTROLLERS)}, got {name!r}")
    try:
        params = controller_params(name, vehicle, {**(sec.get("params") or {}), **(overrides or {})})
    except ConfigError as e:
        raise ConfigError(f"{p}: controller.params: {e}") from None
    return get(name), params
