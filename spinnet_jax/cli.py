"""`spinnet-register`, and what every entry point shares: quiet start-up, user errors, unit hints.

  spinnet-register source.ply target.ply [--preset 3dmatch] [--model PATH] [--out T.txt]
                   [--plot before_after.png] [--save_aligned aligned.ply]
                   [--keypoints random:1000] [--sensor x,y,z] [--no-icp]
                   [--precision float32|bfloat16] [--ground_truth T_gt.txt] [--verbose]

Reads .ply/.pcd/.npz/.npy/.pth/KITTI .bin, warns when the clouds' scale does not fit the preset,
prints the 4x4 transform taking the source into the target frame, its fitness and inlier RMSE,
and writes a before/after picture. Exit status: 0 registered, 1 registration failed, 2 bad input.
Also `python -m spinnet_jax.cli`. `evaluate.py` and `train.py` use `quiet_startup_noise` and
`report_user_error` from here; nothing in this module acts at import.
"""

from __future__ import annotations

import argparse
import logging
import os
import pathlib
import sys
import traceback
from typing import Optional, Sequence

import numpy as np

from spinnet_jax import input_checks, io, metrics
from spinnet_jax.errors import InputError
from spinnet_jax.network import PRECISIONS

# How the entry points' --precision is documented (spinnet-register here, evaluate.py).
PRECISION_HELP = ("float32 (default; parity with the published model) or bfloat16 (opt-in, "
                  "for GPUs' tensor cores; not faster on CPU; descriptors within cosine ~0.9999 "
                  "of float32's; README \"Speed\" has the measured cost)")


def quiet_startup_noise() -> None:
  """Drops start-up and file-operation lines a user mistakes for errors; for entry points only.

  JAX logs "Unable to initialize backend 'tpu'" when it probes the TPU plugin on a machine without
  one, and matplotlib logs that it is building its font cache on first use. Only those exact
  messages are filtered, so a GPU (or a failing GPU plugin, which raises) is never hidden. Orbax
  logs every file operation at INFO through absl's logger; its records below WARNING are dropped.
  These filters are process-wide, which is why the library never installs them itself.
  """

  def tpu_probe(record: logging.LogRecord) -> bool:
    return not record.getMessage().startswith("Unable to initialize backend 'tpu'")

  def font_cache(record: logging.LogRecord) -> bool:
    return "building the font cache" not in record.getMessage()

  def orbax_below_warning(record: logging.LogRecord) -> bool:
    return record.levelno >= logging.WARNING or f"{os.sep}orbax{os.sep}" not in record.pathname

  logging.getLogger("jax._src.xla_bridge").addFilter(tpu_probe)
  logging.getLogger("matplotlib.font_manager").addFilter(font_cache)
  logging.getLogger("absl").addFilter(orbax_below_warning)


def user_errors() -> tuple[type[BaseException], ...]:
  """Exceptions that mean bad input or setup (a file, a folder, the weights), not a bug.

  The project's own `SpinNetInputError` (every input check raises one; the file-format errors
  `io.PointCloudError`, `CheckpointFormatError`, ... are kinds of it), a missing or unreadable
  file or folder, and weights that cannot be fetched. Not `ValueError` as such: one raised from
  inside the library is a bug, and shows its traceback.
  """
  from spinnet_jax import weights  # pylint: disable=g-import-not-at-top
  return (InputError, FileNotFoundError, PermissionError, IsADirectoryError,
          NotADirectoryError, weights.WeightsUnavailableError)


def report_user_error(prog: str, error: BaseException, verbose: bool) -> None:
  """Prints `prog: error: message` on stderr (with the traceback when `verbose`)."""
  if verbose:
    traceback.print_exception(error)
  print(f"{prog}: error: {error}", file=sys.stderr)
  if not verbose:
    print(f"{prog}: rerun with --verbose for the traceback.", file=sys.stderr)


def scale_warning(points: np.ndarray, support_radius: float, name: str = "cloud") -> Optional[str]:
  """A sentence when the cloud's size does not fit a descriptor radius, else None.

  The same hint `describe` gives (`input_checks.scale_hint`), but for every cloud up front,
  before any keypoint is described.
  """
  return input_checks.scale_hint(input_checks.cloud_extent(points), support_radius,
                                 name) or None


def plot_before_after(source: np.ndarray, target: np.ndarray, transform: np.ndarray,
                      path, max_points: int = 20_000) -> pathlib.Path:
  """Two panels (identity, estimate) projected on the target's two main axes, same ranges."""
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
    ax.set_xlabel("target's 1st principal axis (m)")
    ax.set_ylabel("target's 2nd principal axis (m)")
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


