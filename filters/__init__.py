"""State estimators of the rover (thesis chapters 2.3, 3.3, 5 and appendix A), batched over trials.

Protocol (all filters)::

    from filters import registry
    spec = registry.get("ekf_b_adp")              # ekf, ekf_iw, ekf_b, ekf_b_adp, ekf_iw_adp,
                                                  # wolf, ekf_aqr (ours)
    params = registry.default_params("ekf_b_adp")  # closed-loop defaults (Table 6.2), RC inputs;
    # or registry.default_params(name, "identified_small_q", "outliers") for a chapter-5 cell,
    # or registry.params_for(name, {"Q": 1e-3, "i": 3}) from a YAML mapping.
    bel = spec.init(x0, 1e-3, params)             # x0 (3,) or (B,3); P0 scalar*I, (3,3), (B,3,3)
    bel, info = spec.step(bel, y, u, dt, params)  # y (B,3) [X, Y, psi], NaN row = no frame
    bel.x, bel.P                                  # (B,3), (B,3,3)
    info.inlier_prob, info.q_norm                 # (B,), (B,)

- Live GCS, one frame at a time: B = 1, ``y = [[x, y, yaw]]`` (or ``[[nan]*3]`` when the mocap
  delivered nothing), ``u = [steer_pwm, throttle_pwm]`` in effect over the interval (model
  ``rc_kinematic``), ``dt`` = time since the previous step (variable; Q is scaled by
  dt / q_dt_ref_s). B = 1 runs on Python floats (a few microseconds per step).
- Closed loop / benchmarks: B trials at once, ``y`` (B,3), ``u`` (B,2), fixed ``dt`` (0.1 s).
- Model ``kinematic`` takes ``u = [delta_rad, v_mps]``.

Beliefs are immutable NamedTuples (`filters.core.Belief`); steps are pure functions.
"""
from .core import Belief, FilterSpec, Info
from .params import FilterParams, params_from_dict
from . import registry

__all__ = ["Belief", "FilterSpec", "Info", "FilterParams", "params_from_dict", "registry"]
