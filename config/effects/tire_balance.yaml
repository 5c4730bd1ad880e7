# The rear axle 30 % stiffer in cornering than C_alpha and the front 30 % softer (the sum
# unchanged): a rover that understeers more than the nominal model's equal axles.
effects:
  tire_balance: {rear_bias: 0.3}
