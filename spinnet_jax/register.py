"""`spinnet-register`: align two scans with SpinNet descriptors, RANSAC and ICP.

  spinnet-register source.ply target.ply [--preset 3dmatch] [--model PATH] [--out T.txt]
                   [--plot before_after.png] [--num_keypoints 1000] [--no-icp]
                   [--ground_truth T_gt.txt]

Reads .ply/.pcd/.npz/.npy/.pth/KITTI .bin, warns when the clouds' scale does not fit the preset,
prints the 4x4 transform taking the source into the target frame, its fitness and inlier RMSE,
and writes a before/after picture (matplotlib, headless). Also `python -m spinnet_jax.register`.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import pathlib
import sys
import time
from typing import Optional, Sequence

import numpy as np

from spinnet_jax import io, metrics, registration


@dataclasses.dataclass(frozen=True)
class AlignResult:
  """What `align` found: the transform (source into target), its quality and the matching."""

  transform: np.ndarray
  fitness: float
  inlier_rmse: float
  num_matches: int
  ransac_transform: np.ndarray


def scale_warning(points: np.ndarray, support_radius: float, name: str = "cloud") -> Optional[str]:
  """A sentence when the cloud's size does not fit a descriptor radius in metres, else None."""
  extent = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
  if extent > 300 * support_radius:
    hint = (" this looks like millimetres (divide the coordinates by 1000)"
            if extent > 1000 * support_radius else " the scale may not fit")
    return (f"The {name} spans {extent:.4g} units; with support radius {support_radius:g} m"
            f"{hint}, or choose a preset for larger scenes (--preset kitti).")
  if extent < 2 * support_radius:
    return (f"The {name} spans only {extent:.4g} units, under two support radii "
            f"({support_radius:g} m): each descriptor would see the whole cloud. If the units are "
            "not metres, rescale; for small objects use a preset with a smaller radius.")
  return None


def sample_keypoints(points: np.ndarray, count: int, voxel_size: float, seed: int) -> np.ndarray:
  """`count` keypoints spread evenly over the surface: a random draw from a voxel grid."""
  grid = np.floor((points - points.min(axis=0)) / voxel_size).astype(np.int64)
  _, first = np.unique(grid, axis=0, return_index=True)
  candidates = points[np.sort(first)]
  rng = np.random.default_rng(seed)
  take = min(count, len(candidates))
  return candidates[np.sort(rng.choice(len(candidates), size=take, replace=False))]


def align(source: np.ndarray, target: np.ndarray, *, model="3dmatch", preset=None,
          num_keypoints: int = 1000, icp: bool = True, seed: int = 0,
          ransac_iterations: int = 50_000) -> AlignResult:
  """Registers `source` onto `target` (both (N, 3), metres); returns the transform and scores.

  Args:
    source: points to move.
    target: points that stay.
    model: preset name, weights/checkpoint path or loaded model (see `spinnet_jax.describe`).
    preset: geometry override; default the model's own preset.
    num_keypoints: keypoints per cloud.
    icp: refine RANSAC's estimate with point-to-point ICP.
    seed: seeds keypoints, patches and RANSAC.
    ransac_iterations: RANSAC iteration budget.
  """
  import spinnet_jax  # pylint: disable=g-import-not-at-top  (imports JAX: only when describing)
  loaded = spinnet_jax.load_pretrained(model, preset=preset)
  radius = loaded.preset.support_radius
  voxel = radius / 12  # 2.5 cm for the 3DMatch radius: the density the weights were trained at
  kp_src = sample_keypoints(source, num_keypoints, voxel, seed)
  kp_tgt = sample_keypoints(target, num_keypoints, voxel, seed + 1)
  start = time.perf_counter()
  desc_src = np.asarray(spinnet_jax.describe(source, kp_src, model=loaded, seed=seed))
  desc_tgt = np.asarray(spinnet_jax.describe(target, kp_tgt, model=loaded, seed=seed + 1))
  logging.info("Described %d + %d keypoints in %.1f s.", len(kp_src), len(kp_tgt),
               time.perf_counter() - start)
  ransac, matches = registration.register_descriptors(
      kp_src, kp_tgt, desc_src, desc_tgt, distance_threshold=radius / 6,
      max_iterations=ransac_iterations, seed=seed)
  logging.info("%d mutual matches; RANSAC fitness %.3f.", len(matches), ransac.fitness)
  src_down = sample_keypoints(source, len(source), voxel, 0)
  tgt_down = sample_keypoints(target, len(target), voxel, 0)
  transform = ransac.transform
  if icp:
    transform = registration.refine_with_icp(src_down, tgt_down, transform,
                                             distance_threshold=2 * voxel).transform
  check = registration.evaluate_alignment(src_down, tgt_down, transform,
                                          distance_threshold=2 * voxel)
  return AlignResult(transform, check.fitness, check.inlier_rmse, len(matches), ransac.transform)


