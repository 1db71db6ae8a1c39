"""Named geometric settings of the published SpinNet configurations.

The network weights are shared across grid sizes (the network is fully convolutional), so a preset
only fixes the geometry of the spatial point transformer and which released weights it goes with.
The values are those the published test scripts pass to the model (docs/model.md).
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Literal

from spinnet_jax.errors import InputError

EmptyVoxelMode = Literal["published", "zeros"]
PatchSampling = Literal["random", "index_order"]


@dataclasses.dataclass(frozen=True)
class Preset:
  """Immutable geometry of one SpinNet configuration.

  Attributes:
    name: preset name.
    radial_shells: J, number of radial shells.
    elevation_rings: K, number of elevation rings.
    azimuth_sectors: L, number of azimuth sectors.
    support_radius: R in metres, the descriptor (patch) radius.
    voxel_radius: R_v in metres, the radius of each voxel's ball query.
    points_per_voxel: k_v, points kept per voxel.
    points_per_patch: n, points in one patch (its last row is the keypoint).
    use_reference_axis: whether the patch is aligned to its reference axis (False for KITTI).
    weights: which released checkpoint the preset goes with ("3DMatch" or "KITTI").
    patch_sampling: "random" (SPEC 1a) or "index_order" (SPEC 1b, KITTI scripts).
    empty_voxel: "published" keeps the released model's empty-voxel quirk (slot 0 holds patch
      row 0); "zeros" makes empty voxels all zeros (for new training only).
  """

  name: str
  radial_shells: int
  elevation_rings: int
  azimuth_sectors: int
  support_radius: float
  voxel_radius: float
  points_per_voxel: int = 30
  points_per_patch: int = 2048
  use_reference_axis: bool = True
  weights: str = "3DMatch"
  patch_sampling: PatchSampling = "random"
  empty_voxel: EmptyVoxelMode = "published"

  def __post_init__(self):
    for field in ("radial_shells", "elevation_rings", "azimuth_sectors", "points_per_voxel",
                  "points_per_patch"):
      value = getattr(self, field)
      if not isinstance(value, int) or value < 1:
        raise InputError(f"Preset {self.name!r}: {field} must be a positive integer, "
                         f"got {value!r}.")
    if self.radial_shells != 9:
      # The network's four unpadded 3x3x3 convolutions shrink the radial axis by 8 and the
      # published architecture drops it when exactly one shell is left.
      raise InputError(f"Preset {self.name!r}: radial_shells must be 9 (the network reduces 9 "
                       f"shells to 1), got {self.radial_shells}.")
    if self.elevation_rings <= 8:
      # The last convolution (kernel 2, dilation 16, 8 cells of zero padding each side) reads
      # rings r - 8 and r + 8: with 8 rings or fewer it sees only padding and every descriptor
      # would be the same constant.
      raise InputError(f"Preset {self.name!r}: elevation_rings must be at least 9 (the last "
                       f"dilated convolution reaches 8 rings up and down), got "
                       f"{self.elevation_rings}.")
    if not self.support_radius > 0 or not self.voxel_radius > 0:
      raise InputError(f"Preset {self.name!r}: support_radius and voxel_radius must be > 0, got "
                       f"{self.support_radius!r} and {self.voxel_radius!r}.")
    if self.patch_sampling not in ("random", "index_order"):
      raise InputError(f"Preset {self.name!r}: patch_sampling must be 'random' or 'index_order', "
                       f"got {self.patch_sampling!r}.")
    if self.empty_voxel not in ("published", "zeros"):
      raise InputError(f"Preset {self.name!r}: empty_voxel must be 'published' or 'zeros', got "
                       f"{self.empty_voxel!r}.")

  @property
  def num_voxels(self) -> int:
    return self.radial_shells * self.elevation_rings * self.azimuth_sectors

  @property
  def volume_shape(self) -> tuple[int, int, int, int, int]:
    """Shape of one cylindrical volume: (J, K, L, k_v, 3)."""
    return (self.radial_shells, self.elevation_rings, self.azimuth_sectors,
            self.points_per_voxel, 3)

  def replace(self, **changes) -> "Preset":
    return dataclasses.replace(self, **changes)


PRESETS: dict[str, Preset] = {
    p.name: p for p in (
        Preset("3dmatch", 9, 40, 80, 0.30, 0.04),
        Preset("eth", 9, 40, 80, 0.80, 0.10),
        Preset("kitti", 9, 30, 60, 2.0, 0.30, use_reference_axis=False, weights="KITTI",
               patch_sampling="index_order"),
        Preset("kitti_to_3dmatch", 9, 30, 60, 0.45, 0.15, weights="KITTI"),
        Preset("3dmatch_to_kitti", 9, 40, 80, 3.0, 0.50, use_reference_axis=False,
               patch_sampling="index_order"),
    )
}


def get_preset(preset: "str | Preset") -> Preset:
  """Returns the preset named `preset` (or `preset` itself if it already is one)."""
  if isinstance(preset, Preset):
    return preset
  try:
    return PRESETS[preset]
  except KeyError:
    raise InputError(f"Unknown preset {preset!r}; choose one of {sorted(PRESETS)}."
                     f"{did_you_mean(preset)}") from None


def did_you_mean(name: object) -> str:
  """' Did you mean '3dmatch'?' for a name close to a preset's (case and typos), else ''."""
  if not isinstance(name, str):
    return ""
  by_lower = {p.lower(): p for p in PRESETS}
  close = difflib.get_close_matches(name.lower(), list(by_lower), n=1, cutoff=0.6)
  return f" Did you mean {by_lower[close[0]]!r}?" if close else ""
