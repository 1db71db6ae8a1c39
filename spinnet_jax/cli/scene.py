"""`spinnet-register --scene`: a whole scene's scans into one frame, and what it writes.

`run(args, ...)` reads the scans (a quoted glob, several paths, or a list file), runs
`spinnet_jax.reconstruct` and writes:

* `--out poses.json`: {"reference", "units", "poses": {scan: 4x4 row-major lists mapping the scan's
  frame into the reference scan's, translations in the files' units}, "groups", "unplaced",
  "edges": [{source, target, used, why, probability, transform}], "candidates", "timings"};
  `--out poses.log`: 3DMatch's gt.log layout, one "i j N" line and 4x4 matrix mapping scan j
  into scan i for every pair of placed scans (i, j their numbers in cloud_bin_<n> names, else
  their positions; N the number of scans), which the benchmark's scripts read;
* `--merged scene.ply`: the placed scans in the reference frame, coloured by scan and thinned
  to the preset's voxel (radius / 12);
* `--plot scene.png`: the placed scans seen from above (the merged cloud's two main axes), one
  colour per scan.

Exit status 0 when every scan is placed, 3 when some are not (they are named), 2 on bad input.
"""

from __future__ import annotations

import pathlib
import re
import sys

import numpy as np

from spinnet_jax.errors import InputError


def scan_paths(spec: list[str]) -> list[str]:
  """The scans of --scene: quoted globs, paths or list files, in order, each once."""
  from spinnet_jax.storage import describe_many  # pylint: disable=g-import-not-at-top
  paths = [c.source for c in describe_many.file_inputs(spec)]
  if len(paths) < 2:
    raise InputError(f"--scene {' '.join(spec)}: found {len(paths)} scan(s); a scene needs at "
                     "least two.")
  return paths


def _number(name: str, position: int) -> int:
  found = re.search(r"(\d+)$", name)
  return int(found.group(1)) if found else position


def write_poses(result, path, scale: float, units: str) -> pathlib.Path:
  """The poses file: JSON (every field) or 3DMatch's .log layout (relative poses)."""
  from spinnet_jax import files  # pylint: disable=g-import-not-at-top
  path = pathlib.Path(path)
  poses = {name: _in_file_units(pose, scale) for name, pose in result.poses.items()}
  if path.suffix.lower() == ".log":
    names = list(poses)
    numbers = {name: _number(pathlib.Path(name).stem, k) for k, name in enumerate(names)}
    lines = []
    for a in range(len(names)):
      for b in range(a + 1, len(names)):
        i, j = names[a], names[b]
        matrix = np.linalg.inv(poses[i]) @ poses[j]  # scan j into scan i (gt.log's direction)
        lines.append(f"{numbers[i]}\t{numbers[j]}\t{sum(len(g) for g in result.groups)}")
        lines += ["  ".join(f"{v:.9e}" for v in row) for row in matrix]
    files.write_text(path, "\n".join(lines) + "\n")
    return path
  if path.suffix.lower() != ".json":
    raise InputError(f"--out {path}: with --scene, use .json (every field) or .log (3DMatch's "
                     "pair format).")
  edges = []
  for edge in result.edges:
    entry = edge.to_dict()
    if entry["transform"] is not None:
      entry["transform"] = _in_file_units(np.asarray(entry["transform"]), scale).tolist()
    edges.append(entry)
  files.write_json(path, {
      "reference": result.reference, "units": units,
      "poses": {name: np.round(pose, 9).tolist() for name, pose in poses.items()},
      "groups": result.groups, "unplaced": result.unplaced, "edges": edges,
      "candidates": result.candidates, "timings": result.timings}, indent=1)
  return path


def _in_file_units(transform: np.ndarray, scale: float) -> np.ndarray:
  out = np.array(transform, np.float64)
  out[:3, 3] /= scale
  return out


def merged_cloud(result, clouds: dict, voxel: float) -> tuple[np.ndarray, np.ndarray]:
  """(points in the reference frame, scan index per point), each scan thinned to `voxel`."""
  from spinnet_jax import keypoints  # pylint: disable=g-import-not-at-top
  from spinnet_jax.registration import metrics  # pylint: disable=g-import-not-at-top
  points, labels = [], []
  for n, (name, pose) in enumerate(result.poses.items()):
    thin = keypoints.voxel_downsample(clouds[name], voxel)
    points.append(metrics.transform_points(pose, thin))
    labels.append(np.full(len(thin), n))
  points = np.concatenate(points)
  labels = np.concatenate(labels)
  keep = keypoints.voxel_rows(points, voxel)
  return points[keep], labels[keep]


