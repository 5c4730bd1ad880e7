"""The RC vehicle models (contracts section 2) and the one integrator everything uses.

Pure functions of (state, input, params): no I/O, no clocks. Every integration of the RC
dynamic model (the SITL, the datasets, sysid, the diagnosis, the benches, `simulate`) goes
through `rc_dynamic_step`, `rc_dynamic_step_scalar`, `step_from_targets`, `simulate_grid`
or `simulate_log`, which run one compiled kernel (`rover_model._kernel`, numba). The
formulas, the substep rule and the low-speed treatment are documented in the numpy
reference, `rover_model.dynamics_ref`, which the kernel is tested against.

State (`vehicle.STATE_NAMES`): ``[x, y, yaw, vx, vy, yaw_rate, wheel_speed, steer]``.
Input: ``[steer_pwm, throttle_pwm]`` (us, or normalized units for `input_units: normalized`).

Substeps: every vehicle of a batch gets the substep count and steering-transient substep that
the stiffness rule asks for on its own state (what the reference does for a batch of one), so
a vehicle at standstill does not make the others take its short substeps. A caller that needs
a fixed schedule (a fit) passes `n_substeps` (an int, or one per vehicle) and `transient`.

`BACKEND` is "numba", or "numpy" (the reference) where numba cannot be imported; parameters
or effects that no packed float array can hold (an effect parameter given as an array) also
run on the reference.
"""
from __future__ import annotations

import importlib.util
import math

import numpy as np

from rover_common.mathns import FLOAT as _FLOAT

from . import dynamics_ref as _ref
from .dynamics_ref import (  # noqa: F401  (the model's helpers, shared with the reference)
    TAU_KIN_S, _blend_peak_speed, _derivatives, actuator_targets, delayed_command,
    kinematic_bicycle_step, kinematic_circle_radius, lagged_throttle, local_rate, observe_pose,
    pose_stream, substeps_for, tyre_rate)
from .effects import NO_EFFECTS, Effects
from .vehicle import VehicleParams

H_MAX_S = _ref.H_MAX_S
"""Longest RK4 body substep (s); read at every call (a test halves it)."""
PARALLEL_MIN_VEHICLES = 8192
"""Batches at least this large are split over numba's threads (both cores). Smaller ones run on
the calling thread: on a shared machine (or beside other worker processes) the threads'
hand-over costs more than it gains for a few thousand vehicles."""
PARALLEL_MIN_WORK = 50_000
"""Grid runs of at least this many vehicle-steps (and `PARALLEL_MIN_GRID_VEHICLES` vehicles)
are split over the threads: such a run takes tens of milliseconds on one thread, far more than
the threads' hand-over, and the split changes no result (each vehicle runs on one thread)."""
PARALLEL_MIN_GRID_VEHICLES = 16
"""Fewest vehicles of a grid run split over the threads."""

# numba is a dependency; the reference serves where it is not installed. Importing numba
# takes about a second, so it happens at the first integration, not at import.
BACKEND = "numba" if importlib.util.find_spec("numba") is not None else "numpy"

_K = None


def _kernel():
    global _K
    if _K is None:
        from . import _kernel as k
        _K = k
    return _K


def load_kernel() -> None:
    """Import the compiled kernel now (numba's set-up, about a second), without compiling or
    loading an entry point. A process that starts threads calls it first: the set-up leaves out
    numba's optional imports only while the process has one thread (`_kernel`)."""
    if BACKEND == "numba":
        _kernel()


# --- parameter packing -------------------------------------------------------------------------

_PARAM_FIELDS = ("m", None, "l_f", "l_r", "C_alpha", "C_sigma", "mu", "K_delta", "K_omega",
                 "tau_delta", "tau_omega", "r_wheel", "steer_trim", "throttle_trim",
                 "steer_sign", "v_slip_min", "v_kin_lo", "v_kin_hi", None)
