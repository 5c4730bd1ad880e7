# No disturbance: poses pass through unchanged (contracts section 4).
disturbance:
  name: clean
