"""What the supervisor (`gcs`) and the simulator (`agent_sim`) agree on: frames, MAVLink mapping, zenoh keys."""
