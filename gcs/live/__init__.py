"""Live ground control: MAVLink client, safety supervisor, run loop, logging, demo and benches."""
