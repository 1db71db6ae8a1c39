"""The one padded-cloud convention (spinnet_jax.descriptor.padding) and consumers that
rely on it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spinnet_jax.descriptor import padding
from spinnet_jax.registration import ransac


def test_pad_rows_repeats_the_first_row_and_keeps_the_array_kind():
  rows = np.arange(12, dtype=np.float32).reshape(4, 3) + 1
  padded = padding.pad_rows(rows, 7)
  assert isinstance(padded, np.ndarray) and padded.dtype == np.float32
  np.testing.assert_array_equal(padded[:4], rows)
  np.testing.assert_array_equal(padded[4:], np.repeat(rows[:1], 3, axis=0))
  assert padding.pad_rows(rows, 4) is rows
  traced = jax.jit(lambda r: padding.pad_rows(r, 8))(jnp.asarray(rows))
  assert isinstance(traced, jax.Array)
  np.testing.assert_array_equal(np.asarray(traced)[:7], padded)
  np.testing.assert_array_equal(padding.pad_rows(np.zeros((0, 3)), 2), np.zeros((2, 3)))
  with pytest.raises(ValueError, match="below the 4 rows"):
    padding.pad_rows(rows, 3)


def test_masks_mark_the_rows_before_the_count_also_when_traced():
  np.testing.assert_array_equal(padding.row_mask(5, 3), [True, True, True, False, False])
  words = jax.jit(lambda c: padding.word_mask(64, c))(jnp.int32(35))
  np.testing.assert_array_equal(np.asarray(words), [0xFFFFFFFF, 0b111])
  np.testing.assert_array_equal(np.asarray(padding.word_mask(64, 0)), [0, 0])
  with pytest.raises(ValueError, match="multiple of 32"):
    padding.word_mask(40, 3)
  assert [padding.power_of_two_rows(n, 16) for n in (0, 1, 16, 17, 250)] == [16, 16, 16, 32, 256]


def test_ransac_scoring_never_finds_a_padded_target_whatever_the_hypothesis():
  """250 target keypoints padded to 256: hypotheses that move the source keypoints to the origin,
  to 1e6 m, next to target 7. Only real targets count (a zero fill would count at the origin)."""
  rng = np.random.default_rng(0)
  source = rng.uniform(-1.0, 1.0, (250, 3))
  target = rng.uniform(5.0, 6.0, (250, 3))
  kp_s, kp_t = ransac._pad(source), ransac._pad(target)
  assert kp_t.shape == (256, 3)
  rotation = jnp.zeros((3, 3, 3), jnp.float32)  # every source keypoint to the translation
  translation = jnp.asarray([[0.0, 0.0, 0.0], [1e6, 1e6, 1e6], target[7]], jnp.float32)
  fitness, rmse = ransac._score_nearest(rotation, translation, kp_s, kp_t, jnp.int32(250),
                                        jnp.float32(0.05), batch=3)
  np.testing.assert_array_equal(np.asarray(fitness), [0.0, 0.0, 1.0])
  np.testing.assert_array_equal(np.asarray(rmse), [0.0, 0.0, 0.0])
