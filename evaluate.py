"""Evaluates SpinNet (or FPFH) descriptors under the published protocols.

  python evaluate.py                        # the embedded synthetic benchmark, a few minutes
  python evaluate.py --dataset 3dmatch --data_dir data/3DMatch --num_keypoints 5000 \
      --output results.json --plots plots/
  python evaluate.py --dataset synthetic --descriptor fpfh

The protocol (thresholds, keypoints, pairs, matching) is printed first and stored in the JSON.
All logic lives in `spinnet_jax.evaluation`.
"""

import json
import os
import pathlib

from absl import app, flags, logging

import spinnet_jax
from spinnet_jax import evaluation, protocols

FLAGS = flags.FLAGS
flags.DEFINE_enum("dataset", "synthetic", list(evaluation.DATASETS), "Benchmark to run.")
flags.DEFINE_string("data_dir", None, "Folder of the data set (not needed for synthetic).")
flags.DEFINE_string("model", None, "Preset name, official .pkl or training checkpoint "
                    "(default: the data set's preset).")
flags.DEFINE_string("preset", None, "Geometry preset override (default: the model's).")
flags.DEFINE_enum("descriptor", "spinnet", ["spinnet", "fpfh"], "Descriptor to evaluate.")
flags.DEFINE_integer("num_keypoints", None, "Keypoints per fragment (default 5000; 250 for the "
                     "synthetic benchmark so it runs in minutes on a CPU).")
flags.DEFINE_integer("seed", 0, "Seeds keypoints, patches, rotations, RANSAC and synthetic data.")
flags.DEFINE_float("tau_1", 0.10, "Inlier distance threshold (m).")
flags.DEFINE_float("tau_2", 0.05, "Inlier ratio threshold of feature matching recall.")
flags.DEFINE_enum("protocol", "default", list(evaluation.PROTOCOLS),
                  "Evaluation rules: 'published' follows the official SpinNet scripts exactly; "
                  "'default' differs in: " + protocols.DIFFERENCES_HELP)
flags.DEFINE_bool("register", True, "Also run RANSAC and report registration recall.")
flags.DEFINE_integer("ransac_iterations", None, "RANSAC iterations per pair (default: the "
                     "protocol's; 50,000 for 'default').")
flags.DEFINE_list("scenes", None, "Only these scenes (KITTI: sequences).")
flags.DEFINE_integer("max_pairs", None, "Only the first N pairs (a partial run).")
flags.DEFINE_string("output", None, "Write results JSON here.")
flags.DEFINE_string("plots", None, "Write FMR curves (PNG) into this folder.")
flags.DEFINE_list("compare", [], "Results JSON files of other runs to overlay in the plots.")
flags.DEFINE_string("cache_dir", None, "Descriptor cache (default $SPINNET_JAX_HOME/"
                    "descriptor_cache, i.e. ~/.cache/spinnet_jax/descriptor_cache).")
flags.DEFINE_bool("cache", True, "Cache descriptors per fragment.")
flags.DEFINE_integer("batch_size", None, "Patches per describe batch (default: the core's).")


def main(argv):
  del argv
  spinnet_jax.enable_persistent_cache()
  dataset = evaluation.make_dataset(FLAGS.dataset, FLAGS.data_dir, seed=FLAGS.seed,
                                    scenes=FLAGS.scenes)
  if FLAGS.max_pairs is not None:
    dataset.pairs = dataset.pairs[:FLAGS.max_pairs]
  model = FLAGS.model or dataset.default_preset
  if FLAGS.descriptor == "spinnet":
    backend = evaluation.spinnet_backend(model, preset=FLAGS.preset, batch_size=FLAGS.batch_size)
    preset = backend.preset
  else:
    from spinnet_jax.presets import get_preset  # pylint: disable=g-import-not-at-top
    preset = get_preset(FLAGS.preset or dataset.default_preset)
    backend = evaluation.fpfh_backend(preset.support_radius)
  num_keypoints = FLAGS.num_keypoints or (250 if FLAGS.dataset.startswith("synthetic") else 5000)
  protocol = protocols.make_protocol(
      FLAGS.protocol, dataset, preset, num_keypoints=num_keypoints, seed=FLAGS.seed,
      tau_1=FLAGS.tau_1, tau_2=FLAGS.tau_2, register=FLAGS.register,
      ransac_iterations=FLAGS.ransac_iterations)
  print(f"Protocol in force: {FLAGS.protocol}" + (" (the official scripts' rules)"
                                                  if FLAGS.protocol == "published" else ""))
  cache_dir = None
  if FLAGS.cache:
    home = os.environ.get("SPINNET_JAX_HOME", os.path.expanduser("~/.cache/spinnet_jax"))
    cache_dir = pathlib.Path(FLAGS.cache_dir or os.path.join(home, "descriptor_cache"))
  results = evaluation.evaluate(dataset, backend, protocol, cache_dir=cache_dir)
  print(evaluation.format_table(results))
  if FLAGS.output:
    logging.info("Wrote %s", evaluation.write_json(results, FLAGS.output))
  if FLAGS.plots:
    others = [json.loads(pathlib.Path(p).read_text()) for p in FLAGS.compare]
    for path in evaluation.plot_curves([results] + others, FLAGS.plots):
      logging.info("Wrote %s", path)


if __name__ == "__main__":
  app.run(main)
