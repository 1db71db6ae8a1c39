"""Registering two clouds from their descriptors: matching metrics, RANSAC and SC2-PCR, ICP and
FPFH (alignment), the ground truth's refinement, the verdict on an estimate, and the pipeline
behind `spinnet_jax.register`. Callers import the modules
(`from spinnet_jax.registration import pipeline`).
"""
