r"""evaluate.py: the entry point of `spinnet_jax.evaluation.runner` (flags, run folder, exit
status).

What a user reads is USAGE below (`python evaluate.py --help`).
"""

import datetime
import json
import os
import pathlib
import sys

from absl import app, flags

# Only modules that import neither JAX nor open3d: the flags are parsed first, so that a mistyped
# one is reported at once. The evaluation modules (and their lists of data sets and protocols)
# come once the flags parsed (_check_names), or for --help.
from spinnet_jax import distributed
from spinnet_jax.cli import common as cli
from spinnet_jax.errors import InputError

FLAGS = flags.FLAGS
USAGE = """Evaluates SpinNet and FPFH descriptors side by side under the published protocols.

  python evaluate.py                        # the embedded synthetic benchmark, a few minutes
  python evaluate.py --dataset 3dmatch --data_dir data/3DMatch --num_keypoints 5000 \\
      --output results.json --plots plots/
  python evaluate.py --dataset synthetic --descriptor fpfh --keypoints fps:500
  python evaluate.py --precision bfloat16   # opt-in bfloat16 network (for GPUs)

Both descriptors see the same pairs and keypoints. The protocol (thresholds, keypoints, pairs,
matching) is printed first; the results JSON (one per descriptor), the table and the FMR curves go
into a run folder, results/<dataset>-<time>/ unless --run_dir, --output or --plots say otherwise.
Descriptors are cached per fragment in $SPINNET_JAX_HOME/descriptor_cache (--nocache to
recompute), so a rerun with other thresholds is matching only. A bad flag or input ends with one
error line and exit status 2 (--verbose adds the traceback and absl's log format).
"""
flags.DEFINE_string("dataset", "synthetic", "Benchmark to run, one of the data sets listed "
                    "below the flags with their --data_dir layouts.")
flags.DEFINE_string("data_dir", None, "Folder of the data set (not needed for synthetic).")
flags.DEFINE_string("model", None, "Preset name, official .pkl or training checkpoint "
                    "(default: the data set's preset).")
flags.DEFINE_string("preset", None, "Geometry preset override (default: the model's).")
flags.DEFINE_list("descriptor", ["spinnet", "fpfh"], "Descriptors to evaluate, comma-separated "
                  "(spinnet, fpfh).")
flags.DEFINE_integer("num_keypoints", None, "Keypoints per fragment (default 5000; 250 for the "
                     "synthetic benchmark so it runs in minutes on a CPU).", lower_bound=1)
flags.DEFINE_string("keypoints", None, "How keypoints are chosen where the benchmark ships no "
                    "keypoint files (and instead of them when given): random:COUNT, "
                    "voxel:SIZE:COUNT, fps:COUNT, adaptive:START:CAP (register's rounds: each "
                    "pair the first START keypoints, doubled while its verdict is not 'likely "
                    "correct'; --protocol default), or a path template of files of indices or "
                    "coordinates with {scene} and {fragment}. Default random:--num_keypoints.")
flags.DEFINE_integer("seed", 0, "Seeds keypoints, patches, rotations, RANSAC and synthetic data.")
flags.DEFINE_float("tau_1", 0.10, "Inlier distance threshold (m).")
flags.DEFINE_float("tau_2", 0.05, "Inlier ratio threshold of feature matching recall.")
flags.DEFINE_string("protocol", "default", "<default|published>: evaluation rules (--help "
                    "lists how they differ).")
flags.DEFINE_enum("estimator", "ransac", ["ransac", "sc2"],
                  "How registration recall's transform is estimated: ransac (the protocol's "
                  "RANSAC) or sc2 (SC2-PCR on the nearest descriptors both ways, "
                  "spinnet_jax.registration.sc2; --protocol default only, the published one is "
                  "the scripts' RANSAC). docs/evaluation.md compares them on six 3DMatch scenes.")
flags.DEFINE_bool("register", True, "Also estimate each pair's transform and report "
                  "registration recall.")
