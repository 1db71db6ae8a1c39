"""`spinnet-register`: aligns point clouds, says how far to trust the result, writes it out.

The command's user-facing text is USAGE (its --help). It registers one pair, a --pairs file or a
--sequence through `spinnet_jax.registration.pipeline`, prints each transform with its verdict and
writes what `register_output` knows how to write. Exit status: 0 registered and likely correct, 3
likely wrong (many pairs: any pair likely wrong or failed), 1 no transform, 2 bad input. Also
`python -m spinnet_jax.cli.register`. Nothing in this module acts at import.
"""

from __future__ import annotations

import argparse
import logging
import pathlib
import sys
from typing import Optional, Sequence

import numpy as np

# Only modules that import neither JAX nor open3d: the command line is parsed and checked
# first, so that a mistyped flag costs a second, not the seconds JAX and open3d take to import.
from spinnet_jax.storage import io
from spinnet_jax.registration import metrics
from spinnet_jax.cli import common, register_output, register_pairs, scene
from spinnet_jax.cli.common import (PRECISION_HELP, PRECISIONS, plain_log_lines,
                                    quiet_startup_noise, report_user_error, user_errors)
from spinnet_jax.cli.register_output import plot_before_after, unscale_transform, write_aligned
from spinnet_jax.errors import InputError, RegistrationError


def scale_warning(points: np.ndarray, preset, name: str = "cloud",
                  units: Optional[str] = None) -> Optional[str]:
  """A sentence when the cloud's point spacing or size does not fit the preset, else None.

  The same hint `describe` gives (`input_checks.scale_hint`: what was measured, what to pass),
  but for every cloud up front, before any keypoint is described. `preset` is a `Preset` or its
  support radius; `units` what converted the cloud ("--units ft"), None if nothing did.
  """
  from spinnet_jax.descriptor import input_checks  # pylint: disable=g-import-not-at-top
  return input_checks.scale_hint(points, preset, name, units=units) or None


def _position(text: str) -> np.ndarray:
  try:
    values = [float(v) for v in text.split(",")]
  except ValueError:
    values = []
  if len(values) != 3 or not np.isfinite(values).all():
    raise argparse.ArgumentTypeError(f"expected x,y,z (three numbers), got {text!r}")
  return np.asarray(values)


# What `spinnet-register --help` opens with (the module docstring is for developers).
USAGE = """Aligns point clouds with SpinNet descriptors, SC2-PCR and ICP; says how far to trust it.

  spinnet-register source.ply target.ply --out T.txt --plot before_after.png
  spinnet-register scan_mm_1.ply scan_mm_2.ply --units mm        # clouds in millimetres
  spinnet-register tile_1.laz tile_2.laz --preset kitti --keypoints random:5000   # airborne
  spinnet-register --pairs pairs.txt --table results.csv         # lines "source target"
  spinnet-register --sequence scan_*.ply --table poses.json      # each scan onto the previous
  spinnet-register a.ply b.ply --descriptors desc/               # spinnet-describe's output

Reads .ply, .pcd, .npz, .npy, .pth, KITTI .bin and .las/.laz (pip install "spinnet-jax[las]")
files, in metres for the published models: --units (m, cm, mm, ft, us-ft) or --scale converts
every coordinate you give (the clouds, --sensor, keypoint files of coordinates), and a LAS/LAZ
header's CRS unit is used when neither is given. It prints the 4x4 transform that moves the
source into the target's frame, its fitness and inlier RMSE, all in the files' own units (the
lines say which), and a verdict: the probability that the transform is within the benchmark's
success thresholds (RRE < 15 deg and RTE < one support radius: 30 cm for the 3dmatch preset),
calibrated on held-out 3DMatch scenes and not validated for the outdoor presets
(docs/registration.md; outdoor and aerial data: its section on them). --keypoints
adaptive:250:2000 describes 250 keypoints a cloud first and doubles them only while the verdict's
probability is below 0.97 (adaptive:250:2000:STOP for another). The estimator is SC2-PCR
(--estimator ransac: RANSAC). With --pairs or --sequence every cloud is described once, however
many pairs it is in; with --descriptors DIR the keypoints and descriptors of
`spinnet-describe ... --output_dir DIR` are read instead (DIR/<stem>.npz, verified).

  spinnet-register --scene 'scans/*.ply' --out poses.json --merged scene.ply --plot scene.png

Exit status: 0 registered and likely correct; 3 registered but likely wrong (or, for many pairs,
any pair likely wrong or failed; for --scene, some scans not placed); 1 no transform found; 2 bad
input (one error line; --verbose adds the traceback).
"""


