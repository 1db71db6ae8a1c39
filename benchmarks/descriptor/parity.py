"""Parity figures against the published model's golden outputs in ../shared/golden.

For each golden file (3dmatch, eth, kitti) prints: voxel hit counts identical (patches), the
largest descriptor difference from the golden aligned points, and from the raw patches (own
reference axis) the axis difference, the minimum cosine similarity and how many of the 48
descriptors are within 1e-4. The tests in tests/descriptor/test_parity.py assert the acceptance
bounds; this prints the figures.

Run:  python benchmarks/descriptor/parity.py
"""

from __future__ import annotations

import pathlib

import jax
import numpy as np

import spinnet_jax
from spinnet_jax.descriptor import spatial_transformer as st
from spinnet_jax.descriptor import voxel_query

GOLDEN = pathlib.Path(__file__).resolve().parents[3] / "shared" / "golden"


def main() -> None:
  for name in ("3dmatch", "eth", "kitti"):
    with np.load(GOLDEN / f"spinnet_{name}_golden.npz") as f:
      g = {k: f[k] for k in f.files}
    model = spinnet_jax.load_pretrained(name)
    preset = model.preset
    counts = np.asarray(jax.jit(jax.vmap(lambda a: voxel_query.voxel_query(a, preset)[1]))(
        g["aligned_points"]))
    same_counts = int(np.all(counts == g["voxel_hit_count"], axis=1).sum())
    volumes = jax.jit(jax.vmap(lambda a: st.spun_voxels(a, preset).reshape(preset.volume_shape)))(
        g["aligned_points"])
    from_aligned = np.asarray(model.network(volumes))
    golden_raw = g["descriptor"]  # raw (not normalised) outputs of the published model
    raw = spinnet_jax.describe_patches(g["patches"], model=model, normalize=False)
    unit = lambda d: d / np.linalg.norm(d, axis=1, keepdims=True)
    diff_aligned = np.abs(from_aligned - golden_raw).max(axis=1)
    diff_raw = np.abs(raw - golden_raw).max(axis=1)
    cosine = np.sum(unit(raw) * unit(golden_raw), axis=1)
    line = (f"{name:8s} hit counts identical {same_counts}/48 | from aligned points: max |diff| "
            f"{diff_aligned.max():.2e} | from raw patches: min cosine {cosine.min():.7f}, "
            f"within 1e-4 {int((diff_raw < 1e-4).sum())}/48")
    if preset.use_reference_axis:
      offsets = g["patches"] - g["keypoints"][:, None, :]
      axes = np.asarray(jax.jit(jax.vmap(st.reference_axis))(offsets, g["keypoints"]))
      line += f", axis max |diff| {np.abs(axes - g['z_axis']).max():.2e}"
      line += f", same sign {int((np.sum(axes * g['z_axis'], axis=1) > 0).sum())}/48"
    print(line, flush=True)


if __name__ == "__main__":
  main()
