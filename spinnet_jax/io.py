"""Reading and writing point clouds and rigid transforms: the public face of `spinnet_jax.io`.

`spinnet_jax.io.read_point_cloud(path)` reads every format the SpinNet ecosystem ships into an
(N, 3) float64 array, LAS/LAZ included through the optional laspy extra
(`pip install "spinnet-jax[las]"`); `read_file_unit` says which linear unit a LAS/LAZ header's
CRS names (`UNITS`: metres per unit of the ones with a short name);
`read_transform`/`write_transform` handle 4x4 text matrices. The code lives in
`spinnet_jax.storage.io`; this module names its public functions only, so that `spinnet_jax.io`
stays the documented place to find them (open3d is imported only when a file needs it, laspy
only for a LAS/LAZ file).
"""

from spinnet_jax.storage.io import (SUPPORTED_SUFFIXES, UNIT_NAMES, UNITS, FileUnit, PathLike,
                                    PointCloudError, las_header_unit, load_numpy_pickle,
                                    read_file_unit, read_point_cloud, read_transform,
                                    write_point_cloud, write_transform)

__all__ = ["SUPPORTED_SUFFIXES", "UNITS", "UNIT_NAMES", "FileUnit", "PathLike", "PointCloudError",
           "las_header_unit", "load_numpy_pickle", "read_file_unit", "read_point_cloud",
           "read_transform", "write_point_cloud", "write_transform"]
