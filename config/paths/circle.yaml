# Closed counter-clockwise circle, 1.5 m radius about the origin, starting at its bottom. Units: m.
path:
  shape: circle
  radius: 1.5
  ds: 0.05
