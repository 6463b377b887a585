"""Sizes shared by the world, the agents' networks and the helper.

The observation is local to one UAV: its offset to the destination (normalised by the area
size) and its velocity (normalised by the speed limit). The action is a normalised 2-D
acceleration in [-1, 1]^2; the world maps it to a bounded magnitude and a direction.
"""

OBS_DIM = 4  # (dx, dy) to the destination / area scale, (vx, vy) / max speed
ACT_DIM = 2  # normalised acceleration (ax, ay); |a| clipped to 1, scaled by max_accel_mps2
EMBED_DIM = 63  # encoder output x^n, DESIGN.md
FLOAT_BITS = 32  # paper counts float32 payload
