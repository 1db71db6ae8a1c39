"""Procedural indoor scenes scanned by a virtual depth camera: a benchmark that needs no download.

Each scene is a room (floor, walls, ceiling) furnished with tables, shelves, boxes, cylinders and
spheres, built as open3d triangle meshes. A depth camera standing near the middle of the room
turns on the spot, like a person scanning it; every fragment is one ray-cast view
(`open3d.t.geometry.RaycastingScene`) with depth-dependent Gaussian noise (a Kinect-like model),
voxel-downsampled to 2.5 cm like the 3DMatch fragments. Fragments live in their own camera frame,
x right, y down, z forward, with the sensor at the origin (as in 3DMatch, which SpinNet's
reference axis relies on). Pairs with at least `min_overlap` overlap form the benchmark, with exact
ground truth and gt.info-style information matrices. Everything is a function of the seed.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import open3d as o3d

from spinnet_jax.registration import metrics
from spinnet_jax.datasets.base import FragmentPair, RegistrationDataset

logger = logging.getLogger(__name__)

VOXEL_SIZE = 0.025  # metres: the 3DMatch (Predator) fragment density
OVERLAP_DISTANCE = 0.0375  # metres: 1.5 voxels, the overlap test MANIFEST.md uses


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
  """Size of the synthetic benchmark (the defaults make `python evaluate.py` take minutes).

  Attributes:
    num_scenes: rooms to generate.
    fragments_per_scene: camera views per room (consecutive views overlap).
    yaw_step_deg: how far the camera turns between views.
    image_size: (width, height) of the virtual depth image.
    horizontal_fov_deg: horizontal field of view (a Kinect's is about 58 degrees).
    max_depth: depth cut-off in metres (3DMatch fragments reach about 3.5 m).
    min_overlap: pairs below this overlap ratio are left out (3DMatch: 0.3).
    noise: whether to add depth noise.
  """

  num_scenes: int = 2
  fragments_per_scene: int = 3
  yaw_step_deg: float = 20.0
  image_size: tuple[int, int] = (320, 240)
  horizontal_fov_deg: float = 70.0
  max_depth: float = 4.0
  min_overlap: float = 0.3
  noise: bool = True


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
  """Camera-to-world pose (4, 4) of a camera at `eye` looking at `target` (x right, y down)."""
  forward = np.asarray(target, float) - np.asarray(eye, float)
  forward /= np.linalg.norm(forward)
  right = np.cross(forward, up)
  right /= np.linalg.norm(right)
  down = np.cross(forward, right)
  pose = np.eye(4)
  pose[:3, :3] = np.stack([right, down, forward], axis=1)
  pose[:3, 3] = eye
  return pose


def _box(rng, size, centre, yaw=None):
  mesh = o3d.geometry.TriangleMesh.create_box(*size)
  mesh.translate(-np.asarray(size) / 2)
  yaw = rng.uniform(0, 2 * np.pi) if yaw is None else yaw
  mesh.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0, 0, yaw)), center=(0, 0, 0))
  return mesh.translate(centre)


def _table(rng, centre_xy):
  width, depth, height = rng.uniform(0.8, 1.4), rng.uniform(0.5, 0.9), rng.uniform(0.65, 0.8)
  yaw = rng.uniform(0, 2 * np.pi)
  rotation = o3d.geometry.get_rotation_matrix_from_xyz((0, 0, yaw))
  parts = [_box(rng, (width, depth, 0.04), (0, 0, height - 0.02), yaw=0.0)]
  for sx in (-1, 1):
    for sy in (-1, 1):
      parts.append(_box(rng, (0.05, 0.05, height - 0.04),
                        (sx * (width / 2 - 0.06), sy * (depth / 2 - 0.06), (height - 0.04) / 2),
                        yaw=0.0))
  mesh = parts[0]
  for part in parts[1:]:
    mesh += part
  mesh.rotate(rotation, center=(0, 0, 0))
  return mesh.translate((*centre_xy, 0.0))


def _shelf(rng, centre_xy, yaw):
  width, depth, height = rng.uniform(0.6, 1.2), 0.35, rng.uniform(1.2, 2.0)
  boards = int(rng.integers(3, 6))
  mesh = _box(rng, (0.03, depth, height), (-width / 2, 0, height / 2), yaw=0.0)
  mesh += _box(rng, (0.03, depth, height), (width / 2, 0, height / 2), yaw=0.0)
  for level in np.linspace(0.05, height - 0.02, boards):
    mesh += _box(rng, (width, depth, 0.03), (0, 0, level), yaw=0.0)
    if rng.uniform() < 0.7:  # something standing on the board
      mesh += _box(rng, (rng.uniform(0.1, 0.3), 0.2, rng.uniform(0.1, 0.25)),
                   (rng.uniform(-width / 3, width / 3), 0, level + 0.15), yaw=0.0)
  mesh.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0, 0, yaw)), center=(0, 0, 0))
  return mesh.translate((*centre_xy, 0.0))


def build_room(seed: int) -> tuple[o3d.geometry.TriangleMesh, np.ndarray]:
  """A furnished room as one triangle mesh, and the room's size (3,) in metres (z up)."""
  rng = np.random.default_rng(seed)
  size = np.array([rng.uniform(5.0, 7.0), rng.uniform(4.5, 6.0), rng.uniform(2.6, 3.0)])
  room = o3d.geometry.TriangleMesh.create_box(*size)  # seen from inside: floor, walls, ceiling
  half = size[:2] / 2
  room.translate((-half[0], -half[1], 0.0))

  def spot(margin):
    # Furniture stays out of the 1.3 m circle where the camera stands.
    while True:
      xy = rng.uniform(-half + margin, half - margin)
      if np.linalg.norm(xy) > 1.3:
        return xy

  def on_wall(depth):
    # A point on a random wall, `depth` metres in from it, and the yaw that faces the room.
    wall = int(rng.integers(4))
    along = rng.uniform(-0.85, 0.85) * half[1 - wall % 2]
    xy = [(half[0] - depth, along), (along, half[1] - depth), (-half[0] + depth, along),
          (along, -half[1] + depth)][wall]
    return np.array(xy), np.pi / 2 * (wall % 2) + np.pi / 2

  for _ in range(int(rng.integers(3, 5))):
    room += _table(rng, spot(0.7))
  for _ in range(int(rng.integers(3, 6))):
    xy, yaw = on_wall(0.2)
    room += _shelf(rng, xy, yaw=yaw)
  for _ in range(int(rng.integers(8, 14))):  # pictures, panels, radiators, wall cabinets
    xy, yaw = on_wall(0.0)
    dims = rng.uniform([0.3, 0.02, 0.2], [1.2, 0.15, 1.0])
    room += _box(rng, dims, (*xy, rng.uniform(0.3, size[2] - 0.6)), yaw=yaw)
  for _ in range(int(rng.integers(10, 16))):
    dims = rng.uniform([0.2, 0.2, 0.15], [0.9, 0.9, 1.1])
    room += _box(rng, dims, (*spot(0.3), dims[2] / 2))
  for _ in range(int(rng.integers(5, 9))):
    radius, height = rng.uniform(0.05, 0.35), rng.uniform(0.3, 1.4)
    cylinder = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=height,
                                                         resolution=48)
    room += cylinder.translate((*spot(0.4), height / 2))
  for _ in range(int(rng.integers(5, 9))):
    radius = rng.uniform(0.08, 0.35)
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=30)
    room += sphere.translate((*spot(0.4), radius + rng.uniform(0.0, 0.9)))
  return room, size