flags.DEFINE_integer("ransac_iterations", None, "RANSAC samples per pair at most (default: the "
                     "protocol's, 50,000; 'published' also stops after 1,000 hypotheses that "
                     "pass its checkers, the scripts' RANSACConvergenceCriteria(50000, 1000)).")
flags.DEFINE_list("scenes", None, "Only these scenes (KITTI: sequences).")
flags.DEFINE_integer("max_pairs", None, "Only the first N pairs (a partial run).")
flags.DEFINE_string("run_dir", None, "Run folder for JSON, table and plots (default "
                    "results/<dataset>-<time>/ under the working directory).")
flags.DEFINE_string("output", None, "Write the results JSON here instead (with several "
                    "descriptors, the first; the others as <stem>_<descriptor>.json beside it).")
flags.DEFINE_string("plots", None, "Write the FMR curves (PNG) into this folder instead.")
flags.DEFINE_list("compare", [], "Results JSON files of other runs to overlay in the plots.")
flags.DEFINE_string("cache_dir", None, "Descriptor cache (default $SPINNET_JAX_HOME/"
                    "descriptor_cache, i.e. ~/.cache/spinnet_jax/descriptor_cache).")
flags.DEFINE_bool("cache", True, "Cache descriptors per fragment (--nocache recomputes).")
flags.DEFINE_integer("batch_size", None, "Patches per describe batch (default: the core's).")
# A string checked in run(), not an enum: a bad value is then a one-line user error (exit 2) like
# every other, where absl's enum parsing would exit 1 with its own message.
flags.DEFINE_string("precision", "float32", "<float32|bfloat16>: SpinNet's network arithmetic, "
                    + cli.PRECISION_HELP + ". The results JSON ('precision'), the table and the "
                    "descriptor cache keep the two apart.")
flags.DEFINE_float("scale", None, "Multiply every cloud (and the ground-truth translations) by "
                   "this factor first: 0.001 for data in millimetres (the presets are in metres).")
flags.DEFINE_bool("verbose", False, "Show the traceback of an error, debug logs and absl's own "
                  "log format.")
_JOIN_JOB = distributed.define_absl_flags()  # several processes: docs/scaling.md

_DESCRIPTORS = ("spinnet", "fpfh")


def _protocol_help(protocols) -> str:
  return ("<default|published>: evaluation rules: 'published' follows the official SpinNet "
          "scripts rule by rule, with open3d 0.10/0.11's RANSAC loops reimplemented; what still "
          "differs from the scripts: " + protocols.DIFFERENCES_HELP + ". 'default' departs from "
          "'published' in: " + protocols.DEFAULT_DIFFERENCES_HELP)


def _check_names() -> None:
  """--dataset and --protocol against the names the evaluation modules define, once parsed."""
  from spinnet_jax.evaluation import protocols, runner  # pylint: disable=g-import-not-at-top
  for name, allowed in (("dataset", runner.DATASETS), ("protocol", protocols.PROTOCOLS)):
    if FLAGS[name].value not in allowed:
      raise flags.IllegalFlagValueError(f"flag --{name}={FLAGS[name].value}: value should be "
                                        f"one of <{'|'.join(allowed)}>")


def _help_text() -> str:
  from spinnet_jax.evaluation import protocols, runner  # pylint: disable=g-import-not-at-top
  FLAGS["protocol"].help = _protocol_help(protocols)
  layouts = "\n".join(f"  {name}: {text}" for name, text in runner.DATA_LAYOUTS.items())
  return (f"{USAGE}\nData set layouts (--data_dir):\n{layouts}\n\nFlags:\n"
          f"{FLAGS.main_module_help()}")


