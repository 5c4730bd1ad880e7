"""Pure gray-box identification engine (thesis chapter 4), shared with `gcs.diagnose`.

API (stable; other packages call these)
-------------------------------------
``prepare(log, params=None, dt_s=None) -> Prepared``
    Pre-process a `rover_common.pose_log.PoseLog` (thesis 4.1.2: unwrap yaw, moving median,
    fixed-step grid) and flag NaN, duplicate, stale and outlier rows instead of trusting them
    (`Prepared.counts`). The measurements stay at their own stamps (`Prepared.t_meas`,
    `pose_meas`); the model runs on the fixed grid `t_grid` (step `dt_s`) with the commands
    held there (`u_grid`), and predictions are interpolated to the stamps. Nothing
    interpolated is ever treated as data. `Prepared.smooth` is the resampled, smoothed pose
    on the grid (plots, initial states).

``free_spec(names, params, effects=NO_EFFECTS, thesis_guess=True) -> dict[name, (init, lo, hi)]``
    Default initial values and bounds for any `VehicleParams` or `Effects` field names
    (thesis Table 4.1 initial guesses for PWM profiles, the profile's values otherwise).

``fit(prep, params, effects=NO_EFFECTS, free=None, segment_s=2.0, loss="soft_l1",
      f_scale=None, progress=None, max_nfev=200) -> FitResult``
    Multiple-shooting least squares (`scipy.optimize.least_squares(method="trf")`, bounds,
    robust loss scaled by the noise level). `free` maps names of `VehicleParams` AND/OR
    `Effects` fields to ``(init, lo, hi)``; positive-bounded parameters are fitted in log
    space. None means the thesis list `SYSID_PARAMS`; ``{}`` fits only the segment initial
    states (that is how a held-out log is scored with fixed parameters). The log is cut into
    segments of about `segment_s` (and at gaps); each segment's x, y, yaw, vx, vy, yaw_rate
    start values are extra unknowns; wheel speed and steering start values follow from the
    actuator model driven by the command history (a free unknown after a gap, where the
    commands are unknown). All segments are simulated in one batched
    `sitl_rover.dynamics.simulate_grid` call (exact latency), and the Jacobian is one more
    batched call (parameter perturbations stacked along the batch axis).

``FitResult``
    ``params`` (VehicleParams), ``effects`` (Effects), ``values``/``stderr`` (dict name ->
    float, stderr from the Jacobian scaled by the robust residual variance and by the
    residual autocorrelation (long-run variance) factor; inf when the data cannot pin it),
    ``corr`` (names, matrix), ``flags`` (dict name -> list of reasons: at_bound,
    large_stderr, ...), ``cost``, ``residuals`` (SegmentResiduals), ``metrics`` (dict
    rmse_xy, rmse_yaw, nrmse_pct), ``x0`` (S, 8) segment start states, ``nfev``, ``success``,
    ``message``, ``elapsed_s``.

``SegmentResiduals`` (also from `predict_segments`)
    ``t`` (M,) stamps of the scored samples, ``seg`` (M,) segment index, ``meas`` (M, 3),
    ``pred`` (M, 3), ``resid`` (M, 3) measured - predicted (yaw wrapped), in m, m, rad.

``predict_segments(prep, params, effects=NO_EFFECTS, segment_s=2.0) -> FitResult``
    Same as ``fit(..., free={})``: best segment start states with the parameters fixed.

``predict_kstep(prep, params, effects=NO_EFFECTS, horizon_s=1.0, stride_s=None) -> KStep``
    k-step-ahead prediction: from every `stride_s` (default `horizon_s`/2) a start state
    derived from the smoothed data (finite differences) and the actuator history, simulated
    `horizon_s` ahead in one batched call. ``KStep.t0`` (S,), ``lag_s`` (M,), ``resid`` (M, 3),
    ``rmse_xy``, ``rmse_yaw``, ``rmse_xy_by_lag`` (list of (lag_s, rmse)).

``free_run(prep, params, effects=NO_EFFECTS, x0=None) -> FreeRun``
    Open-loop simulation of the whole log from the (estimated) initial state: ``t_grid``,
    ``pose_grid`` (N, 3), ``resid`` (M, 3) at the stamps, ``rmse_xy``, ``rmse_yaw``.

``metrics(resid, meas) -> dict(rmse_xy, rmse_yaw, nrmse_pct)``
    rmse_xy = sqrt(mean(ex^2 + ey^2)) (m, Euclidean), rmse_yaw (rad), nrmse_pct = mean over
    x, y, yaw of 100 * rmse / std(measured channel).

All functions are pure: no I/O, no clocks except the elapsed time in `FitResult`.
"""
