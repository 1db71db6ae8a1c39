"""What `spinnet-register` writes: the results table (CSV or JSON), matches, pictures, clouds.

`write_table` stores one row per `spinnet_jax.registration.pipeline.PairResult`: the pair, whether
it registered, the verdict (probability, likely correct), the fit figures, the seconds per stage,
the 4x4 transform (and, for a sequence, the chained pose), row-major, and the unit of its lengths.
`write_correspondences` stores one pair's mutual matches as keypoint coordinates with their
residual under the transform. `plot_before_after` draws both clouds before and after;
`write_aligned` stores them, coloured, in the target frame. Everything is in the files' own units:
`scale` (metres per file unit) undoes the conversion the registration ran in.
`translation_error_at` is the RTE `--ground_truth` prints: where the points are.
"""

from __future__ import annotations

import csv
import json
import pathlib

import numpy as np

from spinnet_jax.registration import metrics
from spinnet_jax.errors import InputError

_STAGES = ("describe_source", "describe_target", "match", "estimate", "icp", "verdict")


def unscale_transform(transform, scale: float):
  """A transform found on clouds multiplied by `scale`, in the clouds' own units."""
  out = np.array(transform, np.float64)
  out[:3, 3] /= scale
  return out


def source_centroid(points: np.ndarray, support_radius: float) -> np.ndarray:
  """The mean of the cloud voxel-downsampled as registration reads it (radius / 12)."""
  from spinnet_jax import keypoints  # pylint: disable=g-import-not-at-top  (JAX)
  return keypoints.voxel_downsample(points, support_radius / 12).mean(axis=0)


def translation_error_at(estimate: np.ndarray, truth: np.ndarray, point: np.ndarray) -> float:
  """How far apart the two transforms put `point`: the translation error in a frame centred on
  it (the source cloud's centroid, for `--ground_truth`).

  The distance between the translation columns is this error at the frame's origin, which for
  clouds far from it (projected coordinates: 8e5 ft) a tiny rotation error inflates: 0.001 deg
  there moves the origin's image by 14 ft while the points move by thousandths of a foot.
  """
  point = np.asarray(point, np.float64).reshape(1, 3)
  return float(np.linalg.norm(metrics.transform_points(estimate, point) -
                              metrics.transform_points(truth, point)))


def rows(results, scale: float = 1.0, units: str = "m") -> list[dict]:
  """One flat dict per pair, lengths in the clouds' own units (`units`) when `scale` was applied."""
  out = []
  for r in results:
    reg = r.registration
    row = {"source": r.source, "target": r.target, "status": "registered" if reg else "failed",
           "error": r.error or "", "units": units}
    if reg is not None:
      row.update(probability=round(reg.verdict.probability, 4),
                 likely_correct=reg.verdict.likely_correct, fitness=round(reg.fitness, 4),
                 inlier_rmse=reg.inlier_rmse / scale, num_matches=reg.num_matches,
                 num_inliers=reg.verdict.figures["num_inliers"],
                 overlap=round(reg.verdict.figures["overlap"], 4), estimator=reg.estimator)
      for stage in _STAGES:
        row[f"{stage}_s"] = round(reg.timings.get(stage, 0.0), 3)
      row["total_s"] = round(sum(reg.timings.get(s, 0.0) for s in _STAGES), 3)
      row["transform"] = unscale_transform(reg.transform, scale).round(8).ravel().tolist()
    if r.pose is not None:
      row["pose"] = unscale_transform(r.pose, scale).round(8).ravel().tolist()
    out.append(row)
  return out


