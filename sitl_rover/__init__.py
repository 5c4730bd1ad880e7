"""Software-in-the-loop ArduPilot Rover and the RC vehicle model it moves by."""
