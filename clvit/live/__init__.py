"""`clvit follow` on the vehicle: sources (sources.py), the real-time loop with its fail-safe
(loop.py), and the outputs: MAVLink setpoints (mavlink.py), the Foxglove view and the MCAP
recording (publish.py)."""
