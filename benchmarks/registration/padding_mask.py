"""Why RANSAC's nearest-target scoring pads target keypoints with copies instead of masking them.

Times one scoring call (RANSAC's "nearest" score: for each hypothesis, the share of source
keypoints with a target keypoint within the distance) three ways on the same padded inputs:
  copies   the package's padding (`spinnet_jax.descriptor.padding`): the padded target rows repeat
           the first one, so the minimum needs no mask (what `ransac._score_nearest` does);
  select   padded target distances replaced by +inf (`jnp.where`) before the minimum;
  penalty  +inf added to padded target columns before the minimum.
All three give the same fitness (checked); the figures are docs/design.md's.

Run:  python benchmarks/registration/padding_mask.py [--hypotheses 128] [--keypoints 250]
"""

from __future__ import annotations

import argparse
import functools
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2]))


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--hypotheses", type=int, default=128)
  parser.add_argument("--keypoints", type=int, default=250)
  parser.add_argument("--repeats", type=int, default=15)
  args = parser.parse_args()
  import jax  # pylint: disable=g-import-not-at-top
  import jax.numpy as jnp  # pylint: disable=g-import-not-at-top
  from spinnet_jax.descriptor import padding  # pylint: disable=g-import-not-at-top
  from spinnet_jax.registration import ransac  # pylint: disable=g-import-not-at-top

  @functools.partial(jax.jit, static_argnames=("way",))
  def score(rotation, translation, kp_s, kp_t, count_s, count_t, distance, *, way):
    real_t = padding.row_mask(kp_t.shape[0], count_t)
    penalty = jnp.where(real_t, 0.0, jnp.inf).astype(kp_t.dtype)

    def one(r_t):
      r, t = r_t
      moved = kp_s @ r.T + t
      d2 = sum((moved[:, None, k] - kp_t[None, :, k]) ** 2 for k in range(3))
      if way == "select":
        d2 = jnp.where(real_t[None, :], d2, jnp.inf)
      elif way == "penalty":
        d2 = d2 + penalty[None, :]
      inlier = (jnp.min(d2, axis=1) < distance * distance) & padding.row_mask(
          kp_s.shape[0], count_s)
      return inlier.sum() / count_s

    return jax.lax.map(one, (rotation, translation), batch_size=rotation.shape[0])

  rng = np.random.default_rng(0)
  source = rng.uniform(-1.5, 1.5, (args.keypoints, 3))
  target = source + rng.normal(0, 0.02, source.shape)
  kp_s, kp_t = ransac._pad(source), ransac._pad(target)  # pylint: disable=protected-access
  h = args.hypotheses
  rotation = jnp.asarray(np.tile(np.eye(3), (h, 1, 1)), jnp.float32)
  translation = jnp.asarray(rng.normal(0, 0.02, (h, 3)), jnp.float32)
  call = (rotation, translation, kp_s, kp_t, jnp.int32(args.keypoints), jnp.int32(args.keypoints),
          jnp.float32(0.05))
  ways = ("copies", "select", "penalty")
  fitness = {w: np.asarray(score(*call, way=w)) for w in ways}  # compiles each
  for w in ways[1:]:
    np.testing.assert_array_equal(fitness[w], fitness["copies"])
  times = {w: [] for w in ways}
  for _ in range(args.repeats):  # interleaved, so load changes hit every way alike
    for w in ways:
      start = time.perf_counter()
      for _ in range(10):
        jax.block_until_ready(score(*call, way=w))
      times[w].append((time.perf_counter() - start) / 10)
  print(f"{h} hypotheses x {kp_s.shape[0]} source x {kp_t.shape[0]} target rows "
        f"({args.keypoints} real), {jax.devices()[0].device_kind}:")
  for w in ways:
    print(f"  {w:8s} min {1e3 * min(times[w]):6.2f} ms, median {1e3 * np.median(times[w]):6.2f} ms")


if __name__ == "__main__":
  main()
