# Our filter (filters/ours.py) with the one parameter set used in every benchmark cell.
# Load with filters.registry.load_filter_config("ekf_aqr") (or a path); keys are FilterParams
# fields, unknown keys are errors. Q, R: a number (times I), 3 (diagonal) or 9 numbers.
filter:
  name: ekf_aqr
  params:
    model: rc_kinematic     # RC maps (k_v, v0, k_delta, delta0) are filled from the vehicle
    Q: 1.0e-3               # per q_dt_ref_s (Table 6.2's prior for the closed loop)
    R: 1.0e-3
    q_dt_ref_s: 0.1
    gate: 16.27             # chi-square(3) 99.9 % on the NIS
    max_run: 2              # consistent suspicious frames tolerated before re-locking
    lam: 0.98               # forgetting of the innovation moments (about 5 s at 10 Hz)
    margin: 0.25            # dead zone of the Q adaptation
    stale_gap_s: 0.5        # a frame after a gap this long is the stale one of a packet loss
