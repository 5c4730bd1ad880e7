# Closed figure-eight (lemniscate of Gerono), lobes 2 m from the centre; passes through itself
# at the origin (the progress hint keeps the tracker on its branch). Units: m.
path:
  shape: figure8
  size: 2.0
  ds: 0.05