def _backends(dataset):
  from spinnet_jax.evaluation import runner  # pylint: disable=g-import-not-at-top
  unknown = [d for d in FLAGS.descriptor if d not in _DESCRIPTORS]
  if unknown or not FLAGS.descriptor:
    raise InputError(f"--descriptor {','.join(FLAGS.descriptor)}: choose among "
                     f"{', '.join(_DESCRIPTORS)} (comma-separated).")
  from spinnet_jax.descriptor.presets import get_preset  # pylint: disable=g-import-not-at-top
  backends, preset = [], None
  if "spinnet" in FLAGS.descriptor:
    spinnet = runner.spinnet_backend(FLAGS.model or dataset.default_preset,
                                     preset=FLAGS.preset, batch_size=FLAGS.batch_size,
                                     precision=FLAGS.precision)
    preset = spinnet.preset
  preset = preset or get_preset(FLAGS.preset or dataset.default_preset)
  for name in dict.fromkeys(FLAGS.descriptor):
    backends.append(spinnet if name == "spinnet" else
                    runner.fpfh_backend(preset.support_radius))
  return backends, preset


def _keypoints(dataset):
  """The data set with --keypoints applied, and the keypoint count of the protocol."""
  from spinnet_jax import keypoints  # pylint: disable=g-import-not-at-top
  from spinnet_jax.datasets.base import ResampledDataset  # pylint: disable=g-import-not-at-top
  default = 250 if FLAGS.dataset.startswith("synthetic") else 5000
  if not FLAGS.keypoints:
    return dataset, default if FLAGS.num_keypoints is None else FLAGS.num_keypoints
  if "{" in FLAGS.keypoints:
    spec = keypoints.KeypointSpec("file", path=FLAGS.keypoints)
    # Without --num_keypoints every keypoint of each file is used (None).
    return (ResampledDataset(dataset, spec, template=FLAGS.keypoints), FLAGS.num_keypoints)
  spec = keypoints.parse_spec(FLAGS.keypoints)
  if spec.method == "file":
    raise InputError(f"--keypoints {FLAGS.keypoints}: evaluate.py needs a file per fragment; "
                     "give a path template with {scene} and {fragment}, e.g. "
                     "kp/{scene}/{fragment}.txt.")
  if FLAGS.num_keypoints is not None and FLAGS.num_keypoints != spec.count:
    raise InputError(f"--keypoints {FLAGS.keypoints} and --num_keypoints {FLAGS.num_keypoints} "
                     "disagree; give one of them.")
  return ResampledDataset(dataset, spec), spec.count


def _outputs(dataset_name: str):
  """(run folder or None, JSON path of the first descriptor or None, plots folder or None).

  A plain run writes everything into a new run folder; --output and --plots alone write only
  what they name, as before the run folder existed (benchmarks rely on it).
  """
  if FLAGS.run_dir or not (FLAGS.output or FLAGS.plots):
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    run_dir = pathlib.Path(FLAGS.run_dir or pathlib.Path("results") / f"{dataset_name}-{stamp}")
    return (run_dir, pathlib.Path(FLAGS.output or run_dir / "results.json"),
            pathlib.Path(FLAGS.plots or run_dir))
  return (None, FLAGS.output and pathlib.Path(FLAGS.output),
          FLAGS.plots and pathlib.Path(FLAGS.plots))


def _check_precision() -> None:
  if FLAGS.precision not in cli.PRECISIONS:
    raise InputError(f"--precision {FLAGS.precision}: choose {' or '.join(cli.PRECISIONS)} "
                     "(float32, the default, is the parity mode; bfloat16 the faster opt-in).")