def camera_poses(seed: int, count: int, yaw_step_deg: float) -> list[np.ndarray]:
  """Camera-to-world poses of a person turning near the room's centre, looking at the walls."""
  rng = np.random.default_rng(seed + 1)
  yaw0 = rng.uniform(0, 2 * np.pi)
  poses = []
  for i in range(count):
    yaw = yaw0 + np.radians(yaw_step_deg) * i + rng.normal(0, np.radians(3))
    eye = np.array([*rng.uniform(-0.4, 0.4, size=2), rng.uniform(1.3, 1.7)])
    tilt = rng.uniform(-0.55, -0.3)  # looking slightly down, like a hand-held scan
    direction = np.array([np.cos(yaw) * np.cos(tilt), np.sin(yaw) * np.cos(tilt), np.sin(tilt)])
    poses.append(look_at(eye, eye + direction))
  return poses


def scan(scene: o3d.t.geometry.RaycastingScene, pose: np.ndarray, config: SyntheticConfig,
         rng: np.random.Generator) -> np.ndarray:
  """One depth image cast from `pose`, as points (N, 3) in the camera frame, 2.5 cm voxels."""
  width, height = config.image_size
  focal = width / 2 / np.tan(np.radians(config.horizontal_fov_deg) / 2)
  u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
  directions = np.stack([(u - width / 2) / focal, (v - height / 2) / focal, np.ones_like(u)],
                        axis=-1).reshape(-1, 3)  # z = 1: the hit distance t is the depth
  rays = np.concatenate([np.broadcast_to(pose[:3, 3], directions.shape),
                         directions @ pose[:3, :3].T], axis=1).astype(np.float32)
  depth = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
  valid = np.isfinite(depth) & (depth > 0.3) & (depth < config.max_depth)
  depth, directions = depth[valid], directions[valid]
  if config.noise:
    # Axial noise of a structured-light sensor grows with the square of the depth.
    sigma = 0.0012 + 0.0019 * (depth - 0.4) ** 2
    depth = depth + rng.normal(size=depth.shape) * sigma
  cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(directions * depth[:, None]))
  return np.asarray(cloud.voxel_down_sample(voxel_size=VOXEL_SIZE).points)


