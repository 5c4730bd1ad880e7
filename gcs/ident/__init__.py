"""The identification layer shared by `gcs.sysid` and `gcs.diagnose`.

- `transform`: one parameter transform (log space for positive parameters, linear otherwise)
  between physical values and the solver's coordinates;
- `losses`: one registry of robust losses (cost and IRLS weight of each);
- `signals`: log-side primitives (outlier-proof yaw unwrapping, robust std, the throttle
  effect map on commands, the closed-form actuator responses);
- `prepare`: the one log preparation (stale and outlier rules, the grid, the noise and the
  data-derived states); `gcs.sysid.preprocess.Prepared` and `gcs.diagnose.data.GridLog` are
  views of its `PreparedLog`;
- `predict`: the one k-step predictor (parameter sets x windows in one
  `rover_model.dynamics.simulate_grid` call, effects applied one way, one substep rule);
- `shooting`: the multiple-shooting problem object (segments of a prepared log, residuals
  and sparse Jacobian over `predict`);
- `solvers`: solver functions on a problem object (Levenberg-Marquardt, scipy's TRF, the
  Gauss-Newton pass over segment start states);
- `intervals`: profile-likelihood confidence intervals.

Everything here is pure (no I/O, no clocks).
"""