_EFFECT_FIELDS = ("rate_rad_s", "delta_max_rad", "offset_rad", "deadband_us", "rate_per_s",
                  "force_max_n", "delta_left_max_rad", "delta_right_max_rad", "trim_offset_rad",
                  "mu_front", "mu_rear", "shape_c", "curvature_e", "lag_s", "v_free_mps",
                  "force_n", "gain_n_per_unit", "force_n_per_rad", "coeff_n_s_per_m", "rear_bias",
                  "shape_c_rear")
_PACKED: dict = {}
_LAST: tuple = (None, None, None)  # the last pair packed: the SITL's every call
_LAST_ROW: list = [None, None, None, None]  # the scalar path's: params, effects, row, e


def _param_columns(params: VehicleParams):
    cols = [getattr(params, f) if f else None for f in _PARAM_FIELDS]
    cols[1] = params.inertia
    cols[18] = _blend_peak_speed(params.v_kin_lo, params.v_kin_hi) \
        if np.ndim(params.v_kin_lo) == 0 and np.ndim(params.v_kin_hi) == 0 else None
    return cols


def _pack(params: VehicleParams, effects: Effects):
    """(P (1, NP) or None when some field is an array, the array-valued columns' shapes,
    e (NE,) or None when an effect parameter is an array). Cached per object pair."""
    global _LAST
    last = _LAST
    if last[0] is params and last[1] is effects:
        return last[2]
    key = (id(params), id(effects))
    hit = _PACKED.get(key)
    if hit is not None and hit[0] is params and hit[1] is effects:
        _LAST = hit
        return hit[2]
    cols = _param_columns(params)
    shapes = [np.shape(c) for c in cols if c is not None and np.ndim(c) > 0]
    if cols[18] is None:
        shapes.append(None)  # an array blend band: no packing
    P = None
    if not shapes:
        P = np.array([cols], dtype=float)
    ev = [getattr(effects, f) for f in _EFFECT_FIELDS]
    e = np.array(ev, dtype=float) if all(np.ndim(v) == 0 for v in ev) else None
    res = (P, tuple(shapes), e)
    if len(_PACKED) > 64:
        _PACKED.clear()
    _PACKED[key] = _LAST = (params, effects, res)
    return res


_TABLE: list = [None, None, None]  # params, its row table, the table's index array


def _pack_batch(params: VehicleParams, shape: tuple) -> np.ndarray:
    """(V, NP) rows for array-valued parameters broadcast to the batch `shape`.

    The distinct rows (one per element of the parameters' own broadcast shape, e.g. (B, 1))
    are packed once per parameter object; each call only gathers them for its batch."""
    if _TABLE[0] is params:
        table, idx = _TABLE[1], _TABLE[2]
    else:
        cols = _param_columns(params)
        pshape = np.broadcast_shapes(*(np.shape(c) for c in cols))
        table = np.empty((int(np.prod(pshape)), len(cols)))
        for j, c in enumerate(cols):
            table[:, j] = np.broadcast_to(np.asarray(c, dtype=float), pshape).reshape(-1)
        idx = np.arange(table.shape[0]).reshape(pshape)
        _TABLE[:] = [params, table, idx]
    return table[np.broadcast_to(idx, shape).reshape(-1)]


def _flat(a: np.ndarray, shape: tuple) -> np.ndarray:
    """`a` broadcast to `shape` as a writable C-contiguous array (no copy when it already is
    one). Read-only arrays are copied too: numba compiles (and caches) one more variant of an
    entry point for each read-only argument."""
    if a.shape != shape:
        a = np.broadcast_to(a, shape)
    if a.flags.c_contiguous and a.flags.writeable:
        return a
    return np.array(a, order="C")


def _packed_for(params, effects, *shapes):
    """(P, e, batch shape) or None when the reference must serve."""
    if BACKEND != "numba":
        return None
    P, pshapes, e = _pack(params, effects)
    if e is None or None in pshapes:
        return None
    batch = np.broadcast_shapes(*shapes, *pshapes)
    if P is None:
        P = _pack_batch(params, batch)
    return P, e, batch


