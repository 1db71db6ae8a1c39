"""One result type for every step that estimates a rigid transform, and for `register`.

RANSAC (`ransac.ransac`, `alignment.ransac_on_correspondences` / `ransac_on_features`), SC2-PCR
(`sc2.sc2_pcr`), ICP and the alignment check (`alignment.refine_with_icp`,
`evaluate_alignment`) each return a `Registration` with the fields they know; `register` returns
one with all of them. Transforms map the source into the target frame, x_tgt = T x_src.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np


@dataclasses.dataclass(frozen=True)
class Verdict:
  """The probability that a registration is within the success thresholds, and why.

  Attributes:
    probability: calibrated probability that the transform `about` names has RRE < max_rre_deg
      and RTE < max_rte_m.
    likely_correct: probability >= the model's threshold (`likely_correct_threshold`).
    max_rre_deg: the rotation threshold the probability is about.
    max_rte_m: the translation threshold (metres: one support radius of the preset).
    figures: the measured figures the model read (see `verdict.measure`).
    estimator: what made the estimate ("sc2", "ransac").
    about: which transform the probability is about: "this transform" (the returned one, the
      point-to-point ICP refinement the model was fitted on) or, when the returned transform is
      another (icp=False, point to plane), that refinement of the estimate.
    validated: False for presets the model was not fitted at (the outdoor ones): the figure is
      an extrapolation there.
  """

  probability: float
  likely_correct: bool
  max_rre_deg: float
  max_rte_m: float
  figures: dict
  estimator: str = ""
  about: str = "this transform"
  validated: bool = True

  def line(self) -> str:
    word = "likely correct" if self.likely_correct else "LIKELY WRONG"
    f = self.figures
    agree = (f"{f['num_inliers']} of {f['num_matches']} mutual matches agree with the "
             f"{self.estimator.upper() + ' ' if self.estimator else ''}estimate")
    rival = (f", runner-up {100 * f['runner_up_support_ratio']:.0f} % as supported"
             if f.get("runner_up") else "")
    about = "" if self.about == "this transform" else f" (about {self.about})"
    caveat = ("" if self.validated else
              "; fitted on indoor scans at the 3dmatch scale, not validated for this preset")
    return (f"verdict: {word}: probability {self.probability:.2f} that RRE < "
            f"{self.max_rre_deg:g} deg and RTE < {100 * self.max_rte_m:g} cm{about} ({agree}, "
            f"fitness {f['fitness']:.2f}, overlap {f['overlap']:.2f}{rival}{caveat})")

  def to_dict(self) -> dict:
    return {"probability": self.probability, "likely_correct": self.likely_correct,
            "max_rre_deg": self.max_rre_deg, "max_rte_m": self.max_rte_m,
            "estimator": self.estimator, "about": self.about, "validated": self.validated,
            "figures": {k: v for k, v in self.figures.items()}}


@dataclasses.dataclass(frozen=True, repr=False)
class Registration:
  """An estimated rigid transform, how well it explains the data, and what found it.

  Attributes:
    transform: (4, 4) float64, source into target frame (x_tgt = T x_src); the identity when an
      estimator found nothing.
    fitness: the share of the source that fits under `transform`, as the step that made it
      measures it: `register` and ICP, the (voxel-downsampled) source points within the
      distance of a target point; RANSAC, its score (`ransac.RansacRules.scoring`); SC2-PCR, the
      share of correspondences within its inlier distance.
    inlier_rmse: RMS distance of those inliers, in the clouds' units.
    num_matches: correspondences the estimator read (`register`: the mutual descriptor
      matches; 0 for ICP and the alignment check).
    estimate: `register`: the estimator's transform before ICP.
    keypoint_fitness: `register`: share of source keypoints with a target keypoint within the
      inlier distance (support radius / 6) under `estimate`.
    source_keypoints: `register`: (Ks, 3) keypoints of the source.
    target_keypoints: `register`: (Kt, 3) keypoints of the target.
    verdict: `register`: how far to trust `transform` (`verdict.probability`,
      `verdict.likely_correct`).
    matches: `register`: (M, 2) the mutual matches (source keypoint index, target keypoint index).
    timings: `register`: seconds per stage ("describe_source", "describe_target", "match",
      "estimate", "icp", "verdict"); a cloud described before (register_many) shows 0.
    estimator: what made `transform`: "sc2" or "ransac" (for `register`, the estimator behind
      `estimate`), "icp", "check" (`evaluate_alignment`).
    search: the estimator's own counts: RANSAC "hypothesis" (index of the chosen sample, -1 for
      the identity), "num_samples" (drawn), "num_validated" (passed the checkers and scored);
      SC2-PCR "num_seeds" (hypotheses evaluated), "num_inliers".
    inliers: SC2-PCR: (M,) bool, the correspondences within its inlier distance.
    keypoint_rounds: `register`: the keypoint counts a cloud it tried (one, or an adaptive
      spec's rounds up to the one returned).
    patches_described: `register`: the patches a registration of this pair alone describes
      (both clouds at the last round's count; a cloud described before still counts).
  """

  transform: np.ndarray
  fitness: float = 0.0
  inlier_rmse: float = 0.0
  num_matches: int = 0
  estimate: Optional[np.ndarray] = None
  keypoint_fitness: Optional[float] = None
  source_keypoints: Optional[np.ndarray] = None
  target_keypoints: Optional[np.ndarray] = None
  verdict: Optional[Verdict] = None
  matches: Optional[np.ndarray] = None
  timings: dict = dataclasses.field(default_factory=dict)
  estimator: str = ""
  search: dict = dataclasses.field(default_factory=dict)
  inliers: Optional[np.ndarray] = None
  keypoint_rounds: tuple = ()
  patches_described: int = 0

  def __repr__(self) -> str:  # the arrays would fill a screen
    parts = [f"estimator={self.estimator!r}", f"fitness={self.fitness:.3f}",
             f"inlier_rmse={self.inlier_rmse:.4f}", f"num_matches={self.num_matches}"]
    if self.source_keypoints is not None and self.target_keypoints is not None:
      parts.append(f"keypoints={len(self.source_keypoints)}/{len(self.target_keypoints)}")
    parts += [f"{k}={v}" for k, v in self.search.items() if k != "runner_up"]
    if len(self.keypoint_rounds) > 1:
      parts.append(f"rounds={list(self.keypoint_rounds)}")
    if self.verdict is not None:
      parts.append(f"probability={self.verdict.probability:.2f} "
                   f"({'likely correct' if self.verdict.likely_correct else 'LIKELY WRONG'})")
    parts.append(f"transform={np.round(self.transform, 4).tolist()}")
    return f"Registration({', '.join(parts)})"

  # Earlier names (RANSAC was the only estimator).
  @property
  def ransac_transform(self) -> Optional[np.ndarray]:
    return self.estimate
