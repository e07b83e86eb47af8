"""Names the command line needs without importing the renderer (no torch, no MuJoCo)."""

TRAJECTORIES = ("tissue_lift", "needle_pickup", "random", "replay")