def overlap_mask(source: np.ndarray, target: np.ndarray, transform: np.ndarray,
                 distance: float = OVERLAP_DISTANCE) -> np.ndarray:
  """Which source points lie within `distance` of the target once moved by `transform`."""
  tree = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target)))
  moved = source @ transform[:3, :3].T + transform[:3, 3]
  return np.array([tree.search_radius_vector_3d(query=p, radius=distance)[0] > 0 for p in moved])


class SyntheticIndoor(RegistrationDataset):
  """The embedded benchmark: seeded rooms, ray-cast fragments, exact ground truth."""

  name = "synthetic"
  default_preset = "3dmatch"
  success_criterion = "rmse"

  def __init__(self, config: SyntheticConfig = SyntheticConfig(), *, seed: int = 0):
    self.config = config
    self._points = {}
    pairs = []
    for s in range(config.num_scenes):
      scene_name = f"room_{seed}_{s}"
      scene_seed = seed * 1000 + s
      mesh, _ = build_room(scene_seed)
      raycasting = o3d.t.geometry.RaycastingScene()
      raycasting.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
      rng = np.random.default_rng(scene_seed + 2)
      poses = camera_poses(scene_seed, config.fragments_per_scene, config.yaw_step_deg)
      for i, pose in enumerate(poses):
        self._points[(scene_name, f"cloud_bin_{i}")] = scan(raycasting, pose, config, rng)
      for i in range(len(poses)):
        for j in range(i + 1, len(poses)):
          source, target = f"cloud_bin_{j}", f"cloud_bin_{i}"
          transform = np.linalg.inv(poses[i]) @ poses[j]
          source_points = self._points[(scene_name, source)]
          near = overlap_mask(source_points, self._points[(scene_name, target)], transform)
          if near.mean() >= config.min_overlap:
            # An exact gt.info for the registration-recall RMSE, from the overlapping points.
            pairs.append(FragmentPair(scene=scene_name, source=source, target=target,
                                      transform=transform, overlap=float(near.mean()),
                                      information=metrics.information_matrix(
                                          source_points[near])))
    super().__init__(pairs, seed=seed)
    logger.info("Synthetic benchmark: %d rooms, %d fragments (%d points on average), %d pairs "
                 "with overlap >= %.2f.", config.num_scenes, len(self._points),
                 int(np.mean([len(p) for p in self._points.values()])), len(pairs),
                 config.min_overlap)

  def load_points(self, key):
    return self._points[key]

  def describe_protocol(self):
    protocol = super().describe_protocol()
    protocol.update(synthetic=dataclasses.asdict(self.config), voxel_size=VOXEL_SIZE,
                    overlaps=[round(p.overlap, 3) for p in self.pairs])
    return protocol
