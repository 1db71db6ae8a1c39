"""The paper's benchmarks: the protocols (3DMatch, 3DLoMatch, ETH, KITTI), the runner that
describes and registers a data set's pairs, and the tables and plots of its results (report).
Callers import the modules (`from spinnet_jax.evaluation import runner`).
"""
