# Thesis 6.2.1 winding path (Fig. 6.1): y = amplitude*sin(2 pi x / wavelength), 0 <= x <= length.
# The thesis gives no numbers; these give 4 periods, tightest radius 1.62 m (full lock ~0.9 m),
# ~36.5 m of arc (~91 s at v_ref = 0.4 m/s, inside Table 6.2's 100 s). Units: m.
path:
  shape: sine
  amplitude: 1.0
  wavelength: 8.0
  length: 32.0
  ds: 0.05
