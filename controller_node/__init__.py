"""The control laws and trajectories, and the controller side of a run."""
