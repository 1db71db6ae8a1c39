"""SpinNet's training objective: the hardest-in-batch contrastive loss (docs/model.md section 4).

A batch holds B (anchor, positive) descriptor pairs; row i of the anchor-to-positive distance
matrix D has its positive on the diagonal and its negatives everywhere else. The loss pulls
D_ii below the positive margin (0.1) and pushes the closest negative beyond the negative margin
(1.4), as the published `ContrastiveLoss` (batch-hard, arXiv:1703.07737) does.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from spinnet_jax.descriptor.model import normalize

POSITIVE_MARGIN = 0.1
NEGATIVE_MARGIN = 1.4
# The published cdist adds this inside the square root so its gradient exists at zero distance.
_DISTANCE_EPS = 1e-12
def pairwise_distances(anchors: jax.Array, positives: jax.Array) -> jax.Array:
  """(B, B) Euclidean distances sqrt(sum sq + 1e-12) between rows of `anchors` and `positives`."""
  diff = anchors[:, None, :] - positives[None, :, :]
  return jnp.sqrt(jnp.sum(diff * diff, axis=-1) + _DISTANCE_EPS)


def hardest_contrastive_from_distances(distances: jax.Array, *,
                                       positive_margin: float = POSITIVE_MARGIN,
                                       negative_margin: float = NEGATIVE_MARGIN
                                       ) -> tuple[jax.Array, dict[str, jax.Array]]:
  """The batch-hard contrastive loss of a (B, B) anchor-to-positive distance matrix.

  Args:
    distances: (B, B), B >= 2; entry (i, j) is the distance from anchor i to positive j.
    positive_margin: positives closer than this cost nothing.
    negative_margin: negatives further than this cost nothing.

  Returns:
    (loss, metrics): the mean over rows of max(d_pos - m_pos, 0) + max(m_neg - d_neg, 0), with
    d_pos = D_ii and d_neg = min_{j != i} D_ij; metrics hold 'accuracy' (the fraction of rows with
    d_pos < d_neg), 'positive_distance' and 'negative_distance' (batch means).
  """
  batch = distances.shape[0]
  if distances.shape != (batch, batch) or batch < 2:
    raise ValueError(f"The contrastive loss needs a square distance matrix of a batch of at least "
                     f"2 pairs (it mines negatives inside the batch); got shape {distances.shape}.")
  diagonal = jnp.eye(batch, dtype=bool)
  positive = jnp.diagonal(distances)
  negative = jnp.min(jnp.where(diagonal, jnp.inf, distances), axis=1)
  loss = jnp.mean(jax.nn.relu(positive - positive_margin) + jax.nn.relu(negative_margin - negative))
  metrics = {"accuracy": jnp.mean((positive < negative).astype(jnp.float32)),
             "positive_distance": jnp.mean(positive),
             "negative_distance": jnp.mean(negative)}
  return loss, metrics


def hardest_contrastive_loss(anchor_descriptors: jax.Array, positive_descriptors: jax.Array, *,
                             positive_margin: float = POSITIVE_MARGIN,
                             negative_margin: float = NEGATIVE_MARGIN
                             ) -> tuple[jax.Array, dict[str, jax.Array]]:
  """The training loss of raw (B, 32) network outputs: L2-normalise, then the batch-hard loss."""
  # model.normalize is torch's F.normalize(p=2, dim=1): x / max(||x||, 1e-12).
  distances = pairwise_distances(normalize(anchor_descriptors), normalize(positive_descriptors))
  return hardest_contrastive_from_distances(distances, positive_margin=positive_margin,
                                            negative_margin=negative_margin)