def plot_before_after(source: np.ndarray, target: np.ndarray, transform: np.ndarray,
                      path, max_points: int = 20_000) -> pathlib.Path:
  """Two panels (identity, estimate): both clouds projected on the target's two main axes."""
  import matplotlib  # pylint: disable=g-import-not-at-top
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt  # pylint: disable=g-import-not-at-top
  rng = np.random.default_rng(0)
  pick = lambda p: p[rng.choice(len(p), size=min(max_points, len(p)), replace=False)]
  src, tgt = pick(source), pick(target)
  centre = tgt.mean(axis=0)
  # The target's two directions of largest spread give a readable view of scenes and scans.
  _, _, axes = np.linalg.svd(tgt - centre, full_matrices=False)
  view = lambda p: (p - centre) @ axes[:2].T
  fig, panels = plt.subplots(1, 2, figsize=(11, 5))
  for ax, moved, title in ((panels[0], src, "before (identity)"),
                           (panels[1], metrics.transform_points(transform, src), "after")):
    t2, s2 = view(tgt), view(moved)
    ax.scatter(t2[:, 0], t2[:, 1], s=0.2, c="tab:blue", label="target")
    ax.scatter(s2[:, 0], s2[:, 1], s=0.2, c="tab:orange", label="source")
    ax.set_title(title)
    ax.set_aspect("equal")
    ax.legend(markerscale=20, loc="upper right")
  fig.tight_layout()
  path = pathlib.Path(path)
  path.parent.mkdir(parents=True, exist_ok=True)
  fig.savefig(path, dpi=110)
  plt.close(fig)
  return path


def _parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(
      prog="spinnet-register", description=__doc__.split("\n\n")[0],
      formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("source", help="cloud to move (.ply/.pcd/.npz/.npy/.pth/.bin)")
  parser.add_argument("target", help="cloud that stays")
  parser.add_argument("--preset", default=None,
                      help="geometry preset (3dmatch, eth, kitti, ...); default: the model's")
  parser.add_argument("--model", default=None,
                      help="weights: preset name, official .pkl or checkpoint (default: --preset, "
                           "or 3dmatch)")
  parser.add_argument("--out", default=None, help="write the 4x4 transform here (text)")
  parser.add_argument("--plot", default=None, help="write a before/after PNG here")
  parser.add_argument("--num_keypoints", type=int, default=1000,
                      help="keypoints per cloud (about 0.1 s each on a 2-core CPU)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--no-icp", dest="icp", action="store_false", help="skip ICP refinement")
  parser.add_argument("--ground_truth", default=None,
                      help="optional 4x4 ground truth (text): also print RRE and RTE")
  return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
  args = _parser().parse_args(argv)
  logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
  try:
    source, target = io.read_point_cloud(args.source), io.read_point_cloud(args.target)
    truth = io.read_transform(args.ground_truth) if args.ground_truth else None
    import spinnet_jax  # pylint: disable=g-import-not-at-top  (JAX only once inputs are good)
    model = spinnet_jax.load_pretrained(args.model or args.preset or "3dmatch",
                                        preset=args.preset)
  except (FileNotFoundError, ValueError, RuntimeError) as e:
    print(f"spinnet-register: error: {e}", file=sys.stderr)
    return 2
  for cloud, name in ((source, f"source {args.source}"), (target, f"target {args.target}")):
    warning = scale_warning(cloud, model.preset.support_radius, name)
    if warning:
      logging.warning("%s", warning)
  result = align(source, target, model=model, num_keypoints=args.num_keypoints, icp=args.icp,
                 seed=args.seed)
  np.set_printoptions(precision=6, suppress=True)
  print("Transform (source -> target):")
  print(result.transform)
  print(f"fitness {result.fitness:.4f}  inlier RMSE {result.inlier_rmse:.4f}  "
        f"mutual matches {result.num_matches}")
  if truth is not None:
    print(f"RRE {metrics.rotation_error_deg(result.transform, truth):.3f} deg  "
          f"RTE {100 * metrics.translation_error(result.transform, truth):.2f} cm")
  if args.out:
    io.write_transform(args.out, result.transform)
    print(f"wrote {args.out}")
  if args.plot:
    print(f"wrote {plot_before_after(source, target, result.transform, args.plot)}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
