# Ours: Stanley on a jump-limited estimate (per-step limits against the dead-reckoned pose),
# steering low-pass and heading preview. Not better than plain Stanley in the benchmark with
# the registered filters (they already remove the outliers); kept as an option.
controller:
  name: stanley_robust
  params:
    gain: 1.0
    max_jump_m: 0.03
    max_yaw_jump_rad: 0.05
    smooth: 0.3
    preview_s: 0.1
    v_ref_mps: 0.4
