# Live-diagnosis drill: the "real rover" has 0.1 s command latency, nothing else (contracts section 3).
effects:
  latency: {delay_s: 0.1}
