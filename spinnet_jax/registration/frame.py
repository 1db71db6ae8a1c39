"""The frame a registration runs in: each cloud centred on its downsampled points' mean, float64.

`register` and the evaluation estimate, refine and judge every pair between centred clouds, and
`CentredFrame.to_user` takes the transforms back to the clouds' own frames: a pair far from its
origin (UTM coordinates) registers and is judged as at the origin. NumPy only.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np


@dataclasses.dataclass(frozen=True)
class CentredFrame:
  """A pair of clouds moved so that each is centred on its downsampled points' mean (float64).

  `estimate` is the given transform expressed between the centred frames;
  `to_user(T)` takes a transform between the centred frames back to the clouds' own.
  """

  source_centre: np.ndarray
  target_centre: np.ndarray
  source_down: np.ndarray
  target_down: np.ndarray
  source_keypoints: np.ndarray
  target_keypoints: np.ndarray
  estimate: Optional[np.ndarray]

  def to_user(self, transform: np.ndarray) -> np.ndarray:
    return _shift(self.target_centre) @ np.asarray(transform, np.float64) @ _shift(
        -self.source_centre)

  def to_centred(self, transform: np.ndarray) -> np.ndarray:
    return _shift(-self.target_centre) @ np.asarray(transform, np.float64) @ _shift(
        self.source_centre)


def _shift(offset: np.ndarray) -> np.ndarray:
  out = np.eye(4)
  out[:3, 3] = offset
  return out


def centred_frame(source_down, target_down, source_keypoints, target_keypoints,
                  estimate=None) -> CentredFrame:
  """Centres both clouds (and keypoints) on their own downsampled mean, in float64."""
  source_down = np.asarray(source_down, np.float64).reshape(-1, 3)
  target_down = np.asarray(target_down, np.float64).reshape(-1, 3)
  c_s = source_down.mean(axis=0) if len(source_down) else np.zeros(3)
  c_t = target_down.mean(axis=0) if len(target_down) else np.zeros(3)
  frame = CentredFrame(c_s, c_t, source_down - c_s, target_down - c_t,
                       np.asarray(source_keypoints, np.float64).reshape(-1, 3) - c_s,
                       np.asarray(target_keypoints, np.float64).reshape(-1, 3) - c_t, None)
  if estimate is None:
    return frame
  return dataclasses.replace(frame, estimate=frame.to_centred(estimate))
