"""Registration benchmarks as one interface: fragments, ground-truth pairs and keypoints.

`base` holds the interface every data set exposes to the protocol runner (`FragmentPair`,
`RegistrationDataset` and its rotated, resampled and scaled views); one module per data set:
`threedmatch` (3DMatch/3DLoMatch), `eth`, `kitti`, and the download-free `synthetic` (indoor
depth camera) and `synthetic_lidar` (outdoor spinning LiDAR). Callers import the modules
(`from spinnet_jax.datasets.base import FragmentPair`).
"""
