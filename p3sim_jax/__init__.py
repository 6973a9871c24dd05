"""P3Sim-JAX: the world model Psi, its tokenizers, sampling and the simulator."""