def _threads(v: int, work: int | None = None) -> int:
    """Threads for a batch of `v` vehicles (`work` vehicle-steps on a grid)."""
    if (v < PARALLEL_MIN_VEHICLES) if work is None else \
            (v < PARALLEL_MIN_GRID_VEHICLES or work < PARALLEL_MIN_WORK):
        return 1
    return max(1, min(int(_kernel().num_threads()), v))


_RULE = np.zeros(1, dtype=np.int64)  # "the stiffness rule per vehicle" (read only)


def _n_fixed(n_substeps, batch) -> np.ndarray:
    if n_substeps is None:
        return _RULE
    if np.ndim(n_substeps) == 0:
        return np.array([int(n_substeps)], dtype=np.int64)
    # a writable copy (see `_flat`)
    return np.array(np.broadcast_to(np.asarray(n_substeps, dtype=np.int64), batch).reshape(-1),
                    order="C")


def _trans(transient) -> int:
    return -1 if transient is None else (1 if transient else 0)


def substeps_each(dt_s: float, vx, rw, params: VehicleParams) -> np.ndarray:
    """RK4 substeps per `dt_s` step that the stiffness rule asks for, one per element of the
    broadcast of vx (m/s), rw (m/s) and any array-valued parameters: the per-vehicle
    counts `simulate_grid` / `step_from_targets` accept as `n_substeps`."""
    rate = local_rate(np.asarray(vx, float), np.asarray(rw, float), params, np)
    h = np.minimum(H_MAX_S, _ref._STIFF_GAIN / rate)
    return np.maximum(1, np.ceil(dt_s / h - 1e-9)).astype(np.int64)


# --- the public integrators --------------------------------------------------------------------

def rc_dynamic_step(state, u, dt_s: float, params: VehicleParams,
                    effects: Effects = NO_EFFECTS, t_s: float = 0.0,
                    n_substeps=None, transient: bool | None = None) -> np.ndarray:
    """Advance the RC dynamic model (thesis eq. 3.8) by `dt_s` under a held input.

    state: (..., 8); u: (..., 2) ``[steer_pwm, throttle_pwm]``; returns the new state (..., 8).
    `t_s` is the time since the log/run start (used by `battery_sag` only). The `latency`
    effect and the `drivetrain` lag are the caller's: pass the command in effect
    (`delayed_command`, `lagged_throttle`, `simulate_grid`), and the poses of
    `pose_time_offset` come from `pose_stream`.
    `n_substeps` (int, or one per vehicle) and `transient` fix the substep schedule (see
    `step_from_targets`).
    """
    if (n_substeps is None and transient is None and BACKEND == "numba" and dt_s > 0
            and type(state) is np.ndarray and type(u) is np.ndarray and state.ndim == 2
            and state.shape[1] == 8 and u.shape == (state.shape[0], 2)
            and state.dtype == np.float64 and u.dtype == np.float64
            and state.flags.c_contiguous and u.flags.c_contiguous
            and state.shape[0] < PARALLEL_MIN_VEHICLES):
        # the common call, (V, 8) states and (V, 2) commands: no broadcasting or copies
        P, pshapes, e = _pack(params, effects)
        if P is not None and e is not None:
            return _kernel().step_commands(state, u, float(dt_s), float(t_s), P, e, _RULE, -1,
                                           H_MAX_S)
    state = np.asarray(state, dtype=float)
    u = np.asarray(u, dtype=float)
    if dt_s <= 0:
        return state.copy()
    pk = _packed_for(params, effects, state.shape[:-1], u.shape[:-1])
    if pk is None:
        return _ref.rc_dynamic_step(state, u, dt_s, params, effects, t_s, n_substeps, transient)
    P, e, batch = pk
    xs = _flat(state, batch + (8,)).reshape(-1, 8)
    us = _flat(u, batch + (2,)).reshape(-1, 2)
    out = _step(_kernel(), xs, None, us, None, dt_s, t_s, P, e, _n_fixed(n_substeps, batch),
                _trans(transient))
    return out.reshape(batch + (8,))


