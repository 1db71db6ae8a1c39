"""RANSAC's rule sets, named for the open3d releases whose loop each one follows.

SpinNet's published scripts ran open3d 0.10/0.11 (two loops: correspondence-based for 3DMatch,
feature-matching for KITTI and ETH, both capped at 1,000 validations); open3d 0.12-0.14 scored
by correspondences and took the early exit from the fitness; 0.15 and later score by the nearest
target keypoint and take it from the correspondences' inlier ratio.
`spinnet_jax.registration.ransac` runs any of them.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

from spinnet_jax.errors import InputError

SCORINGS = ("correspondences", "nearest")
EXIT_QUANTITIES = ("fitness", "inlier_ratio")


@dataclasses.dataclass(frozen=True)
class RansacRules:
  """What a RANSAC loop does; see the module docstring for the three named rule sets.

  Attributes:
    scoring: "correspondences" (fraction of the given correspondences within `distance`, open3d
      0.10/0.11's correspondence RANSAC) or "nearest" (fraction of source keypoints whose
      nearest target keypoint is within `distance`).
    checkers: prune samples with the edge-length and distance checkers.
    edge_length: the edge-length checker's similarity threshold.
    max_iteration: samples drawn at most.
    max_validation: stop after this many samples passed the checkers (None: no cap). Without
      checkers every sample passes, so the loop draws min(max_iteration, max_validation).
    confidence: early exit as open3d 0.12+ (1.0: never exit early).
    exit_from: what the exit count is computed from: "fitness" (the best's score, open3d
      0.12-0.14) or "inlier_ratio" (the best's share of correspondences within the distance,
      open3d 0.15+).
  """

  scoring: str = "nearest"
  checkers: bool = True
  edge_length: float = 0.9
  max_iteration: int = 50_000
  max_validation: Optional[int] = None
  confidence: float = 1.0
  exit_from: str = "inlier_ratio"

  def __post_init__(self):
    if self.exit_from not in EXIT_QUANTITIES:
      raise InputError(f"RansacRules.exit_from must be one of {EXIT_QUANTITIES}, got "
                       f"{self.exit_from!r}.")
    if self.scoring not in SCORINGS:
      raise InputError(f"RansacRules.scoring must be one of {SCORINGS}, got {self.scoring!r}.")
    if self.max_iteration < 1 or (self.max_validation is not None and self.max_validation < 1):
      raise InputError(f"RansacRules needs max_iteration >= 1 and max_validation >= 1 or None; "
                       f"got {self.max_iteration}, {self.max_validation}.")
    if not 0.0 <= self.confidence <= 1.0:
      raise InputError(f"RansacRules.confidence must lie in [0, 1], got {self.confidence}.")


# The scripts' RANSACConvergenceCriteria(50000, 1000) under open3d 0.10/0.11.
PUBLISHED_CORRESPONDENCE = RansacRules(scoring="correspondences", checkers=False,
                                       max_iteration=50_000, max_validation=1000)
PUBLISHED_FEATURES = RansacRules(scoring="nearest", checkers=True, max_iteration=50_000,
                                 max_validation=1000)
# open3d 0.12-0.14 and 0.15-0.20 at their default RANSACConvergenceCriteria(100000, 0.999),
# with the 50,000 samples SpinNet's scripts give.
OPEN3D_0_12 = RansacRules(scoring="correspondences", checkers=True, max_iteration=50_000,
                          confidence=0.999, exit_from="fitness")
OPEN3D_0_15 = RansacRules(scoring="nearest", checkers=True, max_iteration=50_000,
                          confidence=0.999, exit_from="inlier_ratio")
CURRENT = OPEN3D_0_15