def _position(text: str) -> np.ndarray:
  try:
    values = [float(v) for v in text.split(",")]
  except ValueError:
    values = []
  if len(values) != 3 or not np.isfinite(values).all():
    raise argparse.ArgumentTypeError(f"expected x,y,z (three numbers), got {text!r}")
  return np.asarray(values)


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
  parser.add_argument("--save_aligned", default=None,
                      help="write both clouds, coloured, in the target frame (.ply/.pcd)")
  parser.add_argument("--keypoints", default=None,
                      help="random:COUNT, voxel:SIZE:COUNT, fps:COUNT, or SOURCE_FILE,TARGET_FILE "
                           "of indices or coordinates (default random:1000; about 0.1 s per "
                           "keypoint on a 2-core CPU)")
  parser.add_argument("--num_keypoints", type=int, default=None,
                      help="shorthand for --keypoints random:COUNT")
  parser.add_argument("--sensor", type=_position, default=None, metavar="X,Y,Z",
                      help="sensor position in the source's frame (and the target's, unless "
                           "--target_sensor); default the origin")
  parser.add_argument("--target_sensor", type=_position, default=None, metavar="X,Y,Z",
                      help="sensor position in the target's frame (default: --sensor)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--precision", choices=PRECISIONS, default="float32",
                      help="the network's arithmetic: " + PRECISION_HELP)
  parser.add_argument("--no-icp", dest="icp", action="store_false", help="skip ICP refinement")
  parser.add_argument("--ground_truth", default=None,
                      help="optional 4x4 ground truth (text): also print RRE and RTE")
  parser.add_argument("--verbose", action="store_true", help="show tracebacks and debug logs")
  return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
  args = _parser().parse_args(argv)
  quiet_startup_noise()
  logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                      format="%(levelname)s %(message)s")
  if not args.verbose:  # absl/orbax/jax chatter at INFO is not for a command-line user
    for name in ("jax", "absl", "orbax"):
      logging.getLogger(name).setLevel(logging.WARNING)
  if args.keypoints and args.num_keypoints is not None:
    print("spinnet-register: error: give --keypoints or --num_keypoints, not both.",
          file=sys.stderr)
    return 2
  keypoints = args.keypoints or f"random:{args.num_keypoints or 1000}"
  sensor = None
  if args.sensor is not None or args.target_sensor is not None:
    src_sensor = np.zeros(3) if args.sensor is None else args.sensor
    sensor = (src_sensor, src_sensor if args.target_sensor is None else args.target_sensor)
  from spinnet_jax import registration  # pylint: disable=g-import-not-at-top  (open3d)
  try:
    source, target = io.read_point_cloud(args.source), io.read_point_cloud(args.target)
    truth = io.read_transform(args.ground_truth) if args.ground_truth else None
    if args.save_aligned and pathlib.Path(args.save_aligned).suffix.lower() not in (".ply",
                                                                                      ".pcd"):
      raise InputError(f"--save_aligned {args.save_aligned}: use a .ply or .pcd file.")
    import spinnet_jax  # pylint: disable=g-import-not-at-top  (JAX only once inputs are good)
    spinnet_jax.enable_persistent_cache()
    model = spinnet_jax.load_pretrained(args.model or args.preset or "3dmatch",
                                        preset=args.preset)
    for cloud, name in ((source, f"source {args.source}"), (target, f"target {args.target}")):
      warning = scale_warning(cloud, model.preset.support_radius, name)
      if warning:
        logging.warning("%s", warning)
    result = registration.register(source, target, model=model, keypoints=keypoints,
                                   sensor=sensor, seed=args.seed, icp=args.icp,
                                   precision=args.precision)
  except registration.RegistrationError as e:
    report_user_error("spinnet-register", e, args.verbose)
    return 1
  except user_errors() as e:
    report_user_error("spinnet-register", e, args.verbose)
    return 2
  np.set_printoptions(precision=6, suppress=True)
  print("Transform (source -> target):")
  print(result.transform)
  print(f"fitness {result.fitness:.4f}  inlier RMSE {result.inlier_rmse:.4f}  "
        f"mutual matches {result.num_matches}")
  if truth is not None:
    print(f"RRE {metrics.rotation_error_deg(result.transform, truth):.3f} deg  "
          f"RTE {100 * metrics.translation_error(result.transform, truth):.2f} cm")
  if args.out:
    print(f"wrote {io.write_transform(args.out, result.transform)}")
  if args.plot:
    print(f"wrote {plot_before_after(source, target, result.transform, args.plot)}")
  if args.save_aligned:
    print(f"wrote {write_aligned(args.save_aligned, source, target, result.transform)}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
