"""The ICP refinement `register` returns and the verdict reads: point to point within 2 voxels.

`refine_in_frame` runs it between a `CentredFrame`'s clouds (how `register` and the evaluation
run it); `refine` does the same for clouds in their own frame. The ICP itself is open3d's
(`spinnet_jax.registration.alignment.refine_with_icp`).
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from spinnet_jax.registration.frame import CentredFrame, centred_frame


def refine_in_frame(frame: CentredFrame, estimate: np.ndarray, preset,
                    method: Optional[str] = "point_to_point") -> np.ndarray:
  """ICP from `estimate` between the frame's centred clouds, as `register` runs it (centred).

  Within 2 voxels (support radius / 6), point to point or point to plane; `method=None` keeps
  the estimate (`register(..., icp=False)`).
  """
  if method is None:
    return np.asarray(estimate, np.float64)
  from spinnet_jax.registration import alignment  # pylint: disable=g-import-not-at-top  (open3d)
  return alignment.refine_with_icp(
      frame.source_down, frame.target_down, estimate,
      distance_threshold=2 * (preset.support_radius / 12),
      point_to_plane=method == "point_to_plane").transform


def refine(source_down: np.ndarray, target_down: np.ndarray, estimate: np.ndarray,
           preset) -> np.ndarray:
  """The ICP refinement the verdict reads, as `spinnet_jax.register` runs it, in the clouds' frame.

  Point to point within 2 voxels (support radius / 6), each cloud centred on its downsampled
  points' mean first (float64), so the result does not depend on where the clouds lie. The
  verdict's label is about this transform: `register` returns it, and the evaluation rows record
  its errors (`refined_rre`, `refined_rte`) beside the estimate's.
  """
  frame = centred_frame(source_down, target_down, source_down[:0], target_down[:0], estimate)
  return frame.to_user(refine_in_frame(frame, frame.estimate, preset))


