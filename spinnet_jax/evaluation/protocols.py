"""Evaluation protocols by name: the project's `default` and the official scripts' `published`.

A `Protocol` holds every rule that decides a benchmark's numbers (keypoints, pair direction,
matching, inlier and recall thresholds, how the inlier ratio and the KITTI errors are averaged,
the RANSAC that gives registration recall, the KITTI ground truth), is printed before a run and
stored in its JSON. `make_protocol(name, dataset, preset)` builds either protocol for a data set.
`published` follows the official SpinNet scripts (QingyongHu/SpinNet: `ThreeDMatch/Test/
evaluate.py` with `3dmatch/evaluate.m`, `generalization/ThreeDMatch-to-ETH/evaluate.py`,
`KITTI/Test/test_kitti.py`) rule by rule, with the RANSAC loops of the open3d they ran on
(0.10/0.11, where `RANSACConvergenceCriteria(50000, 1000)` meant 50,000 samples at most and a cap
of 1,000 hypotheses that pass the checkers), implemented in `spinnet_jax.registration.ransac` so
that the installed open3d does not change them. `DIFFERENCES` lists every difference that remains
between `published` and the scripts, with why; `DEFAULT_DIFFERENCES` where `default` departs from
`published`, and why. `--help` and the README show both.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

from spinnet_jax import keypoints as keypoints_lib
from spinnet_jax.registration import metrics, ransac
from spinnet_jax.errors import InputError

PROTOCOLS = ("default", "published")

# Where `published` still differs from the official scripts, and why.
DIFFERENCES = (
    ("RANSAC sampling", "the loops of open3d 0.10/0.11 are reimplemented "
     "(spinnet_jax.registration.ransac: same sampling with replacement, checkers, validation "
     "cap, scoring and tie rule), but the samples come from a seeded jax.random key, not C++ "
     "std::rand() seeded by the clock, so one "
     "run cannot match a run of the script sample for sample (the script itself is not "
     "reproducible); the loop is serial where open3d's feature-matching loop ran OpenMP threads "
     "that kept one best each, so among equally good hypotheses the first drawn wins; its "
     "arithmetic is float32, open3d's float64, which can move a residual lying within about "
     "1e-6 m of the threshold across it."),
    ("keypoints", "the scripts read the benchmarks' keypoint files and draw their 3DMatch subset "
     "with numpy's global generator; here files are used where the data folder has them and the "
     "subsets, and the KITTI draw of 5000 points with replacement, come from a seeded "
     "generator (same distributions, other draws); data without keypoint files (the staged "
     "3DMatch fragments) use seeded random points, which the protocol line says."),
    ("descriptors", "SpinNet is this JAX port with the released weights (parity with the PyTorch "
     "model: README, Fidelity), and its patches are drawn with our generator, not numpy's."),
    ("3dmatch_rotated", "the official code has no rotated-3DMatch script: every fragment is "
     "rotated about its origin by the project's seeded uniform SO(3) rotation "
     "(spinnet_jax.datasets.base.random_rotation with fragment_seed(seed + 7919, fragment)); the "
     "3DMatch script's rules apply to the rotated pairs."),
    ("KITTI ground truth", "computed here when the data has no icp/ folder, with the script's "
     "ICP (point-to-point, 0.10 m, 400 iterations, from the pose-derived transform, composed as "
     "the script does, M @ T_icp) run by the installed open3d, whose ICP loop is the same as "
     "0.10's; cached per pair."),
    ("rotation error", "clipped arccos; the KITTI script's float32 arccos can return NaN for a "
     "nearly exact rotation and then count that pair as a failure."),
)
DIFFERENCES_HELP = "; ".join(f"{what}: {text}" for what, text in DIFFERENCES)

# Where `default` departs from `published`, and why.
DEFAULT_DIFFERENCES = (
    ("inlier ratio", "published: averaged over the pairs whose IR exceeds tau_2 (the matched pairs "
     "only), a scene without one is NaN and so is the mean over scenes, as the scripts print "
     "it; default: over all pairs, so failures count and descriptors that match fewer pairs "
     "are not rewarded."),
    ("pair direction", "published: the source is fragment i of a gt.log line 'i j' (the "
     "scripts' cloud_bin_s), registered onto j; default: j onto i, the direction gt.log's "
     "matrix maps. Under an asymmetric RANSAC score the two differ."),
    ("RANSAC (3DMatch)", "published: open3d 0.10/0.11's correspondence RANSAC, 3-point samples "
     "on the mutual matches, no checkers, 1,000 samples, each scored by the share of the mutual "
     "matches within 0.05 m; default: today's open3d loop (0.15-0.20, ransac.CURRENT), 50,000 "
     "samples with edge-length (0.9) and distance checkers, each scored by the share of source "
     "keypoints with a target keypoint within R / 6 (0.05 m for 3dmatch), early exit at "
     "confidence 0.999 computed from the correspondences' inlier ratio, so registration recall "
     "measures the descriptor rather than an under-sampled RANSAC; or, with --estimator sc2, "
     "SC2-PCR on the nearest descriptors both ways."),
    ("RANSAC (ETH, KITTI)", "published: open3d 0.10/0.11's feature-matching RANSAC on every "
     "keypoint's nearest descriptor (not mutual), 3-point (ETH, 0.05 m) or 4-point (KITTI, "
     "0.3 m) samples, checkers, stopping after 1,000 hypotheses that pass the checkers or "
     "50,000 samples; default: the 3DMatch default RANSAC on the mutual matches at R / 6, one "
     "rule for every data set."),
    ("KITTI ground truth", "published: each pair's pose-derived transform refined by the "
     "script's ICP (icp/ folder, or computed and cached); default: the same where an icp/ "
     "folder exists, the raw poses otherwise (with a warning)."),
    ("KITTI errors", "published: mean RTE over the pairs with RTE < 2 m and mean RRE over the "
     "pairs with RRE < 5 deg, each criterion on its own; default: both over the successful "
     "pairs."),
    ("KITTI keypoints", "published: 5000 points drawn with replacement; default: distinct points."),
    ("keypoint subsets", "published (3DMatch): with keypoint files larger than --num_keypoints, "
     "one random index set per pair shared by both fragments; default: a seeded subset per "
     "fragment."),
)
DEFAULT_DIFFERENCES_HELP = "; ".join(f"{what}: {text}" for what, text in DEFAULT_DIFFERENCES)


@dataclasses.dataclass(frozen=True)
class Protocol:
  """Everything that decides the numbers; printed before a run and stored in its JSON.

  Attributes:
    name: "default" or "published" (see `DEFAULT_DIFFERENCES`), or "custom".
    num_keypoints: keypoints per fragment; None takes every keypoint of the keypoint files.
    seed: seeds keypoints, patches, subsets and RANSAC.
    tau_1: inlier distance (m).
    tau_2: inlier ratio a pair needs to count as matched.
    matching: how FMR's matches are found (both protocols: mutual nearest neighbours).
    ir_pairs: "all" or "matched" (only pairs with IR > tau_2, the published average).
    script_means: record a scene figure the scene cannot have (published IR without a matched
      pair) as NaN, and the mean over scenes as NaN then, as the scripts print them.
    swap_pairs: register fragment i of a gt.log line "i j" onto j (the scripts' direction);
      the data sets' pairs map j into i.
    register: run RANSAC and report registration recall.
    ransac_matches: "mutual" (RANSAC on the mutual matches) or "features" (on each source
      keypoint's nearest target descriptor, open3d's feature matching).
    ransac_scoring: "correspondences" (share of the matches within the distance, open3d
      0.10/0.11's correspondence RANSAC) or "nearest" (share of source keypoints with a target
      keypoint within it).
    ransac_distance: RANSAC inlier distance (m).
    ransac_n: points per RANSAC sample.
    ransac_checkers: prune samples with the edge-length (0.9) and distance checkers.
    ransac_iterations: RANSAC's max_iteration (samples drawn at most).
    ransac_validations: stop after this many samples passed the checkers (None: no cap).
    ransac_confidence: RANSAC's early-exit confidence (1.0: never exit early).
    rmse_threshold: 3DMatch registration success (gt.info RMSE, m).
    max_rte: KITTI success: RTE below this (m).
    max_rre: KITTI success: RRE below this (degrees).
    kitti_errors: "successful" (mean RTE and RRE over successful pairs) or "per_criterion"
      (mean RTE over pairs with RTE < max_rte, RRE over pairs with RRE < max_rre, published).
    estimator: "ransac" (the rules above) or "sc2" (SC2-PCR, `spinnet_jax.registration.sc2`, on each
    source
      keypoint's nearest target descriptor and each target keypoint's nearest source one, its
      distances scaled from 0.10 m at radius 0.30 m;
      the default protocol only).
    keypoint_rounds: adaptive keypoints (`adaptive:START:CAP[:STOP]`): the counts a pair tries,
      each the first keypoints of its fragments, until the verdict's probability reaches
      `keypoint_stop` (empty: one round with every keypoint).
    keypoint_stop: the verdict probability that ends the adaptive rounds.
    refine_ground_truth: refine KITTI-style ground truth with the KITTI script's ICP where the
      data set has no refined transform of its own (`spinnet_jax.registration.ground_truth`).
    keypoints_with_replacement: draw sampled keypoints with replacement (KITTI script; data
      sets with keypoint files keep theirs).
    shared_subsets: subsample keypoint files per pair with one index set for both fragments.
  """

  name: str = "custom"
  num_keypoints: Optional[int] = 5000
  seed: int = 0
  tau_1: float = metrics.TAU_1
  tau_2: float = metrics.TAU_2
  matching: str = "mutual nearest neighbours in descriptor space"
  ir_pairs: str = "all"
  script_means: bool = False
  swap_pairs: bool = False
  register: bool = True
  ransac_matches: str = "mutual"
  ransac_scoring: str = "nearest"
  ransac_distance: float = 0.05
  ransac_n: int = 3
  ransac_checkers: bool = True
  ransac_iterations: int = 50_000
  ransac_validations: Optional[int] = None
  ransac_confidence: float = 0.999
  rmse_threshold: float = metrics.RMSE_THRESHOLD
  max_rte: float = metrics.KITTI_MAX_RTE
  max_rre: float = metrics.KITTI_MAX_RRE
  kitti_errors: str = "successful"
  estimator: str = "ransac"
  refine_ground_truth: bool = False
  keypoints_with_replacement: bool = False
  shared_subsets: bool = False
  keypoint_rounds: tuple = ()
  keypoint_stop: float = keypoints_lib.ADAPTIVE_STOP

  def __post_init__(self):
    for field, allowed in (("ir_pairs", ("all", "matched")),
                           ("ransac_matches", ("mutual", "features")),
                           ("ransac_scoring", ransac.SCORINGS),
                           ("kitti_errors", ("successful", "per_criterion")),
                           ("estimator", ("ransac", "sc2"))):
      if getattr(self, field) not in allowed:
        raise InputError(f"Protocol.{field} must be one of {allowed}, got "
                         f"{getattr(self, field)!r}.")
    if (self.num_keypoints is not None and self.num_keypoints < 1) or self.ransac_n < 3 or \
        not 0 <= self.ransac_confidence <= 1:
      raise InputError(f"Protocol needs num_keypoints >= 1 (or None: every keypoint of the "
                       f"files), ransac_n >= 3 and a confidence in [0, 1]; got "
                       f"{self.num_keypoints}, {self.ransac_n}, {self.ransac_confidence}.")
    self.ransac_rules()  # checks the iteration and validation counts

  def ransac_rules(self) -> ransac.RansacRules:
    """The `spinnet_jax.registration.ransac` loop this protocol runs."""
    return ransac.RansacRules(scoring=self.ransac_scoring, checkers=self.ransac_checkers,
                              max_iteration=self.ransac_iterations,
                              max_validation=self.ransac_validations,
                              confidence=self.ransac_confidence)

  def lines(self, dataset, backend) -> list[str]:
    """The protocol as printed before a run."""
    data = dataset.describe_protocol()
    sampled = not any(dataset.has_keypoint_file(key) for key in dataset.fragments[:1])
    draw = " with replacement" if self.keypoints_with_replacement and sampled else ""
    subsets = "; keypoint-file subsets shared per pair" if self.shared_subsets else ""
    count = ("every keypoint of each file" if self.num_keypoints is None else
             f"{self.num_keypoints} per fragment")
    if self.keypoint_rounds:
      count = (f"adaptive: rounds of {', '.join(map(str, self.keypoint_rounds))} per fragment "
               "(the first keypoints of each), the next round only where the verdict's "
               f"probability is below {self.keypoint_stop:g}")
    out = [f"Protocol '{self.name}': {data['dataset']} ({data['num_pairs']} pairs, "
           f"{len(data['scenes'])} scenes)",
           f"  descriptor: {backend.identity}",
           f"  keypoints: {count}{draw}; source: {data['keypoint_source']}{subsets}",
           f"  matching: {self.matching}"
           + ("; fragment i of each gt.log line 'i j' registered onto j (the scripts' source)"
              if self.swap_pairs else ""),
           f"  inlier: ||T p_src - p_tgt|| < tau_1 = {self.tau_1:.3f} m; FMR: IR > tau_2 = "
           f"{self.tau_2:.3f}; IR averaged over "
           + ("all pairs" if self.ir_pairs == "all" else "the matched pairs (IR > tau_2)")
           + ("; a scene without one is NaN, and so is the mean" if self.script_means else "")]
    if "rotation" in data:
      out.append(f"  rotations: {data['rotation']}")
    if self.register and dataset.success_criterion in ("rmse", "rte_rre"):
      on = ("the mutual matches" if self.ransac_matches == "mutual" else
            "each keypoint's nearest descriptor (open3d feature matching)")
      checkers = "edge-length 0.9 and distance checkers" if self.ransac_checkers else "no checkers"
      scored = ("the share of the matches within it" if self.ransac_scoring == "correspondences"
                else "the share of source keypoints with a target keypoint within it")
      cap = ("" if self.ransac_validations is None else
             f" or {self.ransac_validations} that pass the checkers")
      ransac_line = (f"  registration: RANSAC (spinnet_jax.registration.ransac) on {on}, "
                     f"{self.ransac_n}-point samples, {self.ransac_distance:.3f} m, scored by "
                     f"{scored}, {checkers}, "
                     f"at most {self.ransac_iterations} samples{cap}, confidence "
                     f"{self.ransac_confidence:g}; ")
      if self.estimator == "sc2":
        scale = self.ransac_distance * 6 / 0.30
        ransac_line = ("  registration: SC2-PCR (spinnet_jax.registration.sc2) on the nearest "
                       f"descriptors both ways, inlier and compatibility distance "
                       f"{0.10 * scale:.3f} m, 20 % seeds, k1 30, k2 20; ")
      if dataset.success_criterion == "rmse":
        out.append(ransac_line + f"success when the gt.info RMSE < {self.rmse_threshold:.2f} m")
      else:
        errors = ("each over the pairs under its own threshold" if
                  self.kitti_errors == "per_criterion" else "over the successful pairs")
        out.append(ransac_line + f"success when RTE < {self.max_rte:g} m and RRE < "
                   f"{self.max_rre:g} deg; mean RTE, RRE {errors}")
        if self.refine_ground_truth:
          out.append("  ground truth: refined by the KITTI script's ICP (point-to-point, 0.10 m, "
                     "400 iterations, M @ T_icp) where the data has no refined transform")
    out.append(f"  seed: {self.seed}")
    return out


def make_protocol(name: str, dataset, preset=None, *, num_keypoints: Optional[int] = 5000,
                  seed: int = 0, tau_1: float = metrics.TAU_1, tau_2: float = metrics.TAU_2,
                  register: bool = True, ransac_iterations: Optional[int] = None,
                  estimator: str = "ransac", keypoint_rounds: tuple = (),
                  keypoint_stop: float = keypoints_lib.ADAPTIVE_STOP) -> Protocol:
  """The named protocol for `dataset`.

  Args:
    name: "default" or "published".
    dataset: a `RegistrationDataset`; its `success_criterion` ("rmse" for 3DMatch-style data,
      "rte_rre" for KITTI-style) and name ("eth") pick the published script's rules.
    preset: the descriptor's geometry; the default protocol's RANSAC distance is its radius / 6.
    num_keypoints: keypoints per fragment (None: every keypoint of the keypoint files).
    seed: seeds keypoints, patches, subsets and RANSAC.
    tau_1: inlier distance (m).
    tau_2: inlier ratio threshold of FMR.
    register: run RANSAC.
    ransac_iterations: overrides the protocol's own RANSAC max_iteration (None keeps it).
    estimator: "ransac" or "sc2" (the default protocol only: the published one is the scripts'
      RANSAC).
    keypoint_rounds: adaptive keypoints' counts (`KeypointSpec.rounds`; empty: a fixed count).
    keypoint_stop: the verdict probability that ends the adaptive rounds (`KeypointSpec.stop`).

  Returns:
    The Protocol.
  """
  if name not in PROTOCOLS:
    raise InputError(f"Unknown protocol {name!r}; choose one of {', '.join(PROTOCOLS)}.")
  if estimator not in ("ransac", "sc2"):
    raise InputError(f"Unknown estimator {estimator!r}; choose ransac or sc2.")
  if estimator != "ransac" and name == "published":
    raise InputError("--protocol published runs the official scripts' RANSAC; --estimator sc2 "
                     "needs --protocol default.")
  if keypoint_rounds and name == "published":
    raise InputError("adaptive keypoints need the verdict of --protocol default's registration; "
                     "the published protocol describes a fixed count.")
  common = dict(name=name, num_keypoints=num_keypoints, seed=seed, tau_1=tau_1, tau_2=tau_2,
                keypoint_rounds=tuple(keypoint_rounds), keypoint_stop=keypoint_stop,
                register=register)
  # The scripts' RANSACConvergenceCriteria(50000, 1000) under open3d 0.10/0.11.
  published = dict(ransac_iterations=50_000, ransac_validations=1000, ransac_confidence=1.0,
                   ir_pairs="matched", script_means=True)
  if name == "default":
    radius = 0.30 if preset is None else preset.support_radius
    protocol = Protocol(ransac_distance=radius / 6, estimator=estimator, **common)
  elif dataset.success_criterion == "rte_rre":  # KITTI/Test/test_kitti.py
    protocol = Protocol(ransac_matches="features", ransac_scoring="nearest", ransac_distance=0.3,
                        ransac_n=4, ransac_checkers=True, kitti_errors="per_criterion",
                        keypoints_with_replacement=True, refine_ground_truth=True,
                        **published, **common)
  elif dataset.name.startswith("eth"):  # generalization/ThreeDMatch-to-ETH/evaluate.py
    protocol = Protocol(ransac_matches="features", ransac_scoring="nearest",
                        ransac_distance=0.05, ransac_n=3, ransac_checkers=True, swap_pairs=True,
                        **published, **common)  # the script uses every file keypoint
  else:  # ThreeDMatch/Test/evaluate.py (3DMatch, 3DLoMatch, rotated; KITTI-to-3DMatch alike)
    protocol = Protocol(ransac_matches="mutual", ransac_scoring="correspondences",
                        ransac_distance=0.05, ransac_n=3, ransac_checkers=False, swap_pairs=True,
                        shared_subsets=True, **published, **common)
  if ransac_iterations is not None:
    protocol = dataclasses.replace(protocol, ransac_iterations=int(ransac_iterations))
  return protocol
