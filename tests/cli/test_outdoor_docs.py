"""docs/registration.md's section on outdoor and aerial data (issue 34, 10): it exists and its
preset table agrees with the presets."""

from __future__ import annotations

from spinnet_jax.descriptor.presets import PRESETS
from helpers import REPO_ROOT


def test_docs_have_an_outdoor_section_with_the_presets_radii():
  text = (REPO_ROOT / "docs" / "registration.md").read_text()
  assert "## Outdoor and aerial data" in text
  section = text.split("## Outdoor and aerial data")[1].split("\n## ")[0]
  for name in ("3dmatch", "eth", "kitti"):
    radius = PRESETS[name].support_radius
    assert f"`{name}`" in section and f"{radius:g} m" in section, name
  assert "--units ft" in section and "us-ft" in section and ".laz" in section
  assert "5,000 keypoints" in section and "1,000" in section
