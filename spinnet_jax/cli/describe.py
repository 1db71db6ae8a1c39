"""`spinnet-describe`: SpinNet descriptors of many clouds into a folder, resumable, on N processes.

  spinnet-describe INPUT... --output_dir DIR [--keypoints random:N|voxel:S:N|fps:N|TEMPLATE]
                   [--model M] [--units m|cm|mm|ft|us-ft | --scale F] [--seed S]
                   [--precision P] [--batch_size B]
                   [--coordinator_address A --num_processes N --process_id I | --distributed
                    | --shard I/N]
  spinnet-describe --dataset NAME --data_dir D --output_dir DIR [...]

INPUT: cloud files (.ply/.pcd/.xyz/.npz/.npy/.pth/.bin, .las/.laz with pip install
"spinnet-jax[las]"), quoted globs ('scans/*.bin'), or list files (.txt/.lst, one path a line),
in metres for the published models: --units or --scale converts them (a LAS/LAZ header's CRS unit
is used when neither is given). Writes DIR/<cloud stem>.npz per cloud (keypoints in metres,
descriptors, model, preset, seed, precision, the scale applied and the unit it converts, package
version); a rerun skips clouds whose file verifies. On N processes each describes its share;
docs/scaling.md has the commands. Exit status: 0 done, 2 bad input. Also
`python -m spinnet_jax.cli.describe`.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import Optional, Sequence

# Only modules that import neither JAX nor open3d: arguments are checked before those load.
from spinnet_jax import distributed
from spinnet_jax.cli import common as cli
from spinnet_jax.errors import InputError

PROG = "spinnet-describe"


def _shard(text: str) -> tuple[int, int]:
  try:
    index, count = (int(v) for v in text.split("/"))
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected I/N (e.g. 0/4), got {text!r}") from None
  if count < 1 or not 0 <= index < count:
    raise argparse.ArgumentTypeError(f"{text}: I must be in 0..N-1")
  return index, count


def _parser() -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                   epilog=__doc__.split("\n\n", 2)[2],
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
  parser.add_argument("inputs", nargs="*", metavar="INPUT",
                      help="cloud files, quoted globs or list files")
  parser.add_argument("--output_dir", required=True, help="folder of the .npz results")
  parser.add_argument("--dataset", default=None,
                      help="describe a benchmark's fragments instead (the names evaluate.py "
                           "takes: 3dmatch, 3dlomatch, eth, kitti, synthetic, ...)")
  parser.add_argument("--data_dir", default=None, help="the --dataset's folder")
  parser.add_argument("--keypoints", default="random:1000",
                      help="random:COUNT, voxel:SIZE:COUNT, fps:COUNT, a keypoint file, or a "
                           "template with {stem} (e.g. kp/{stem}.txt); default random:1000, "
                           "spinnet-register's default, so its --descriptors route gives what "
                           "registering directly gives (about a minute a cloud on a 2-core "
                           "CPU). Counts are nested: rerun with random:5000 (the paper's "
                           "count) and each file grows by the 4,000 new keypoints only")
  parser.add_argument("--model", default="3dmatch",
                      help="preset name, official .pkl or training run (default 3dmatch)")
  parser.add_argument("--seed", type=int, default=0,
                      help="keypoint draws and patch sampling (with each cloud's points, as "
                           "spinnet-register draws them)")
  cli.add_unit_arguments(parser, "every cloud (and keypoint files of coordinates; index files "
                              "need nothing)")
  parser.add_argument("--precision", choices=cli.PRECISIONS, default="float32",
                      help="the network's arithmetic: " + cli.PRECISION_HELP)
  parser.add_argument("--batch_size", type=int, default=None,
                      help="patches per network call (default: the device's)")
  parser.add_argument("--shard", type=_shard, default=None, metavar="I/N",
                      help="only every N-th cloud from the I-th (0-based), without "
                           "jax.distributed: for independent jobs such as a SLURM job array")
  parser.add_argument("--verbose", action="store_true", help="show tracebacks and debug logs")
  distributed.add_arguments(parser)
  return parser


def _inputs(args):
  from spinnet_jax.storage import describe_many  # pylint: disable=g-import-not-at-top
  if args.dataset:
    if args.inputs:
      raise InputError("give INPUT files or --dataset, not both.")
    from spinnet_jax.evaluation import runner  # pylint: disable=g-import-not-at-top
    return describe_many.dataset_inputs(
        runner.make_dataset(args.dataset, args.data_dir, seed=args.seed))
  if not args.inputs:
    raise InputError("nothing to describe: give cloud files, globs or a list file, or "
                     "--dataset NAME --data_dir D.")
  return describe_many.file_inputs(args.inputs)


def main(argv: Optional[Sequence[str]] = None) -> int:
  parser = _parser()
  args = parser.parse_args(argv)
  cli.check_unit_arguments(parser, args)
  cli.quiet_startup_noise()
  logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                      format="%(levelname)s %(message)s")
  if not args.verbose:
    for name in ("jax", "absl", "orbax"):
      logging.getLogger(name).setLevel(logging.WARNING)
  try:
    # Joins the job before JAX does anything else (JAX's rule for jax.distributed).
    distributed.initialize_from_args(args)
    import spinnet_jax  # pylint: disable=g-import-not-at-top
    from spinnet_jax.storage import describe_many  # pylint: disable=g-import-not-at-top
    spinnet_jax.enable_persistent_cache()
    inputs = _inputs(args)
    units = cli.file_scale(args, [c.source for c in inputs])
    result = describe_many.describe_files(
        inputs, args.output_dir, keypoints=args.keypoints, model=args.model, seed=args.seed,
        precision=args.precision, batch_size=args.batch_size, shard=args.shard,
        scale=units.factor, units=units.label)
  except cli.user_errors() as e:
    cli.report_user_error(PROG, e, args.verbose)
    return 2
  import jax  # pylint: disable=g-import-not-at-top
  who = (f"process {jax.process_index()} of {jax.process_count()}: "
         if jax.process_count() > 1 else "")
  converted = "" if units.factor == 1 else f", clouds in {units.label} x {units.factor:.10g}"
  print(f"{who}{len(result.written)} described, {len(result.skipped)} already done "
        f"(verified) of {result.share} clouds in {result.seconds:.1f} s; {result.total} in all"
        f"{converted} -> {os.path.join(args.output_dir, '')}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
