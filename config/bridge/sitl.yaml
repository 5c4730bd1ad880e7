# mocap-bridge fed by the SITL's ground truth (rover/<name>/truth, sim time). Flags override.
bridge:
  source: sitl
  rovers:
    - name: rover1
  disturbance: clean          # clean | gaussian | outliers | packet_loss | path/to/disturbance.yaml
  metadata: receive_only      # receive_only (the thesis lab) | full (frame numbers, capture times)
  seed: 0
  stats_interval_s: 5.0
