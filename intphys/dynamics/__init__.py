"""The graph dynamics module: graphs over points and shapes, the propagation network,
training without correspondence and open-loop rollouts."""
