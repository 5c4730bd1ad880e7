"""Motion-capture bridge: poses in, the lab's lossy mocap stream out on Zenoh."""
