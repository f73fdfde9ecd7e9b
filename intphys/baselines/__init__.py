"""NeRF-dy and the GQN-like autoencoder, the paper's baselines."""
