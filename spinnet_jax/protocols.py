"""Evaluation protocols by name: the project's `default` and the official scripts' `published`.

A `Protocol` holds every rule that decides a benchmark's numbers (keypoints, matching, inlier and
recall thresholds, how the inlier ratio and the KITTI errors are averaged, the RANSAC that gives
registration recall), is printed before a run and stored in its JSON. `make_protocol(name,
dataset, preset)` builds either protocol for a data set. `published` follows the official SpinNet
scripts (QingyongHu/SpinNet: `ThreeDMatch/Test/evaluate.py` with `3dmatch/evaluate.m`,
`generalization/ThreeDMatch-to-ETH/evaluate.py`, `KITTI/Test/test_kitti.py`) rule by rule;
`DIFFERENCES` lists where `default` departs from it and why, and is what `--help` and the README
show. The scripts call `RANSACConvergenceCriteria(50000, 1000)` with the open3d of their time
(0.10/0.11), whose second argument was `max_validation`: the loop stopped after 50,000 samples or
1,000 validated hypotheses (samples that pass the checkers), whichever came first. Today's open3d
reads that argument as a confidence and clamps it to 1.0 (no early stop) and has no validation
cap, so the mapping is: without checkers (3DMatch) every sample is validated, so 1,000 validations
are exactly `max_iteration=1000, confidence=1.0`; with checkers (ETH, KITTI) the cap has no
equivalent and we run `max_iteration=50000, confidence=1.0`, which is what the validation cap
allowed whenever fewer than 1 in 50 samples passed the checkers.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

from spinnet_jax import metrics
from spinnet_jax.errors import InputError

PROTOCOLS = ("default", "published")

# Where `default` departs from the official scripts, and why (shown by --help and the README).
DIFFERENCES = (
    ("inlier ratio", "published: averaged over the pairs whose IR exceeds tau_2 (the matched pairs "
     "only); default: over all pairs, so failures count and descriptors that match fewer pairs "
     "are not rewarded."),
    ("RANSAC (3DMatch)", "published: 3-point samples on the mutual matches, no checkers, 1,000 "
     "iterations; default: 50,000 iterations with edge-length (0.9) and distance checkers and "
     "early stop at confidence 0.999, at distance R / 6 (0.05 m for 3dmatch), so registration "
     "recall measures the descriptor rather than an under-sampled RANSAC."),
    ("RANSAC (ETH, KITTI)", "published: open3d's feature-matching RANSAC on every keypoint's "
     "nearest descriptor (not mutual), 3-point (ETH, 0.05 m) or 4-point (KITTI, 0.3 m) samples, "
     "50,000 iterations; default: the same RANSAC on the mutual matches at R / 6 as for 3DMatch, "
     "one rule for every data set."),
    ("KITTI errors", "published: mean RTE over the pairs with RTE < 2 m and mean RRE over the pairs "
     "with RRE < 5 deg, each criterion on its own; default: both over the successful pairs."),
    ("KITTI keypoints", "published: 5000 points drawn with replacement; default: distinct points."),
    ("keypoint subsets", "published (3DMatch): with keypoint files larger than --num_keypoints, one "
     "random index set per pair shared by both fragments; default: a seeded subset per fragment."),
)
DIFFERENCES_HELP = "; ".join(f"{what}: {text}" for what, text in DIFFERENCES)


@dataclasses.dataclass(frozen=True)
class Protocol:
  """Everything that decides the numbers; printed before a run and stored in its JSON.

  Attributes:
    name: "default" or "published" (see `DIFFERENCES`), or "custom".
    num_keypoints: keypoints per fragment.
    seed: seeds keypoints, patches, subsets and RANSAC.
    tau_1: inlier distance (m).
    tau_2: inlier ratio a pair needs to count as matched.
    matching: how FMR's matches are found (both protocols: mutual nearest neighbours).
    ir_pairs: "all" or "matched" (only pairs with IR > tau_2, the published average).
    register: run RANSAC and report registration recall.
    ransac_matches: "mutual" (RANSAC on the mutual matches) or "features" (open3d's
      feature-matching RANSAC on each source keypoint's nearest target descriptor).
    ransac_distance: RANSAC inlier distance (m).
    ransac_n: points per RANSAC sample.
    ransac_checkers: prune samples with the edge-length (0.9) and distance checkers.
    ransac_iterations: RANSAC's max_iteration.
    ransac_confidence: RANSAC's early-stop confidence (1.0: never stop early).
    rmse_threshold: 3DMatch registration success (gt.info RMSE, m).
    max_rte: KITTI success: RTE below this (m).
    max_rre: KITTI success: RRE below this (degrees).
    kitti_errors: "successful" (mean RTE and RRE over successful pairs) or "per_criterion"
      (mean RTE over pairs with RTE < max_rte, RRE over pairs with RRE < max_rre, published).
    keypoints_with_replacement: draw sampled keypoints with replacement (KITTI script; data
      sets with keypoint files keep theirs).
    shared_subsets: subsample keypoint files per pair with one index set for both fragments.
  """

  name: str = "custom"
  num_keypoints: int = 5000
  seed: int = 0
  tau_1: float = metrics.TAU_1
  tau_2: float = metrics.TAU_2
  matching: str = "mutual nearest neighbours in descriptor space"
  ir_pairs: str = "all"
  register: bool = True
  ransac_matches: str = "mutual"
  ransac_distance: float = 0.05
  ransac_n: int = 3
  ransac_checkers: bool = True
  ransac_iterations: int = 50_000
  ransac_confidence: float = 0.999
  rmse_threshold: float = metrics.RMSE_THRESHOLD
  max_rte: float = metrics.KITTI_MAX_RTE
  max_rre: float = metrics.KITTI_MAX_RRE
  kitti_errors: str = "successful"
  keypoints_with_replacement: bool = False
  shared_subsets: bool = False

  def __post_init__(self):
    for field, allowed in (("ir_pairs", ("all", "matched")),
                           ("ransac_matches", ("mutual", "features")),
                           ("kitti_errors", ("successful", "per_criterion"))):
      if getattr(self, field) not in allowed:
        raise InputError(f"Protocol.{field} must be one of {allowed}, got "
                         f"{getattr(self, field)!r}.")
    if self.num_keypoints < 1 or self.ransac_n < 3 or not 0 <= self.ransac_confidence <= 1:
      raise InputError(f"Protocol needs num_keypoints >= 1, ransac_n >= 3 and a confidence in "
                       f"[0, 1]; got {self.num_keypoints}, {self.ransac_n}, "
                       f"{self.ransac_confidence}.")

  def lines(self, dataset, backend) -> list[str]:
    """The protocol as printed before a run."""
    data = dataset.describe_protocol()
    sampled = not any(dataset.has_keypoint_file(key) for key in dataset.fragments[:1])
    draw = " with replacement" if self.keypoints_with_replacement and sampled else ""
    subsets = "; keypoint-file subsets shared per pair" if self.shared_subsets else ""
    out = [f"Protocol '{self.name}': {data['dataset']} ({data['num_pairs']} pairs, "
           f"{len(data['scenes'])} scenes)",
           f"  descriptor: {backend.identity}",
           f"  keypoints: {self.num_keypoints} per fragment{draw}; source: "
           f"{data['keypoint_source']}{subsets}",
           f"  matching: {self.matching}",
           f"  inlier: ||T p_src - p_tgt|| < tau_1 = {self.tau_1:.3f} m; FMR: IR > tau_2 = "
           f"{self.tau_2:.3f}; IR averaged over "
           + ("all pairs" if self.ir_pairs == "all" else "the matched pairs (IR > tau_2)")]
    if self.register and dataset.success_criterion in ("rmse", "rte_rre"):
      on = ("the mutual matches" if self.ransac_matches == "mutual" else
            "each keypoint's nearest descriptor (open3d feature matching)")
      checkers = "edge-length 0.9 and distance checkers" if self.ransac_checkers else "no checkers"
      ransac = (f"  registration: RANSAC on {on}, {self.ransac_n}-point samples, "
                f"{self.ransac_distance:.3f} m, {checkers}, {self.ransac_iterations} iterations, "
                f"confidence {self.ransac_confidence:g}; ")
      if dataset.success_criterion == "rmse":
        out.append(ransac + f"success when the gt.info RMSE < {self.rmse_threshold:.2f} m")
      else:
        errors = ("each over the pairs under its own threshold" if
                  self.kitti_errors == "per_criterion" else "over the successful pairs")
        out.append(ransac + f"success when RTE < {self.max_rte:g} m and RRE < {self.max_rre:g} "
                   f"deg; mean RTE, RRE {errors}")
    out.append(f"  seed: {self.seed}")
    return out


def make_protocol(name: str, dataset, preset=None, *, num_keypoints: int = 5000, seed: int = 0,
                  tau_1: float = metrics.TAU_1, tau_2: float = metrics.TAU_2,
                  register: bool = True, ransac_iterations: Optional[int] = None) -> Protocol:
  """The named protocol for `dataset`.

  Args:
    name: "default" or "published".
    dataset: a `RegistrationDataset`; its `success_criterion` ("rmse" for 3DMatch-style data,
      "rte_rre" for KITTI-style) and name ("eth") pick the published script's rules.
    preset: the descriptor's geometry; the default protocol's RANSAC distance is its radius / 6.
    num_keypoints: keypoints per fragment.
    seed: seeds keypoints, patches, subsets and RANSAC.
    tau_1: inlier distance (m).
    tau_2: inlier ratio threshold of FMR.
    register: run RANSAC.
    ransac_iterations: overrides the protocol's own RANSAC iterations (None keeps them).

  Returns:
    The Protocol.
  """
  if name not in PROTOCOLS:
    raise InputError(f"Unknown protocol {name!r}; choose one of {', '.join(PROTOCOLS)}.")
  common = dict(name=name, num_keypoints=num_keypoints, seed=seed, tau_1=tau_1, tau_2=tau_2,
                register=register)
  if name == "default":
    radius = 0.30 if preset is None else preset.support_radius
    protocol = Protocol(ransac_distance=radius / 6, **common)
  elif dataset.success_criterion == "rte_rre":  # KITTI/Test/test_kitti.py
    protocol = Protocol(ransac_matches="features", ransac_distance=0.3, ransac_n=4,
                        ransac_checkers=True, ransac_iterations=50_000, ransac_confidence=1.0,
                        kitti_errors="per_criterion", keypoints_with_replacement=True,
                        ir_pairs="matched", **common)
  elif dataset.name.startswith("eth"):  # generalization/ThreeDMatch-to-ETH/evaluate.py
    protocol = Protocol(ransac_matches="features", ransac_distance=0.05, ransac_n=3,
                        ransac_checkers=True, ransac_iterations=50_000, ransac_confidence=1.0,
                        ir_pairs="matched", **common)  # the script uses every file keypoint
  else:  # ThreeDMatch/Test/evaluate.py (3DMatch, 3DLoMatch, rotated; KITTI-to-3DMatch alike)
    protocol = Protocol(ransac_matches="mutual", ransac_distance=0.05, ransac_n=3,
                        ransac_checkers=False, ransac_iterations=1000, ransac_confidence=1.0,
                        ir_pairs="matched", shared_subsets=True, **common)
  if ransac_iterations is not None:
    protocol = dataclasses.replace(protocol, ransac_iterations=int(ransac_iterations))
  return protocol