class _Parser(argparse.ArgumentParser):
  """argparse that reports a bad command line as one `prog: error:` line, exit status 2."""

  def error(self, message):
    print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
    sys.exit(2)


def _parser() -> argparse.ArgumentParser:
  parser = _Parser(prog="spinnet-register", description=USAGE,
                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("clouds", nargs="*", metavar="CLOUD",
                      help="source (the cloud to move) and target (the one that stays); with "
                           "--sequence, the scans in order (.ply/.pcd/.npz/.npy/.pth/.bin/.las/"
                           ".laz)")
  parser.add_argument("--pairs", default=None, metavar="FILE",
                      help="register many pairs: a text file of 'source target' lines (paths "
                           "relative to the file's folder; # starts a comment)")
  parser.add_argument("--sequence", action="store_true",
                      help="register each CLOUD onto the previous one and chain the poses into "
                           "the first one's frame")
  parser.add_argument("--scene", nargs="+", default=None, metavar="SCANS",
                      help="place every scan of a scene in one frame (quoted globs, paths or "
                           "list files): candidate pairs registered, a pose graph, one pose per "
                           "scan into the first scan's frame; with --out poses.json (or .log, "
                           "3DMatch's pair format), --merged, --plot (a view from above)")
  parser.add_argument("--edge_probability", type=float, default=None, metavar="P",
                      help="with --scene: the verdict probability from which a registered pair "
                           "joins the pose graph (default 0.85, stricter than 'likely correct': "
                           "a wrong edge can move a whole group of scans; docs/registration.md)")
  parser.add_argument("--no_free_space", action="store_true",
                      help="for scans not in their sensors' frames, such as merged or "
                           "georeferenced tiles: the verdict does not read how much of one "
                           "scan the transform puts in the space the other's sensor sees "
                           "through (each scan's sensor is --sensor in its own frame, default "
                           "the origin), and with --scene such edges are kept, not rejected")
  parser.add_argument("--merged", default=None, metavar="FILE",
                      help="with --scene: the placed scans as one cloud (.ply/.pcd), coloured "
                           "by scan, thinned to the preset's voxel")
  parser.add_argument("--table", default=None, metavar="FILE",
                      help="write the results (transform, verdict, timings per pair) as .csv or "
                           ".json")
  parser.add_argument("--correspondences", default=None, metavar="PATH",
                      help="write the mutual matches (coordinates and residual) as CSV: a file "
                           "for one pair, a folder (one file per pair) for many")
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
                      help="random:COUNT, voxel:SIZE:COUNT (SIZE in metres, after --units or "
                           "--scale), fps:COUNT, adaptive:START:CAP[:STOP] (START a cloud, "
                           "doubled up to CAP while the verdict's probability is below STOP, "
                           "default 0.8), or SOURCE_FILE,TARGET_FILE of indices or "
                           "coordinates (coordinates in the clouds' units: --units and --scale "
                           "convert them too) (default random:1000; about 0.1 s per keypoint on "
                           "a 2-core CPU)")
  parser.add_argument("--num_keypoints", type=int, default=None,
                      help="shorthand for --keypoints random:COUNT")
  parser.add_argument("--sensor", type=_position, default=None, metavar="X,Y,Z",
                      help="sensor position in the source's frame (and the target's, unless "
                           "--target_sensor); default the origin")
  parser.add_argument("--target_sensor", type=_position, default=None, metavar="X,Y,Z",
                      help="sensor position in the target's frame (default: --sensor)")
  common.add_unit_arguments(parser, "every coordinate you give (the clouds, --sensor and "
                             "--target_sensor, keypoint files of coordinates; index files need "
                             "nothing; --ground_truth stays in the files' units)")
  parser.add_argument("--seed", type=int, default=0,
                      help="seeds keypoints, patches and RANSAC (each cloud's draw also depends "
                           "on its points, so a pair gives the same result alone or in --pairs)")
  parser.add_argument("--estimator", choices=("sc2", "ransac"), default="sc2",
                      help="sc2 (default: SC2-PCR on the nearest descriptors both ways: each "
                           "source keypoint's nearest target and each target keypoint's nearest "
                           "source) or ransac (RANSAC on the mutual matches)")
  parser.add_argument("--descriptors", default=None, metavar="DIR",
                      help="read each cloud's keypoints and descriptors from DIR/<stem>.npz, "
                           "written by spinnet-describe with the same model, instead of "
                           "describing: every stored keypoint, or with --keypoints the first "
                           "rows of the same sampling (the same seed gives the result of "
                           "registering directly)")
  parser.add_argument("--precision", choices=PRECISIONS, default="float32",
                      help="the network's arithmetic: " + PRECISION_HELP)
  parser.add_argument("--icp", choices=("point_to_point", "point_to_plane"),
                      default="point_to_point",
                      help="ICP refinement: point_to_point (default) or point_to_plane (normals "
                           "estimated from the target)")
  parser.add_argument("--no-icp", dest="no_icp", action="store_true", help="skip ICP refinement")
  parser.add_argument("--cache_dir", default=None,
                      help="descriptor cache folder to read and fill (evaluate.py's, e.g. "
                           "$SPINNET_JAX_HOME/descriptor_cache); default: describe anew")
  parser.add_argument("--ground_truth", default=None,
                      help="optional 4x4 ground truth (text, in the files' units): also print "
                           "RRE and RTE, the RTE measured where the points are: the distance "
                           "between where the estimate and the truth move the source cloud's "
                           "centroid (of its voxel-downsampled points), not between the two "
                           "translation columns, which a small rotation error moves far for "
                           "clouds far from their origin")
  parser.add_argument("--verbose", action="store_true",
                      help="show tracebacks, debug logs and JAX's own messages")
  return parser


