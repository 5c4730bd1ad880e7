# Live-diagnosis test: a large 0.3 s command latency, nothing else (tests/test_e2e_live_diagnose.py).
effects:
  latency: {delay_s: 0.3}