def _step(K, xs, d_tgt, us, w_tgt, dt_s, t_s, P, e, nf, tr):
    """The kernel call for commands `us` (d_tgt None) or for targets."""
    nt = _threads(xs.shape[0])
    if d_tgt is None:
        if nt == 1:
            return K.step_commands(xs, us, float(dt_s), float(t_s), P, e, nf, tr, H_MAX_S)
        return K.step_commands_par(xs, us, float(dt_s), float(t_s), P, e, nf, tr, H_MAX_S, nt)
    if nt == 1:
        return K.step_targets(xs, d_tgt, w_tgt, float(dt_s), P, e, nf, tr, H_MAX_S)
    return K.step_targets_par(xs, d_tgt, w_tgt, float(dt_s), P, e, nf, tr, H_MAX_S, nt)


def step_from_targets(state, d_tgt, w_tgt, dt_s: float, params: VehicleParams,
                      effects: Effects = NO_EFFECTS, n_substeps=None,
                      transient: bool | None = None) -> np.ndarray:
    """`rc_dynamic_step` given the actuator targets (rad, rad/s) instead of the commands.

    For callers that transform the commands themselves (the diagnosis fits effect parameters
    per window). `n_substeps` (uniform RK4 substeps after any steering transient; an int or
    one per vehicle) defaults to the stiffness rule on each vehicle's state; `transient`
    (whether the first substep covers a steering transient) defaults to "this vehicle's
    steering is away from its target". A fit passes both, so its cost does not jump where
    the state-dependent rule switches.
    """
    state = np.asarray(state, dtype=float)
    d_tgt = np.asarray(d_tgt, dtype=float)
    w_tgt = np.asarray(w_tgt, dtype=float)
    pk = _packed_for(params, effects, state.shape[:-1], d_tgt.shape, w_tgt.shape)
    if pk is None:
        return _ref.step_from_targets(state, d_tgt, w_tgt, dt_s, params, effects, n_substeps,
                                      transient)
    P, e, batch = pk
    xs = _flat(state, batch + (8,)).reshape(-1, 8)
    d = _flat(d_tgt, batch).reshape(-1)
    w = _flat(w_tgt, batch).reshape(-1)
    out = _step(_kernel(), xs, d, None, w, dt_s, 0.0, P, e, _n_fixed(n_substeps, batch),
                _trans(transient))
    return out.reshape(batch + (8,))


def rc_dynamic_step_scalar(state: tuple, steer_u: float, throttle_u: float, dt_s: float,
                           params: VehicleParams, effects: Effects = NO_EFFECTS,
                           t_s: float = 0.0) -> tuple:
    """`rc_dynamic_step` for one vehicle with plain floats (the SITL's 200+ Hz physics)."""
    if dt_s <= 0:
        return tuple(state)
    if BACKEND == "numba":
        last = _LAST_ROW
        if last[0] is params and last[1] is effects:
            row, e = last[2], last[3]
        else:
            P, _shapes, e = _pack(params, effects)
            row = P[0] if P is not None and e is not None else None
            _LAST_ROW[:] = [params, effects, row, e]
        if row is not None:
            if type(state) is not tuple or len(state) != 8:
                state = tuple(float(v) for v in state)
            return (_K or _kernel()).step_scalar(state, float(steer_u), float(throttle_u),
                                                 float(dt_s), float(t_s), row, e, H_MAX_S)
    return _ref.rc_dynamic_step_scalar(state, steer_u, throttle_u, dt_s, params, effects, t_s)