def _check_arguments(parser, args) -> None:
  """Refuses contradictory or out-of-range arguments (one error line, exit 2)."""
  if args.keypoints and args.num_keypoints is not None:
    parser.error("give --keypoints or --num_keypoints, not both.")
  if args.num_keypoints is not None and args.num_keypoints < 1:
    parser.error(f"--num_keypoints {args.num_keypoints}: give a positive count (default 1000).")
  common.check_unit_arguments(parser, args)
  if args.scene:
    clash = [flag for flag, given in (("CLOUD", args.clouds), ("--pairs", args.pairs),
                                      ("--sequence", args.sequence),
                                      ("--save_aligned", args.save_aligned),
                                      ("--ground_truth", args.ground_truth),
                                      ("--target_sensor", args.target_sensor),
                                      ("--table", args.table),
                                      ("--correspondences", args.correspondences)) if given]
    if clash:
      parser.error(f"--scene reads its scans itself and writes --out, --merged and --plot: "
                   f"give no {', '.join(clash)}.")
    if args.edge_probability is not None and not 0.0 <= args.edge_probability <= 1.0:
      parser.error(f"--edge_probability {args.edge_probability}: give a probability from 0 to 1.")
    return
  if args.merged:
    parser.error("--merged is for --scene.")
  if args.edge_probability is not None:
    parser.error("--edge_probability is for --scene.")
  many = args.pairs is not None or args.sequence
  if args.pairs is not None and (args.sequence or args.clouds):
    parser.error("--pairs reads the clouds from its file: give no CLOUD and no --sequence.")
  if args.sequence and len(args.clouds) < 2:
    parser.error("--sequence needs at least two clouds.")
  if not many and len(args.clouds) != 2:
    parser.error(f"give a source and a target cloud (got {len(args.clouds)} paths), or --pairs "
                 "FILE, or --sequence CLOUD...")
  if many and args.target_sensor is not None:
    parser.error("--target_sensor is for one pair: with --pairs or --sequence a cloud can be a "
                 "source and a target, so every cloud takes --sensor.")
  if args.descriptors is not None and args.keypoints and "," in args.keypoints:
    parser.error("--descriptors DIR reads the keypoints stored with the descriptors: "
                 "--keypoints may take their first rows (random:500 of a random:1000 file), "
                 "not other files.")
  if many:
    single_only = [f"--{name}" for name in ("out", "plot", "save_aligned", "ground_truth")
                   if getattr(args, name)]
    if single_only or (args.keypoints and "," in args.keypoints):
      parser.error(f"{', '.join(single_only) or '--keypoints FILE,FILE'} is for one pair; with "
                   "many pairs use --table and --correspondences.")


