"""The descriptor: SpinNet's model from a cloud's points to one descriptor per keypoint.

Presets (radius, grid, input size), the neighbourhood search (ball_query), patches, the spatial
transformer with its cylindrical volume, the Flax network, the compiled programs and their XLA
options, the device-memory plan, the loaded model and its saved checkpoints, and the checks on
what callers pass in. Callers import the modules (`from spinnet_jax.descriptor import model`).
"""
