# Stanley (thesis 2.4.2), front-axle control point, Table 6.2 lateral gain. softening_mps keeps
# eq. 2.61 finite at low speed. Geometry comes from the vehicle profile unless given.
controller:
  name: stanley
  params:
    gain: 1.0
    softening_mps: 0.1
    v_ref_mps: 0.4
