"""Free space: whether a transform puts one scan's surfaces where the other's sensor sees through.

A scan in its sensor's frame (3DMatch's fragments are in their first camera's; most scans are)
says more than where its surfaces are: the space between the sensor and each surface it sees is
empty. A transform that puts many of one scan's points well in front of the surfaces the other
scan's sensor sees in those directions is wrong, however well the surfaces fit (a room's
right-angle or half-turn answer). `reconstruct` rejects edges by this share, and `register`
measures it on its refined transform for the verdict (`verdict.FREE_SPACE_FIGURE`). NumPy only.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

FREE_SPACE_CELL_DEG = 1.0  # the angular cells of a sensor's view
# Scans whose median point lies farther than this many support radii from the sensor (30 m for
# 3DMatch's preset) are not taken to be in a sensor's frame: no free-space check for them.
FREE_SPACE_MAX_RANGE = 100


def in_sensor_frame(points: np.ndarray, sensor, support_radius: float) -> bool:
  """Whether a scan can be in its sensor's frame: its median point within FREE_SPACE_MAX_RANGE
  support radii of the sensor (a georeferenced tile at the origin of its coordinates is not)."""
  points = np.asarray(points, np.float64).reshape(-1, 3)
  if not len(points):
    return False
  distance = np.linalg.norm(points - np.asarray(sensor, np.float64), axis=1)
  return float(np.median(distance)) <= FREE_SPACE_MAX_RANGE * support_radius


class SensorView:
  """What a scan's sensor sees: the nearest surface's distance in each angular cell."""

  _COLUMNS = int(round(180 / FREE_SPACE_CELL_DEG)) + 1

  def __init__(self, points: np.ndarray, sensor: np.ndarray):
    self.sensor = sensor
    cells, distance = self._cells(points)
    self.nearest = np.full(int(round(360 / FREE_SPACE_CELL_DEG)) * self._COLUMNS + self._COLUMNS,
                           np.inf)
    np.minimum.at(self.nearest, cells, distance)

  def _cells(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q = np.asarray(points, np.float64) - self.sensor
    distance = np.linalg.norm(q, axis=1)
    azimuth = np.degrees(np.arctan2(q[:, 0], q[:, 2])) + 180.0  # [0, 360]
    elevation = np.degrees(np.arctan2(q[:, 1], np.hypot(q[:, 0], q[:, 2]))) + 90.0  # [0, 180]
    cells = (np.floor(azimuth / FREE_SPACE_CELL_DEG).astype(np.int64) * self._COLUMNS +
             np.floor(elevation / FREE_SPACE_CELL_DEG).astype(np.int64))
    return cells, distance

  def in_free_space(self, points: np.ndarray, margin: float) -> tuple[int, int]:
    """(points more than `margin` in front of the nearest surface, points in cells with one)."""
    cells, distance = self._cells(points)
    nearest = self.nearest[cells]
    seen = np.isfinite(nearest)
    return int(np.count_nonzero(distance[seen] < nearest[seen] - margin)), int(seen.sum())


def free_space_share(source_points: np.ndarray, target_points: np.ndarray,
                     transform: np.ndarray, support_radius: float,
                     source_sensor=(0.0, 0.0, 0.0), target_sensor=(0.0, 0.0, 0.0),
                     views: Optional[tuple] = None) -> float:
  """The larger share of either scan's points that `transform` (x_t = T x_s) puts in the other
  scan's free space: more than support_radius / 3 in front of the nearest surface its sensor
  sees in that direction, among the points in directions where it sees one (0 when none are).
  `views` (each scan's `SensorView`, built once per scan by `solve`) carry their sensors, so the
  sensor arguments are read only without them."""
  if views is None:
    views = (SensorView(source_points, np.asarray(source_sensor, np.float64)),
             SensorView(target_points, np.asarray(target_sensor, np.float64)))
  transform = np.asarray(transform, np.float64)
  inverse = np.linalg.inv(transform)
  margin = support_radius / 3
  shares = []
  for points, move, view in ((source_points, transform, views[1]),
                             (target_points, inverse, views[0])):
    moved = np.asarray(points, np.float64) @ move[:3, :3].T + move[:3, 3]
    front, seen = view.in_free_space(moved, margin)
    shares.append(front / seen if seen else 0.0)
  return max(shares)


def share_in_frame(frame, transform: np.ndarray, sensors, support_radius: float
                   ) -> Optional[float]:
  """`free_space_share` of a transform between a `frame.CentredFrame`'s centred clouds, each
  sensor given in its cloud's own frame (None: the origin); None where a cloud cannot be in its
  sensor's frame (`in_sensor_frame`)."""
  centred = [np.zeros(3) - centre if sensor is None else np.asarray(sensor, np.float64) - centre
             for sensor, centre in zip(sensors, (frame.source_centre, frame.target_centre))]
  if not all(in_sensor_frame(points, sensor, support_radius)
             for points, sensor in zip((frame.source_down, frame.target_down), centred)):
    return None
  return free_space_share(frame.source_down, frame.target_down, transform, support_radius,
                          *centred)