def main(argv: Optional[Sequence[str]] = None) -> int:
  parser = _parser()
  args = parser.parse_args(argv)
  _check_arguments(parser, args)
  quiet_startup_noise()
  plain_log_lines(args.verbose)
  keypoints = args.keypoints or (None if args.num_keypoints is None else
                                 f"random:{args.num_keypoints}")
  if keypoints is None and args.descriptors is None:
    keypoints = "random:1000"  # the library's default (pipeline.DEFAULT_KEYPOINTS)
  sensor = None
  if args.sensor is not None or args.target_sensor is not None:
    src_sensor = np.zeros(3) if args.sensor is None else args.sensor
    sensor = (src_sensor, src_sensor if args.target_sensor is None else args.target_sensor)
  icp = False if args.no_icp else args.icp
  from spinnet_jax.registration import pipeline  # pylint: disable=g-import-not-at-top  (JAX)
  try:
    if args.table and pathlib.Path(args.table).suffix.lower() not in (".csv", ".json"):
      raise InputError(f"--table {args.table}: use a .csv or .json file.")
    if args.scene:
      return scene.run(args, keypoints, sensor, icp, _load_model, scale_warning)
    if args.pairs is not None or args.sequence:
      return register_pairs.run(args, keypoints, sensor, icp, _load_model, scale_warning,
                                _stored)
    source, target = (io.read_point_cloud(p) for p in args.clouds)
    units = common.file_scale(args, args.clouds)
    scale = units.factor
    truth = io.read_transform(args.ground_truth) if args.ground_truth else None
    if args.save_aligned and pathlib.Path(args.save_aligned).suffix.lower() not in (".ply",
                                                                                      ".pcd"):
      raise InputError(f"--save_aligned {args.save_aligned}: use a .ply or .pcd file.")
    model = _load_model(args)
    for cloud, name in ((source, f"source {args.clouds[0]}"), (target, f"target {args.clouds[1]}")):
      warning = scale_warning(cloud * scale, model.preset, name, units.given)
      if warning:
        logging.warning("%s", warning)
    result = pipeline.register(
        source * scale, target * scale, model=model,
        keypoints=_keypoints_in_metres(keypoints, source, target, scale),
        sensor=None if sensor is None else tuple(scale * p for p in sensor), seed=args.seed,
        icp=icp, precision=args.precision, cache_dir=args.cache_dir, estimator=args.estimator,
        descriptors=_stored(args, args.clouds, scale).get("descriptors"),
        free_space=not args.no_free_space)
  except RegistrationError as e:
    report_user_error("spinnet-register", e, args.verbose)
    return 1
  except user_errors() as e:
    report_user_error("spinnet-register", e, args.verbose)
    return 2
  # Everything printed and written is in the files' units (`label`), as the user gave them.
  label = units.label
  transform = unscale_transform(result.transform, scale)
  np.set_printoptions(precision=6, suppress=True)
  print(f"Transform (source -> target; translation in {label}):")
  print(transform)
  print(f"fitness {result.fitness:.4f}  inlier RMSE {result.inlier_rmse / scale:.4f} {label}  "
        f"mutual matches {result.num_matches}")
  if keypoints and str(keypoints).startswith("adaptive"):
    print(f"keypoints a cloud: {' -> '.join(map(str, result.keypoint_rounds))} "
          f"({result.patches_described} patches described)")
  print(result.verdict.line())
  if truth is not None:
    # Measured where the points are, not at the files' origin (translation_error_at).
    centre = register_output.source_centroid(source * scale, model.preset.support_radius) / scale
    rte = register_output.translation_error_at(transform, truth, centre)
    print(f"RRE {metrics.rotation_error_deg(transform, truth):.3f} deg  RTE {rte:.4g} {label} "
          f"({100 * scale * rte:.2f} cm; at the source cloud's centroid)")
  if args.out:
    print(f"wrote {io.write_transform(args.out, transform)}")
  if args.plot:
    print(f"wrote {plot_before_after(source, target, transform, args.plot, units=label)}")
  if args.save_aligned:
    print(f"wrote {write_aligned(args.save_aligned, source, target, transform)}")
  if args.table:
    one = pipeline.PairResult(args.clouds[0], args.clouds[1], result)
    print(f"wrote {register_output.write_table([one], args.table, scale, units=label)}")
  if args.correspondences:
    written = register_output.write_correspondences(result, args.correspondences, scale)
    print(f"wrote {written} (coordinates in {label})")
  if not result.verdict.likely_correct:
    print("spinnet-register: the transform is likely wrong (exit status 3): check the overlap "
          "and units, give the sensor positions, or try more keypoints.", file=sys.stderr)
    return 3
  return 0