def write_table(results, path, scale: float = 1.0, units: str = "m") -> pathlib.Path:
  """The results table as .json (a list of rows) or .csv (transform as t00..t33 columns); the
  `units` column names the unit of the translations and the inlier RMSE."""
  path = pathlib.Path(path)
  table = rows(results, scale, units)
  path.parent.mkdir(parents=True, exist_ok=True)
  if path.suffix.lower() == ".json":
    path.write_text(json.dumps(table, indent=1) + "\n")
    return path
  if path.suffix.lower() != ".csv":
    raise InputError(f"--table {path}: use a .csv or .json file.")
  flat = []
  for row in table:
    row = dict(row)
    for key in ("transform", "pose"):
      values = row.pop(key, None)
      if values is not None:
        row.update({f"{key[0]}{i // 4}{i % 4}": v for i, v in enumerate(values)})
    flat.append(row)
  columns = list(dict.fromkeys(k for row in flat for k in row))
  with path.open("w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=columns)
    writer.writeheader()
    writer.writerows(flat)
  return path


def write_correspondences(registration, path, scale: float = 1.0) -> pathlib.Path:
  """A registration's mutual matches: source xyz, target xyz, residual under the transform.

  Columns (CSV with a header): sx, sy, sz, tx, ty, tz, residual, all in the clouds' own units.
  """
  path = pathlib.Path(path)
  matches = np.asarray(registration.matches, np.int64).reshape(-1, 2)
  src = registration.source_keypoints[matches[:, 0]]
  tgt = registration.target_keypoints[matches[:, 1]]
  residual = np.linalg.norm(metrics.transform_points(registration.transform, src) - tgt, axis=1)
  table = np.column_stack([src, tgt, residual]) / scale
  path.parent.mkdir(parents=True, exist_ok=True)
  np.savetxt(path, table, delimiter=",", header="sx,sy,sz,tx,ty,tz,residual", comments="",
             fmt="%.6f")
  return path


def plot_before_after(source: np.ndarray, target: np.ndarray, transform: np.ndarray,
                      path, max_points: int = 20_000, units: str = "m") -> pathlib.Path:
  """Two panels (identity, estimate) projected on the target's two main axes, same ranges;
  `units` labels the axes (the clouds' own units)."""
  from matplotlib.figure import Figure  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(0)
  pick = lambda p: p[rng.choice(len(p), size=min(max_points, len(p)), replace=False)]
  src, tgt = pick(source), pick(target)
  centre = tgt.mean(axis=0)
  # The target's two directions of largest spread give a readable view of scenes and scans.
  _, _, axes = np.linalg.svd(tgt - centre, full_matrices=False)
  view = lambda p: (p - centre) @ axes[:2].T
  panels = [("before (identity)", view(src)),
            ("after (estimated transform)", view(metrics.transform_points(transform, src)))]
  target_2d = view(tgt)
  both = np.concatenate([target_2d] + [p for _, p in panels])
  low, high = np.percentile(both, 0.5, axis=0), np.percentile(both, 99.5, axis=0)
  pad = 0.05 * (high - low).max()
  fig = Figure(figsize=(11, 5.2))
  for n, (title, moved) in enumerate(panels):
    ax = fig.add_subplot(1, 2, n + 1)
    # Target first and faint, source on top: where the two overlap both stay visible.
    ax.scatter(target_2d[:, 0], target_2d[:, 1], s=0.3, c="tab:blue", alpha=0.35,
               label="target", rasterized=True)
    ax.scatter(moved[:, 0], moved[:, 1], s=0.3, c="tab:orange", alpha=0.35,
               label="source", rasterized=True)
    ax.set_xlim(low[0] - pad, high[0] + pad)
    ax.set_ylim(low[1] - pad, high[1] + pad)
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.set_xlabel(f"target's 1st principal axis ({units})")
    ax.set_ylabel(f"target's 2nd principal axis ({units})")
    ax.legend(markerscale=20, loc="upper right")
  fig.suptitle("Orthographic projection onto the target cloud's two main axes", fontsize=10)
  fig.tight_layout()
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110)
  return path


def write_aligned(path, source: np.ndarray, target: np.ndarray,
                  transform: np.ndarray) -> pathlib.Path:
  """Both clouds in the target frame, source orange and target blue, as one .ply/.pcd."""
  import open3d as o3d  # pylint: disable=g-import-not-at-top
  path = pathlib.Path(path)
  if path.suffix.lower() not in (".ply", ".pcd"):
    raise InputError(f"--save_aligned {path}: use a .ply or .pcd file (a coloured point cloud).")
  moved = metrics.transform_points(transform, np.asarray(source, np.float64))
  colours = np.concatenate([np.tile([1.0, 0.5, 0.05], (len(moved), 1)),
                            np.tile([0.12, 0.47, 0.71], (len(target), 1))])
  cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
      np.concatenate([moved, np.asarray(target, np.float64)])))
  cloud.colors = o3d.utility.Vector3dVector(colours)
  path.parent.mkdir(parents=True, exist_ok=True)
  if not o3d.io.write_point_cloud(str(path), cloud):
    raise OSError(f"open3d could not write {path}.")
  return path
