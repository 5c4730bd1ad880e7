"""The identification layer shared by `gcs.sysid` and `gcs.diagnose`.

- `transform`: one parameter transform (log space for positive parameters, linear otherwise)
  between physical values and the solver's coordinates;
- `losses`: one registry of robust losses (cost and IRLS weight of each);
- `signals`: the log-side primitives both preparations use (outlier-proof yaw unwrapping, robust std, the throttle/steering effect maps on commands, the closed-form
  actuator histories);
- `shooting`: the multiple-shooting problem object (segments of a prepared log, the batched
  predictor over `rover_model.dynamics.simulate_grid`, residuals and sparse Jacobian);
- `solvers`: solver functions on a problem object (Levenberg-Marquardt, scipy's TRF, the
  Gauss-Newton pass over segment start states);
- `intervals`: profile-likelihood confidence intervals.

Everything here is pure (no I/O, no clocks).
"""