def simulate_grid(x0, u, dt_s: float, params: VehicleParams, effects: Effects = NO_EFFECTS,
                  t0_s: float = 0.0, u_before=None, n_substeps=None,
                  command_transients: bool = False) -> np.ndarray:
    """Open-loop run on a regular grid: commands u[k] held over [t_k, t_k + dt).

    x0: (..., 8); u: (..., N, 2). Returns states (..., N + 1, 8) at t0 + k*dt. With `latency`
    the applied command over a step is the delayed one, split exactly at the switch instant;
    `u_before` (..., 2) is the command in effect before the grid starts (default u[..., 0, :]).
    A fixed `n_substeps` with `command_transients` (a steering transient substep exactly where
    the vehicle's applied steering command changes) makes the result a smooth function of the
    parameters and start states (what a fit needs); the default adapts both to each
    vehicle's state. `n_substeps` is an int or one per vehicle (broadcast to the batch, e.g.
    `substeps_each` per segment), so a segment at standstill does not set the others' count.
    """
    x = np.asarray(x0, dtype=float)
    u = np.asarray(u, dtype=float)
    first = u[..., 0, :] if u_before is None else np.asarray(u_before, dtype=float)
    pk = _packed_for(params, effects, x.shape[:-1], u.shape[:-2], first.shape[:-1])
    if pk is None:
        return _ref.simulate_grid(x0, u, dt_s, params, effects, t0_s, u_before, n_substeps,
                                  command_transients)
    P, e, batch = pk
    n = u.shape[-2]
    xs = _flat(x, batch + (8,)).reshape(-1, 8)
    us = _flat(u, batch + (n, 2)).reshape(-1, n, 2)
    ub = _flat(first, batch + (2,)).reshape(-1, 2)
    delay = effects.delay_s
    m = int(math.floor(delay / dt_s + 1e-12)) if delay > 0 else 0
    frac = delay / dt_s - m if delay > 0 else 0.0
    if frac < 1e-9:
        frac = 0.0
    K = _kernel()
    nf = _n_fixed(n_substeps, batch)
    args = (xs, us, ub, float(dt_s), float(t0_s), P, e, nf, m, float(frac), bool(delay > 0),
            bool(command_transients), H_MAX_S)
    nt = _threads(xs.shape[0], xs.shape[0] * n)
    out = K.grid(*args) if nt == 1 else K.grid_par(*args, nt)
    return out.reshape(batch + (n + 1, 8))


def simulate_log(t_s, u, params: VehicleParams, effects: Effects = NO_EFFECTS,
                 x0=None) -> np.ndarray:
    """Open-loop run on an irregular command log (zero-order hold between rows).

    t_s: (N,) non-decreasing stamps; u: (N, 2). Returns (N, 8) states at the rows' times, from
    `x0` (default rest at the origin, yaw 0) at t_s[0]. Command switches delayed by `latency`
    are integrated exactly (the step is split at each switch).
    """
    t = np.asarray(t_s, dtype=float)
    u = np.asarray(u, dtype=float)
    n = t.shape[0]
    x = (0.0,) * 8 if x0 is None else tuple(float(v) for v in np.asarray(x0, dtype=float))
    out = np.empty((n, 8))
    if n == 0:
        return out
    out[0] = x
    d = effects.delay_s
    lag = effects.lag_s
    uf = float(u[0, 1])  # the lagged throttle (`drivetrain`), settled on the first command
    start = t[0]
    step = rc_dynamic_step_scalar
    for i in range(1, n):
        ta, tb = t[i - 1], t[i]
        if not tb > ta:
            out[i] = x
            continue
        # applied command switches inside (ta, tb]: at t_j + d for rows j
        cuts = [ta]
        if d > 0:
            lo = np.searchsorted(t, ta - d, side="right")
            hi = np.searchsorted(t, tb - d, side="left")
            cuts += [float(tj + d) for tj in t[lo:hi] if ta < tj + d < tb]
        cuts.append(tb)
        for a, b in zip(cuts[:-1], cuts[1:]):
            ua = delayed_command(t, u, a, d) if d > 0 else u[i - 1]
            ut = ua[1]
            if lag > 0:
                ut, uf = lagged_throttle(uf, float(ut), float(b - a), lag, _FLOAT)
            x = step(x, ua[0], ut, float(b - a), params, effects, float(a - start))
        out[i] = x
    return out