def _keypoints_in_metres(keypoints, source: np.ndarray, target: np.ndarray, scale: float):
  """--keypoints, with SOURCE_FILE,TARGET_FILE read here and converted as the clouds are.

  Coordinates in a keypoint file are in the clouds' units, so they are multiplied by the same
  factor; an index picks the same point of the cloud either way. Specs pass through (they are
  drawn from the converted clouds).
  """
  if not keypoints or "," not in keypoints:
    return keypoints
  from spinnet_jax import keypoints as keypoints_lib  # pylint: disable=g-import-not-at-top
  files = [f.strip() for f in keypoints.split(",")]
  if len(files) != 2:
    raise InputError(f"--keypoints {keypoints}: give two files, SOURCE_FILE,TARGET_FILE.")
  return tuple(keypoints_lib.read_keypoint_file(f, cloud) * scale
               for f, cloud in zip(files, (source, target)))


def _stored(args, paths, scale: float) -> dict:
  """register's `descriptors=` for --descriptors DIR: {path: DIR/<stem>.npz}, or nothing.

  Each file must have been described from its cloud multiplied by this run's factor (what
  spinnet-describe records), since its keypoints are in those units.
  """
  if args.descriptors is None:
    return {}
  from spinnet_jax.storage import describe_many  # pylint: disable=g-import-not-at-top
  folder = pathlib.Path(args.descriptors)
  if not folder.is_dir():
    raise FileNotFoundError(f"--descriptors {folder}: no such folder (spinnet-describe "
                            "--output_dir writes it).")
  files = {str(p): folder / f"{pathlib.Path(p).stem}.npz" for p in paths}
  for path, file in files.items():
    recorded = describe_many.recorded_scale(file) if file.is_file() else None
    if recorded is not None and abs(recorded / scale - 1) > 1e-9:
      raise InputError(f"{file} was described from {path} multiplied by {recorded:g}, and this "
                       f"run multiplies it by {scale:g}: give both commands the same --units "
                       "or --scale.")
  return {"descriptors": files}


def _load_model(args):
  import spinnet_jax  # pylint: disable=g-import-not-at-top  (JAX only once inputs are good)
  spinnet_jax.enable_persistent_cache()
  return spinnet_jax.load_pretrained(args.model or args.preset or "3dmatch", preset=args.preset)


if __name__ == "__main__":
  sys.exit(main())