def _colours(labels: np.ndarray) -> np.ndarray:
  from matplotlib import colormaps  # pylint: disable=g-import-not-at-top
  table = colormaps["tab20"]
  return np.asarray([table(k % 20)[:3] for k in labels])


def write_merged(path, points: np.ndarray, labels: np.ndarray) -> pathlib.Path:
  import open3d as o3d  # pylint: disable=g-import-not-at-top
  path = pathlib.Path(path)
  if path.suffix.lower() not in (".ply", ".pcd"):
    raise InputError(f"--merged {path}: use a .ply or .pcd file (a coloured point cloud).")
  cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
  cloud.colors = o3d.utility.Vector3dVector(_colours(labels))
  path.parent.mkdir(parents=True, exist_ok=True)
  if not o3d.io.write_point_cloud(str(path), cloud):
    raise OSError(f"open3d could not write {path}.")
  return path


def plot_scene(path, points: np.ndarray, labels: np.ndarray, names: list, units: str,
               max_points: int = 60_000) -> pathlib.Path:
  """The placed scans from above: the merged cloud on its two main axes, a colour per scan."""
  from matplotlib.figure import Figure  # pylint: disable=g-import-not-at-top
  pick = np.random.default_rng(0).permutation(len(points))[:max_points]
  view_points, view_labels = points[pick], labels[pick]
  centre = view_points.mean(axis=0)
  _, _, axes = np.linalg.svd(view_points - centre, full_matrices=False)
  flat = (view_points - centre) @ axes[:2].T
  fig = Figure(figsize=(8, 8))
  ax = fig.add_subplot(1, 1, 1)
  ax.scatter(flat[:, 0], flat[:, 1], s=0.4, c=_colours(view_labels), rasterized=True)
  ax.set_aspect("equal")
  ax.set_xlabel(f"1st principal axis ({units})")
  ax.set_ylabel(f"2nd principal axis ({units})")
  ax.set_title(f"{len(names)} scans placed, seen along the scene's least spread axis",
               fontsize=10)
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110)
  return path


def run(args, keypoints, sensor, icp, load_model, scale_warning) -> int:
  """The --scene mode of spinnet-register (see the module docstring)."""
  import spinnet_jax  # pylint: disable=g-import-not-at-top  (JAX, once the inputs are good)
  from spinnet_jax.cli import common  # pylint: disable=g-import-not-at-top
  for name, suffixes in (("out", (".json", ".log")), ("merged", (".ply", ".pcd")),
                         ("plot", (".png",))):
    value = getattr(args, name)
    if value and pathlib.Path(value).suffix.lower() not in suffixes:
      raise InputError(f"--{name} {value}: with --scene, use {' or '.join(suffixes)}.")
  paths = scan_paths(args.scene)
  units, model, clouds, sensors = common.read_scaled_clouds(args, paths, load_model,
                                                           scale_warning, sensor)
  scale = units.factor
  bar = {} if args.edge_probability is None else {"min_probability": args.edge_probability}
  result = spinnet_jax.reconstruct(clouds, model=model, keypoints=keypoints, sensors=sensors,
                                   seed=args.seed, icp=icp, precision=args.precision,
                                   cache_dir=args.cache_dir, estimator=args.estimator,
                                   free_space=not args.no_free_space, **bar)
  used = sum(e.used for e in result.edges)
  print(f"{len(result.poses)} of {len(paths)} scans placed in {result.reference}'s frame from "
        f"{used} of {len(result.edges)} registered pairs ({result.candidates}); "
        f"{result.timings['register'] + result.timings['graph']:.0f} s after describing.")
  rejected = {}
  for edge in result.edges:
    if not edge.used:
      kind = edge.why.split(" (")[0].split(":")[0]
      rejected[kind] = rejected.get(kind, 0) + 1
  if rejected:
    print("rejected pairs: " + ", ".join(f"{n} {kind}" for kind, n in sorted(rejected.items())))
  for k, group in enumerate(result.groups[1:], start=2):
    print(f"group {k} (not linked to {result.reference}): {', '.join(group)}")
  if args.out:
    print(f"wrote {write_poses(result, args.out, scale, units.label)}")
  if args.merged or args.plot:
    voxel = model.preset.support_radius / 12
    points, labels = merged_cloud(result, clouds, voxel)
    points = points / scale  # the files' units
    if args.merged:
      print(f"wrote {write_merged(args.merged, points, labels)}")
    if args.plot:
      print(f"wrote {plot_scene(args.plot, points, labels, list(result.poses), units.label)}")
  if result.unplaced:
    print(f"spinnet-register: {len(result.unplaced)} scans are not placed (exit status 3): "
          f"{', '.join(result.unplaced[:10])}{' ...' if len(result.unplaced) > 10 else ''}",
          file=sys.stderr)
    return 3
  return 0