def run() -> pathlib.Path:
  # pylint: disable-next=g-import-not-at-top
  from spinnet_jax.evaluation import protocols, report, runner
  _check_precision()  # before any data is read
  dataset = runner.make_dataset(FLAGS.dataset, FLAGS.data_dir, seed=FLAGS.seed,
                                scenes=FLAGS.scenes)
  if FLAGS.max_pairs is not None:
    dataset.pairs = dataset.pairs[:FLAGS.max_pairs]
  if FLAGS.scale is not None:
    from spinnet_jax.datasets.base import ScaledDataset  # pylint: disable=g-import-not-at-top
    dataset = ScaledDataset(dataset, FLAGS.scale)
  dataset, num_keypoints = _keypoints(dataset)
  backends, preset = _backends(dataset)
  adaptive = {}
  if FLAGS.keypoints and FLAGS.keypoints.startswith("adaptive"):
    from spinnet_jax import keypoints  # pylint: disable=g-import-not-at-top
    spec = keypoints.parse_spec(FLAGS.keypoints)
    adaptive = {"keypoint_rounds": spec.rounds, "keypoint_stop": spec.stop}
  protocol = protocols.make_protocol(
      FLAGS.protocol, dataset, preset, num_keypoints=num_keypoints, seed=FLAGS.seed,
      tau_1=FLAGS.tau_1, tau_2=FLAGS.tau_2, register=FLAGS.register,
      ransac_iterations=FLAGS.ransac_iterations, estimator=FLAGS.estimator,
      **adaptive)
  print(f"Protocol in force: {FLAGS.protocol}" + (" (the official scripts' rules)"
                                                  if FLAGS.protocol == "published" else ""))
  if "spinnet" in FLAGS.descriptor:
    mode = "the parity mode" if FLAGS.precision == "float32" else "opt-in, not the parity mode"
    print(f"SpinNet precision: {FLAGS.precision} ({mode})")
  cache_dir = None
  if FLAGS.cache:
    home = os.environ.get("SPINNET_JAX_HOME", os.path.expanduser("~/.cache/spinnet_jax"))
    cache_dir = pathlib.Path(FLAGS.cache_dir or os.path.join(home, "descriptor_cache"))
  if distributed.process_count() > 1:
    # Each process describes its share into the shared cache; process 0 then evaluates, every
    # fragment a cache hit, and writes the results alone.
    for backend in backends:
      runner.describe_share(dataset, backend, protocol, cache_dir)
    distributed.barrier("spinnet_jax_evaluate_descriptors")
    if not distributed.is_main_process():
      print("Described this process's share of the fragments; process 0 writes the results.")
      return None
  results = [runner.evaluate(dataset, backend, protocol, cache_dir=cache_dir)
             for backend in backends]
  table = report.format_table(results)
  print(table)
  run_dir, json_path, plots = _outputs(dataset.name)
  written = []
  for n, (backend, result) in enumerate(zip(backends, results)):
    if json_path:
      path = json_path if n == 0 else json_path.with_name(f"{json_path.stem}_{backend.name}.json")
      written.append(report.write_json(result, path))
  if run_dir:
    run_dir.mkdir(parents=True, exist_ok=True)
    written.append(run_dir / "table.txt")
    written[-1].write_text(table + "\n")
  if plots:
    others = [json.loads(pathlib.Path(p).read_text()) for p in FLAGS.compare]
    written += report.plot_curves(results + others, plots)
  for folder in dict.fromkeys(p.parent for p in written):
    names = ", ".join(p.name for p in written if p.parent == folder)
    print(f"Wrote {names} to {folder}/")
  return run_dir


def main(argv):
  # The protocol and progress stay at INFO, as plain `time level message` lines.
  cli.plain_log_lines(FLAGS.verbose)
  if len(argv) > 1:
    print(f"evaluate.py: error: unexpected arguments: {' '.join(argv[1:])} (see evaluate.py "
          "--help)", file=sys.stderr)
    return 2
  try:
    _JOIN_JOB()  # before anything runs on JAX
    import spinnet_jax  # pylint: disable=g-import-not-at-top
    spinnet_jax.enable_persistent_cache()
    run()
  except cli.user_errors() as e:
    cli.report_user_error("evaluate.py", e, FLAGS.verbose)
    return 2
  return 0


def _entry():
  cli.quiet_startup_noise()
  if any(a in ("-h", "--help", "-?", "--helpshort") for a in sys.argv[1:]):
    FLAGS(sys.argv[:1])  # parse nothing: only the flag definitions are needed for the help
    print(_help_text())
    sys.exit(0)  # absl's own --help exits 1
  app.run(main, flags_parser=cli.absl_flags_parser("evaluate.py", check=_check_names))


if __name__ == "__main__":
  _entry()