def slew_histories(d_t: np.ndarray, tau_s: np.ndarray, rate_rad_s: float, h1_s: float,
                   h2_s: float) -> np.ndarray | None:
    """The slew-limited steering lag of each row of the targets `d_t` (B, N) (rad) with that
    row's time constant `tau_s` (B,) (s), by the compiled kernel (`_kernel.slew_rows`, the
    arithmetic of `gcs.ident.signals.slew_history`); None without numba (the caller runs its
    scalar recursion)."""
    if BACKEND != "numba":
        return None
    return _kernel().slew_rows(np.ascontiguousarray(d_t, dtype=float),
                               np.ascontiguousarray(tau_s, dtype=float), float(rate_rad_s),
                               float(h1_s), float(h2_s))


WARM_UP_GROUPS = ("scalar", "rows", "grid", "threaded", "slew")
"""`warm_up`'s groups of kernel entry points: the scalar step, the batched steps, the grid
simulation, the threaded batched entry points and the steering slew history. Each entry point
has its own on-disk cache entry (the jitted functions it calls are compiled into it), so two
processes compiling disjoint groups at once fill the cache, one core each (the install step
does: `Makefile`)."""


def warm_up(groups: tuple[str, ...] = WARM_UP_GROUPS) -> None:
    """Compile (or load from the on-disk cache) the kernel entry points of `groups`
    (`WARM_UP_GROUPS`; all of them by default).

    A process calls it once at start where the first integration must not pay the compile
    (the install step before the tests, `Makefile`; `bench kernel` times a start that loads
    them all from the cache)."""
    unknown = set(groups) - set(WARM_UP_GROUPS)
    if unknown:
        raise ValueError(f"warm_up: unknown groups {sorted(unknown)}; known: {WARM_UP_GROUPS}")
    from .vehicle import VehicleParams as _V
    p = _V()
    x = np.zeros((2, 8))
    u = np.tile([1600.0, 1600.0], (2, 1))
    if "scalar" in groups:
        rc_dynamic_step_scalar((0.0,) * 8, 1600.0, 1600.0, 0.01, p)
    if "rows" in groups:
        rc_dynamic_step(x, u, 0.05, p)
        rc_dynamic_step(x[:1], u[:1], 0.05, p, n_substeps=2, transient=True)
        step_from_targets(x, np.zeros(2), np.zeros(2), 0.05, p)
    if "grid" in groups:
        simulate_grid(x, np.tile(u[:, None], (1, 3, 1)), 0.05, p)
    if "slew" in groups:
        slew_histories(np.zeros((1, 3)), np.ones(1), 1.0, 0.01, 0.04)
    if "threaded" in groups and BACKEND == "numba" and _kernel().num_threads() > 1:
        global PARALLEL_MIN_VEHICLES, PARALLEL_MIN_WORK, PARALLEL_MIN_GRID_VEHICLES
        old = PARALLEL_MIN_VEHICLES, PARALLEL_MIN_WORK, PARALLEL_MIN_GRID_VEHICLES
        try:  # the threaded entry points, on a small batch
            PARALLEL_MIN_VEHICLES, PARALLEL_MIN_WORK, PARALLEL_MIN_GRID_VEHICLES = 1, 1, 1
            rc_dynamic_step(x, u, 0.05, p, t_s=0.0)
            step_from_targets(x, np.zeros(2), np.zeros(2), 0.05, p)
            simulate_grid(x, np.tile(u[:, None], (1, 3, 1)), 0.05, p)
        finally:
            PARALLEL_MIN_VEHICLES, PARALLEL_MIN_WORK, PARALLEL_MIN_GRID_VEHICLES = old
