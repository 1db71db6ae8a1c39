"""Procedural outdoor scenes scanned by a virtual 64-beam spinning LiDAR: KITTI without a download.

Each scene is a street (road, sidewalks with curbs, building fronts with gaps, lamp posts, parked
cars, a few trees) or a forest (uneven ground, trunks with crowns, rocks, bushes), built as open3d
triangle meshes. A vehicle drives through it; every `spacing` metres (at least 10 m, the KITTI
test rule) a Velodyne HDL-64E-like sensor 1.73 m above the ground makes one revolution:
64 beams from +2 to -24.8 degrees elevation, `azimuth_steps` firings per turn, each ray cast with
`open3d.t.geometry.RaycastingScene`, range noise added along the ray. The points are stored in
sweep order (firing by firing, the 64 beams of each in turn), as a Velodyne file is, in the
sensor's frame (x forward, z up, sensor at the origin). Consecutive scans form the pairs, with
exact ground truth; the data set uses the KITTI criterion (RTE < 2 m, RRE < 5 degrees) and the
`kitti` preset. Keypoints play the part of a benchmark's keypoint files: a seeded random order of
surface samples is shared by the scans of a scene, and each scan takes the first
`--num_keypoints` samples it observed (its nearest point within 4 cm), so a few hundred keypoints
per scan have counterparts in the other scan of a pair. The KITTI script instead draws 5000 random
points per scan: with a few hundred such points, fewer than 3% of a scan's keypoints have a
counterpart within 10 cm, so no descriptor could register (`keypoints="random"` offers that
rule). Everything is a function of the seed.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
import open3d as o3d

from spinnet_jax.datasets.base import FragmentPair, RegistrationDataset
from spinnet_jax.errors import InputError

logger = logging.getLogger(__name__)

SENSOR_HEIGHT = 1.73  # metres above the ground: the KITTI car's Velodyne
OBSERVED = 0.04  # metres: a scan observed a shared surface sample if it has a point this close
SAMPLES_PER_SCENE = 40_000
MIN_SPACING = 10.0  # metres between the scans of a pair (KITTI test pairs)
KINDS = ("street", "forest")


@dataclasses.dataclass(frozen=True)
class SyntheticLidarConfig:
  """Size of the synthetic LiDAR benchmark (the defaults take a few minutes on 2 CPU cores).

  Attributes:
    num_scenes: scenes to generate, alternating street and forest.
    scans_per_scene: scans along each trajectory (consecutive scans are pairs).
    spacing: metres driven between scans (>= 10, the KITTI rule).
    beams: lasers of the sensor, spread evenly over `elevation_deg`.
    elevation_deg: (lowest, highest) beam elevation (HDL-64E: -24.8 to +2 degrees).
    azimuth_steps: firings per revolution (HDL-64E at 10 Hz: about 2000).
    max_range: returns beyond this are dropped (metres).
    range_noise: standard deviation of the range noise (metres; HDL-64E: under 2 cm).
    keypoints: "shared" (surface samples shared by a scene's scans, see the module docstring) or
      "random" (random points of each scan, the KITTI script's rule, which needs thousands).
  """

  num_scenes: int = 2
  scans_per_scene: int = 4
  spacing: float = 10.5
  beams: int = 64
  elevation_deg: tuple[float, float] = (-24.8, 2.0)
  azimuth_steps: int = 1800
  max_range: float = 80.0
  range_noise: float = 0.015
  keypoints: str = "shared"

  def __post_init__(self):
    if self.spacing < MIN_SPACING:
      raise InputError(f"spacing must be at least {MIN_SPACING:g} m (the KITTI pair rule), got "
                       f"{self.spacing}.")
    if self.scans_per_scene < 2 or self.num_scenes < 1:
      raise InputError("A synthetic LiDAR benchmark needs at least one scene of two scans.")
    if self.keypoints not in ("shared", "random"):
      raise InputError(f"keypoints must be 'shared' or 'random', got {self.keypoints!r}.")


def _box(size, centre, yaw=0.0) -> o3d.geometry.TriangleMesh:
  mesh = o3d.geometry.TriangleMesh.create_box(*size)
  mesh.translate(-np.asarray(size, float) / 2)
  mesh.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0, 0, yaw)), center=(0, 0, 0))
  return mesh.translate(np.asarray(centre, float))


def _cylinder(radius, height, base) -> o3d.geometry.TriangleMesh:
  mesh = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=height, resolution=16)
  return mesh.translate(np.asarray(base, float) + (0, 0, height / 2))


def _sphere(radius, centre, squash=1.0) -> o3d.geometry.TriangleMesh:
  mesh = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=10)
  mesh.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices) * (1, 1, squash))
  return mesh.translate(np.asarray(centre, float))


def _tree(rng, base) -> list:
  trunk_height = rng.uniform(2.5, 6.0)
  crown = rng.uniform(1.5, 3.0)
  return [_cylinder(rng.uniform(0.12, 0.35), trunk_height, base),
          _sphere(crown, np.asarray(base) + (0, 0, trunk_height + 0.6 * crown),
                  squash=rng.uniform(0.7, 1.3))]


def _ground(rng, x_range, y_range, roughness: float) -> o3d.geometry.TriangleMesh:
  """A height-field ground with smooth undulations of `roughness` metres (flat for 0)."""
  xs = np.arange(x_range[0], x_range[1] + 2.0, 2.0)
  ys = np.arange(y_range[0], y_range[1] + 2.0, 2.0)
  gx, gy = np.meshgrid(xs, ys, indexing="ij")
  height = np.zeros_like(gx)
  for _ in range(6 if roughness else 0):
    k = rng.uniform(0.02, 0.15, size=2)
    phase = rng.uniform(0, 2 * np.pi, size=2)
    height += roughness / 3 * np.sin(k[0] * gx + phase[0]) * np.cos(k[1] * gy + phase[1])
  vertices = np.stack([gx.ravel(), gy.ravel(), height.ravel()], axis=1)
  nx, ny = gx.shape
  idx = np.arange(nx * ny).reshape(nx, ny)
  a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
  triangles = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                              np.stack([a, c, d], -1).reshape(-1, 3)])
  return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices),
                                   o3d.utility.Vector3iVector(triangles))


def build_street(rng, length: float) -> list:
  """Road along +x, sidewalks with curbs, building fronts with gaps, posts, cars and trees."""
  parts = [_ground(rng, (-60, length + 60), (-40, 40), 0.0)]
  for side in (-1, 1):
    parts.append(_box((length + 120, 3.0, 0.15), (length / 2, side * 5.5, 0.075)))  # sidewalk
    x = -60.0
    while x < length + 60:
      width = rng.uniform(8, 25)
      if rng.uniform() > 0.15:  # some gaps between buildings
        setback = rng.uniform(7.5, 11.0)
        depth, height = rng.uniform(6, 12), rng.uniform(5, 18)
        parts.append(_box((width, depth, height), (x + width / 2, side * (setback + depth / 2),
                                                   height / 2), yaw=rng.normal(0, 0.03)))
      x += width + rng.uniform(0, 3)
    for x in np.arange(-50, length + 50, rng.uniform(12, 20)):
      parts.append(_cylinder(0.1, rng.uniform(4, 7), (x + rng.uniform(-2, 2), side * 6.2, 0.15)))
    for x in np.arange(-40, length + 40, rng.uniform(9, 16)):
      if rng.uniform() < 0.6:
        size = (rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6))
        parts.append(_box(size, (x, side * rng.uniform(3.0, 3.4), size[2] / 2 + 0.2),
                          yaw=rng.normal(0, 0.05)))
    for x in rng.uniform(-50, length + 50, size=int(length / 15)):
      parts.extend(_tree(rng, (x, side * rng.uniform(6.5, 7.0), 0.15)))
  return parts


def build_forest(rng, length: float) -> list:
  """Uneven ground with trees, rocks and bushes, a track along +x kept clear."""
  parts = [_ground(rng, (-60, length + 60), (-50, 50), 0.8)]
  area = (length + 120) * 100
  for _ in range(int(area / 40)):
    x, y = rng.uniform(-60, length + 60), rng.uniform(-50, 50)
    if abs(y) < 3.0:
      continue  # the track
    kind = rng.uniform()
    if kind < 0.6:
      parts.extend(_tree(rng, (x, y, -0.3)))
    elif kind < 0.8:
      parts.append(_sphere(rng.uniform(0.3, 1.2), (x, y, 0.0), squash=rng.uniform(0.4, 0.8)))
    else:
      parts.append(_sphere(rng.uniform(0.6, 1.4), (x, y, 0.3), squash=0.6))
  return parts


def _raycasting_scene(parts: list) -> o3d.t.geometry.RaycastingScene:
  scene = o3d.t.geometry.RaycastingScene()
  for part in parts:
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(part))
  return scene


def _ground_height(scene: o3d.t.geometry.RaycastingScene, x: float, y: float) -> float:
  ray = o3d.core.Tensor([[x, y, 100.0, 0.0, 0.0, -1.0]], dtype=o3d.core.float32)
  return 100.0 - float(scene.cast_rays(ray)["t_hit"].numpy()[0])


def sweep(scene: o3d.t.geometry.RaycastingScene, pose: np.ndarray, config: SyntheticLidarConfig,
          rng: np.random.Generator) -> np.ndarray:
  """One revolution from `pose` (sensor-to-world), points (N, 3) in the sensor frame.

  Rows are in firing order: azimuth step by step, and within each step the beams from the lowest
  to the highest, as a Velodyne stores a sweep.
  """
  azimuth = np.arange(config.azimuth_steps) * (2 * np.pi / config.azimuth_steps)
  elevation = np.radians(np.linspace(*config.elevation_deg, config.beams))
  az, el = np.meshgrid(azimuth, elevation, indexing="ij")  # firing-major order
  directions = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)],
                        axis=-1).reshape(-1, 3)
  rays = np.concatenate([np.broadcast_to(pose[:3, 3], directions.shape),
                         directions @ pose[:3, :3].T], axis=1).astype(np.float32)
  distance = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
  valid = np.isfinite(distance) & (distance > 2.0) & (distance < config.max_range)
  distance = distance[valid] + rng.normal(size=int(valid.sum())) * config.range_noise
  return directions[valid] * distance[:, None]


def _shared_keypoint_order(scans: dict, poses: dict, scene: str,
                           rng: np.random.Generator) -> dict:
  """{(scene, scan): indices of its points} nearest to a shared order of surface samples.

  The samples are a seeded random order of points of all the scene's scans in the world frame;
  each scan lists, in that order, its nearest point to every sample it observed (one within
  OBSERVED), without repeats.
  """
  world = np.concatenate([pts @ poses[name][:3, :3].T + poses[name][:3, 3]
                          for name, pts in scans.items()])
  samples = world[rng.permutation(len(world))[:SAMPLES_PER_SCENE]]
  out = {}
  for name, pts in scans.items():
    pose = poses[name]
    local = (samples - pose[:3, 3]) @ pose[:3, :3]  # world to scan frame
    search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(pts))
    search.knn_index()
    index, sq = search.knn_search(o3d.core.Tensor(local), 1)
    nearest = index.numpy()[:, 0].astype(np.int64)[sq.numpy()[:, 0] < OBSERVED ** 2]
    _, first = np.unique(nearest, return_index=True)
    out[(scene, name)] = nearest[np.sort(first)]
  return out


class SyntheticLidar(RegistrationDataset):
  """Seeded street and forest drives, 64-beam sweeps in sweep order, exact ground truth."""

  name = "synthetic_lidar"
  default_preset = "kitti"
  success_criterion = "rte_rre"

  def __init__(self, config: SyntheticLidarConfig = SyntheticLidarConfig(), *, seed: int = 0):
    self.config = config
    self._points = {}
    self._keypoint_order = {}
    pairs = []
    length = config.spacing * (config.scans_per_scene - 1)
    for s in range(config.num_scenes):
      kind = KINDS[s % len(KINDS)]
      scene_name = f"{kind}_{seed}_{s}"
      rng = np.random.default_rng([seed, s])
      parts = (build_street if kind == "street" else build_forest)(rng, length)
      scene, ground = _raycasting_scene(parts), _raycasting_scene(parts[:1])
      poses = []
      for i in range(config.scans_per_scene):
        x = i * config.spacing + rng.uniform(-0.2, 0.2)  # pairs stay >= 10 m apart
        y = rng.uniform(-1.0, 1.0)
        yaw = rng.normal(0, np.radians(4))
        pose = np.eye(4)
        pose[:3, :3] = o3d.geometry.get_rotation_matrix_from_xyz((0, 0, yaw))
        pose[:3, 3] = (x, y, _ground_height(ground, x, y) + SENSOR_HEIGHT)
        poses.append(pose)
        self._points[(scene_name, f"{i:06d}")] = sweep(scene, pose, config, rng)
      self._keypoint_order.update(_shared_keypoint_order(
          {f"{i:06d}": self._points[(scene_name, f"{i:06d}")] for i in range(len(poses))},
          {f"{i:06d}": pose for i, pose in enumerate(poses)}, scene_name, rng))
      for i in range(len(poses) - 1):
        distance = np.linalg.norm(poses[i + 1][:3, 3] - poses[i][:3, 3])
        if distance < MIN_SPACING:
          continue
        pairs.append(FragmentPair(scene=scene_name, source=f"{i:06d}", target=f"{i + 1:06d}",
                                  transform=np.linalg.inv(poses[i + 1]) @ poses[i]))
    super().__init__(pairs, seed=seed)
    if config.keypoints == "shared":
      self.keypoint_source = ("the first --num_keypoints of a seeded order of surface samples "
                              "shared by the scene's scans that each scan observed (its nearest "
                              f"point within {OBSERVED * 100:g} cm)")
    else:
      self.keypoint_source = "random draw of --num_keypoints points per scan (seeded)"
    logger.info("Synthetic LiDAR benchmark: %d scenes, %d scans (%d points on average), %d pairs "
                 "at least %g m apart.", config.num_scenes, len(self._points),
                 int(np.mean([len(p) for p in self._points.values()])), len(pairs), MIN_SPACING)

  def load_points(self, key):
    return self._points[key]

  def keypoints(self, key, points, num_keypoints, *, replace=False):
    if self.config.keypoints == "random":
      return super().keypoints(key, points, num_keypoints, replace=replace)
    # Shared samples play the part of a keypoint file (`has_keypoint_file`), which the published
    # KITTI protocol's draw with replacement leaves alone.
    return points[self._keypoint_order[key][:num_keypoints]]

  def has_keypoint_file(self, key):
    return self.config.keypoints == "shared"

  def describe_protocol(self):
    protocol = super().describe_protocol()
    protocol.update(synthetic_lidar=dataclasses.asdict(self.config),
                    point_order="sweep order (firing by firing), like a Velodyne file")
    return protocol
