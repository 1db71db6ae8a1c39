"""Parameter files, without knowledge of the network: the released weights (download, cache,
checksums), PyTorch checkpoints read without torch, and the SHA-256 manifest of a saved
checkpoint. Callers import the modules (`from spinnet_jax.weights import released`).
"""
