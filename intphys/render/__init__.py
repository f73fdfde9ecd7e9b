"""Multi-view rendering of simulated trajectories (cameras first; the render stage is issue 3)."""
