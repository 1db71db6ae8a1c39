"""A whole scene from its scans: every candidate pair registered, a pose graph, one set of poses.

`reconstruct(clouds)` describes each scan once (`pipeline.CloudSet`: nested keypoints, the
descriptor cache), registers candidate pairs with `register`'s own alignment (the estimator, ICP
and the verdict), and turns the pairs into poses:

1. **Candidates**: every pair for up to `ALL_PAIRS_UP_TO` scans; beyond, each scan's `top`
   best-matching scans by descriptor agreement (the share of its keypoints with a mutual
   nearest-neighbour match in the other scan) and its neighbours in the given order.
2. **Edges**: a registered pair is an edge if its verdict probability reaches `min_probability`
   (default `EDGE_PROBABILITY`, 0.85: stricter than "likely correct", because in a graph a missing
   edge costs little where other paths link its scans, and a wrong one can move a whole group);
   likely wrong, failed and less certain pairs are rejected and never reach the graph.
   **Free space**: each scan is in its sensor's frame (the sensor at the origin unless `sensors`
   says otherwise), so the space between its sensor and the surfaces it sees is empty. An edge
   that puts more than `FREE_SPACE_CONFLICT` of either scan's points (among those in directions
   where the other scan's sensor sees a surface, in 1-degree cells) more than
   `support_radius / 3` in front of the nearest surface it sees there is rejected: a room's
   right-angle or half-turn answer scores high on fitness, but its walls cut through the other
   scan's empty space (`free_space=False` turns the check off for clouds not in their sensors'
   frames; scans whose points lie beyond `FREE_SPACE_MAX_RANGE` support radii of their sensor,
   such as georeferenced tiles, are not checked, with a warning).
3. **A consistent tree**: the maximum spanning tree by verdict probability gives first poses;
   every other edge closes a cycle of the tree, and agrees with it when its transform is within
   15 deg and one support radius of the tree's. A tree edge that more cycles contradict than
   confirm is dropped (a wrong registration with a high score), and the tree rebuilt; edges that
   still contradict the tree are rejected.
4. **The pose graph**: Open3D's `global_optimization` (Levenberg-Marquardt with the line process
   of Choi et al. 2015) on the tree edges (certain) and the agreeing loop closures (uncertain),
   information matrices from `get_information_matrix_from_point_clouds` (correspondences within
   two voxels), the line process's distance one support radius (the loop closures' agreement
   tolerance), every option stated (`alignment.optimise_pose_graph`); loop closures the line
   process prunes are reported.

Scans that no chain of edges links to the reference scan are unplaced; each group of linked
scans is returned with its own poses. Poses map each scan's frame into the reference scan's.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import numbers
import time
from typing import Optional

import numpy as np

from spinnet_jax.errors import InputError, RegistrationError
from spinnet_jax.registration import metrics, pipeline
# The free-space test itself lives with `register`'s steps; named here as reconstruct uses it.
from spinnet_jax.registration.free_space import (  # pylint: disable=unused-import
    FREE_SPACE_CELL_DEG, FREE_SPACE_MAX_RANGE, SensorView, free_space_share, in_sensor_frame)
from spinnet_jax.registration.result import Registration

logger = logging.getLogger(__name__)

ALL_PAIRS_UP_TO = 20  # scans: every pair is a candidate up to this many
TOP = 6  # best-matching scans per scan beyond it
MAX_ROTATION_DEG = 15.0  # an edge agrees with the tree within these (and one support radius)
# The verdict probability from which a registered pair is an edge. Chosen on two staged scenes
# (benchmarks/registration/scenes.py, docs/registration.md): the held-out precision of the
# verdict is 0.986 there (recall 0.84), against 0.95 at its likely-correct threshold; home_at's
# relative-pose recall went from 92.5 / 71.4 % (3DMatch / 3DLoMatch) at the likely-correct
# threshold to 99.1 / 92.2 %, redkitchen's from 100.0 / 98.3 % to 100.0 / 100.0 % (that verdict,
# since refitted). With the six-scene verdict (likely correct from 0.72) the bars 0.52-0.9 are
# within 0.9 points of each other on the six scenes; 0.85 and 0.9 give the best 3DMatch recall
# (96.7 %; 3DLoMatch 89.9 and 89.6 %).
EDGE_PROBABILITY = 0.85
# The share of a scan's points (among those in cells where the other scan's sensor sees a
# surface) that an edge may put in that sensor's free space. On the six staged scenes' edges at
# the bar, about the right ones' 98th percentile (0.084); it rejects 58 of the 71 wrong ones and
# 25 of the 1,018 right ones, and leave-one-scene-out picks it on every scene from 4-15 %
# (docs/registration.md, "Free space").
FREE_SPACE_CONFLICT = 0.08
LINE_PROCESS_SCALE = 1.0  # the pose graph's line-process distance, in support radii


@dataclasses.dataclass(frozen=True)
class SceneEdge:
  """One registered candidate pair and what became of it.

  Attributes:
    source, target: scan names; `transform` maps source into target (x_t = T x_s).
    transform: the registration's (None when it failed).
    probability: the verdict's (NaN when it failed).
    used: whether the pose graph kept it.
    why: "tree" or "loop closure" when used; else why not: "likely wrong", "failed: ...",
      "below the graph's bar (...)", "occupies free space (...)", "contradicts the graph
      (... deg, ... m)", "pruned by the pose graph".
    free_space: the larger share of either scan's points the transform puts in the other's free
      space (see the module docstring; NaN where not measured: failed, likely wrong or below
      the bar, `free_space=False`, or a scan too far from its sensor to be in its frame).
  """

  source: str
  target: str
  transform: Optional[np.ndarray]
  probability: float
  used: bool
  why: str
  free_space: float = float("nan")

  def to_dict(self) -> dict:
    return {"source": self.source, "target": self.target, "used": self.used, "why": self.why,
            "probability": None if self.probability != self.probability else self.probability,
            "free_space": None if self.free_space != self.free_space else self.free_space,
            "transform": None if self.transform is None else np.round(self.transform, 9).tolist()}


@dataclasses.dataclass(frozen=True)
class SceneResult:
  """A reconstructed scene.

  Attributes:
    poses: {scan: 4x4} for the scans placed with the reference, each mapping the scan's frame
      into the reference scan's.
    reference: the scan whose frame the poses are in.
    groups: the scans in groups linked by edges, the reference's first; a scene that fell apart
      has more than one.
    group_poses: for each group, {scan: 4x4} into the group's first scan's frame (the first
      group's are `poses`).
    unplaced: scans not linked to the reference (in other groups).
    edges: every registered candidate pair (`SceneEdge`), used or rejected, and why.
    candidates: how the pairs were chosen.
    timings: seconds: "describe", "candidates", "register", "graph".
  """

  poses: dict
  reference: str
  groups: list
  group_poses: list
  unplaced: list
  edges: list
  candidates: str
  timings: dict

  def __repr__(self) -> str:
    used = sum(e.used for e in self.edges)
    return (f"SceneResult({len(self.poses)} of {len(self.poses) + len(self.unplaced)} scans "
            f"placed in {self.reference!r}'s frame, {len(self.groups)} group(s), {used} of "
            f"{len(self.edges)} registered pairs used)")


def reconstruct(clouds, *, model="3dmatch", keypoints=None, sensors=None, seed: int = 0,
                icp=True, preset=None, batch_size: Optional[int] = None,
                precision: str = "float32", cache_dir=None, estimator: str = "sc2",
                descriptors: Optional[dict] = None, reference: Optional[str] = None,
                pairs="auto", top: int = TOP,
                min_probability: float = EDGE_PROBABILITY, free_space: bool = True) -> SceneResult:
  """Registers a scene's scans into one frame (see the module docstring).

  Args:
    clouds: {name: (N, 3) array or file path}, or a list of them (as `register_many`).
    model, keypoints, sensors, seed, icp, preset, batch_size, precision, cache_dir, estimator,
      descriptors: as for `register_many`.
    reference: the scan whose frame the poses are in (default the first).
    pairs: "auto" (every pair up to ALL_PAIRS_UP_TO scans, else the best-matching ones),
      "all", or a list of (source, target) names.
    top: best-matching scans per scan under "auto" beyond ALL_PAIRS_UP_TO scans.
    min_probability: the verdict probability from which a registered pair is an edge (default
      `EDGE_PROBABILITY`); pairs below it, but likely correct, are rejected as "below the
      graph's bar".
    free_space: reject edges that put one scan's surfaces in the space its partner's sensor sees
      through (see the module docstring; the sensors are `sensors`, default each scan's
      origin), and let the verdict read it (`register`'s `free_space`). Turn it off for clouds
      not in their sensors' frames (merged or georeferenced tiles).

  Returns:
    A `SceneResult`.
  """
  start = time.perf_counter()
  named = pipeline.named_clouds(clouds)
  names = list(named)
  if len(names) < 2:
    raise InputError(f"reconstruct needs at least two scans, got {len(names)}.")
  reference = names[0] if reference is None else str(reference)
  _check_probability(min_probability)
  if reference not in named:
    raise InputError(f"reference {reference!r} is not one of the scans.")
  estimation_check = pipeline.estimation.check_estimator
  estimation_check(estimator)
  cloud_set = pipeline.CloudSet(named, model=model, keypoints=keypoints, sensors=sensors,
                                seed=seed, preset=preset, batch_size=batch_size,
                                precision=precision, cache_dir=cache_dir,
                                descriptors=descriptors)
  described = {name: cloud_set.get(name)[0] for name in names}
  preset = cloud_set.describer.preset
  timings = {"describe": time.perf_counter() - start}
  start = time.perf_counter()
  candidates, rule = candidate_pairs(names, described, pairs, top)
  timings["candidates"] = time.perf_counter() - start
  start = time.perf_counter()
  from spinnet_jax.progress import progress  # pylint: disable=g-import-not-at-top
  registered = []
  for source, target in progress(candidates, desc="registering pairs"):
    try:
      result = cloud_set.align(source, target, icp=icp, ransac_iterations=50_000,
                               estimator=estimator, free_space=free_space)
      registered.append((source, target, result, None))
    except RegistrationError as e:
      registered.append((source, target, None, str(e).split(". Check that")[0]))
  timings["register"] = time.perf_counter() - start
  start = time.perf_counter()
  downs = {name: described[name].down for name in names}
  result = solve(names, registered, downs, preset.support_radius, reference, min_probability,
                 sensors=sensors, free_space=free_space)
  timings["graph"] = time.perf_counter() - start
  return dataclasses.replace(result, candidates=rule, timings=timings)


def agreement(described: dict, names: list) -> np.ndarray:
  """(n, n): the share of scan i's keypoints with a mutual descriptor match in scan j."""
  n = len(names)
  score = np.zeros((n, n))
  for i, j in itertools.combinations(range(n), 2):
    a, b = described[names[i]], described[names[j]]
    matches = len(metrics.mutual_nearest_neighbours(a.descriptors, b.descriptors))
    score[i, j] = matches / max(len(a.keypoints), 1)
    score[j, i] = matches / max(len(b.keypoints), 1)
  return score


def candidate_pairs(names: list, described: dict, pairs, top: int) -> tuple[list, str]:
  """(source, target) pairs to register, and the rule that chose them (for the result)."""
  if not isinstance(pairs, str):
    chosen = [(str(s), str(t)) for s, t in pairs]
    missing = sorted({p for pair in chosen for p in pair} - set(names))
    if missing:
      raise InputError(f"pairs name scans that were not given: {', '.join(missing[:5])}.")
    return chosen, f"{len(chosen)} given pairs"
  if pairs not in ("auto", "all"):
    raise InputError(f"pairs={pairs!r}: give 'auto', 'all' or a list of (source, target).")
  if pairs == "all" or len(names) <= ALL_PAIRS_UP_TO:
    chosen = [(names[j], names[i]) for i, j in itertools.combinations(range(len(names)), 2)]
    return chosen, f"every pair of {len(names)} scans"
  score = agreement(described, names)
  keep = set()
  for i in range(len(names)):
    both = np.minimum(score[i], score[:, i])
    both[i] = -1
    for j in np.argsort(-both, kind="stable")[:top]:
      keep.add((min(i, j), max(i, j)))
    if i + 1 < len(names):
      keep.add((i, i + 1))
  chosen = [(names[j], names[i]) for i, j in sorted(keep)]
  return chosen, (f"{len(chosen)} pairs of {len(names)} scans: each scan's {top} best-matching "
                  "scans by mutual descriptor matches, and its neighbours in the given order")


def _discrepancy(a: np.ndarray, b: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
  """(degrees, metres) between two transforms of one source: the rotation between them and how
  far they put the source's centre apart."""
  cos = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1.0) / 2.0
  shift = np.linalg.norm((a[:3, :3] - b[:3, :3]) @ centre + a[:3, 3] - b[:3, 3])
  return math.degrees(math.acos(max(-1.0, min(1.0, cos)))), float(shift)


class _Tree:
  """A maximum spanning forest by verdict probability over the edges (indices into `edges`)."""

  def __init__(self, names: list, edges: list):
    parent = {n: n for n in names}

    def find(x):
      while parent[x] != x:
        parent[x] = parent[parent[x]]
        x = parent[x]
      return x

    self.tree = []
    for k in sorted(range(len(edges)), key=lambda k: (-edges[k][3], k)):
      s, t = edges[k][0], edges[k][1]
      rs, rt = find(s), find(t)
      if rs != rt:
        parent[rs] = rt
        self.tree.append(k)
    self.adjacent = {n: [] for n in names}
    for k in self.tree:
      s, t = edges[k][0], edges[k][1]
      self.adjacent[s].append((t, k))
      self.adjacent[t].append((s, k))

  def components(self, names: list, first: str) -> list:
    seen, out = set(), []
    for root in [first] + [n for n in names if n != first]:
      if root in seen:
        continue
      group, stack = [], [root]
      seen.add(root)
      while stack:
        node = stack.pop()
        group.append(node)
        for other, _ in self.adjacent[node]:
          if other not in seen:
            seen.add(other)
            stack.append(other)
      out.append(sorted(group, key=names.index))
    return out

  def poses(self, root: str, edges: list) -> tuple[dict, dict]:
    """{scan: pose into root's frame}, {scan: (parent, edge index)} over root's component."""
    poses, via, stack = {root: np.eye(4)}, {}, [root]
    while stack:
      node = stack.pop()
      for other, k in self.adjacent[node]:
        if other in poses:
          continue
        s, t, transform = edges[k][0], edges[k][1], edges[k][2]
        # pose_s = pose_t @ T (x_t = T x_s); pose_t = pose_s @ T^-1.
        poses[other] = (poses[node] @ transform if other == s else
                        poses[node] @ np.linalg.inv(transform))
        via[other] = (node, k)
        stack.append(other)
    return poses, via

  def path(self, a: str, b: str, via: dict) -> set:
    """The tree edges between two scans of one component (parents from `poses`)."""
    def up(x):
      chain = []
      while x in via:
        x, k = via[x]
        chain.append((x, k))
      return chain
    ua, ub = up(a), up(b)
    ancestors_b = {node for node, _ in ub} | {b}
    edges_a = []
    node = a
    for parent, k in ua:
      if node in ancestors_b:
        break
      edges_a.append(k)
      node = parent
    meet = node
    edges_b, node = [], b
    for parent, k in ub:
      if node == meet:
        break
      edges_b.append(k)
      node = parent
    return set(edges_a) | set(edges_b)


def _check_probability(value) -> None:
  if isinstance(value, bool) or not (isinstance(value, numbers.Real) and 0.0 <= value <= 1.0):
    raise InputError(f"min_probability {value!r}: give a verdict probability from 0 to 1 "
                     f"(default {EDGE_PROBABILITY}).")


def solve(names: list, registered: list, downs: dict, support_radius: float,
          reference: str, min_probability: float = EDGE_PROBABILITY, *,
          sensors: Optional[dict] = None, free_space: bool = True) -> SceneResult:
  """Poses from registered pairs (see the module docstring, steps 2 to 4).

  Args:
    names: the scans, in order.
    registered: (source, target, Registration or None, error or None) per candidate pair.
    downs: {scan: voxel-downsampled points} (information matrices, discrepancies).
    support_radius: the preset's (distances scale with it: voxel = radius / 12).
    reference: the scan of the result's frame.
    min_probability: the verdict probability from which a pair is an edge.
    sensors: {scan: (x, y, z)} sensor positions in the scans' frames (default the origin).
    free_space: reject edges that put surfaces in a sensor's free space (FREE_SPACE_CONFLICT).
  """
  _check_probability(min_probability)
  edges_out: dict[int, SceneEdge] = {}
  views: dict = {}

  def view(name):
    if name not in views:
      sensor = np.asarray(np.zeros(3) if not sensors or name not in sensors else sensors[name],
                          np.float64)
      points = np.asarray(downs[name], np.float64)
      # A scan whose points lie far beyond any sensor's range from its "sensor" (a georeferenced
      # tile at the origin of its coordinates) is not in a sensor's frame: no free space.
      views[name] = (SensorView(points, sensor) if in_sensor_frame(points, sensor, support_radius)
                     else None)
    return views[name]

  shares: dict[int, float] = {}
  in_free_space = 0  # edges above the bar rejected by free space
  edges = []  # (source, target, transform, probability, index into registered)
  for index, (source, target, result, error) in enumerate(registered):
    if result is None:
      edges_out[index] = SceneEdge(source, target, None, float("nan"), False, f"failed: {error}")
    elif not result.verdict.likely_correct:
      edges_out[index] = SceneEdge(source, target, result.transform, result.verdict.probability,
                                   False, f"likely wrong (probability "
                                          f"{result.verdict.probability:.2f})")
    elif result.verdict.probability < min_probability:
      edges_out[index] = SceneEdge(source, target, result.transform, result.verdict.probability,
                                   False, f"below the graph's bar (probability "
                                          f"{result.verdict.probability:.2f} < "
                                          f"{min_probability:g})")
    else:
      pair_views = (view(source), view(target)) if free_space else (None, None)
      if None not in pair_views:
        share = shares[index] = free_space_share(downs[source], downs[target], result.transform,
                                                 support_radius, views=pair_views)
        if share > FREE_SPACE_CONFLICT:
          in_free_space += 1
          edges_out[index] = SceneEdge(
              source, target, result.transform, result.verdict.probability, False,
              f"occupies free space ({100 * share:.0f} % of a scan's points in front of the "
              f"surfaces the other's sensor sees > {100 * FREE_SPACE_CONFLICT:g} %)", share)
          continue
      edges.append((source, target, result.transform, result.verdict.probability, index))
  far = sorted(name for name, v in views.items() if v is None)
  if far:
    logger.warning("free space not checked for %d scans whose points lie more than %g m (%d "
                   "support radii) from their sensor, such as %s: not in a sensor's frame? Pass "
                   "sensors= to check them.", len(far), FREE_SPACE_MAX_RANGE * support_radius,
                   FREE_SPACE_MAX_RANGE, far[0])
  above_bar = len(edges) + in_free_space
  if above_bar >= 4 and in_free_space > above_bar / 2:
    logger.warning("free space rejected %d of the %d pairs above the graph's bar: are the scans "
                   "in their sensors' frames? Pass each scan's sensor position (sensors=) or "
                   "free_space=False.", in_free_space, above_bar)
  centres = {n: np.asarray(downs[n], np.float64).mean(axis=0) for n in names}
  dropped: dict[int, str] = {}
  while True:
    alive = [e for k, e in enumerate(edges) if k not in dropped]
    keys = [k for k in range(len(edges)) if k not in dropped]
    tree = _Tree(names, alive)
    groups = tree.components(names, reference)
    votes = {k: [0, 0] for k in tree.tree}  # (agree, contradict) per tree edge
    contradicting = {}
    for group in groups:
      poses, via = tree.poses(group[0], alive)
      for k, (s, t, transform, _, _) in enumerate(alive):
        if k in votes or s not in poses:
          continue
        implied = np.linalg.inv(poses[t]) @ poses[s]
        degrees, metres = _discrepancy(transform, implied, centres[s])
        agrees = degrees < MAX_ROTATION_DEG and metres < support_radius
        if not agrees:
          contradicting[k] = (degrees, metres)
        for j in tree.path(s, t, via):
          votes[j][0 if agrees else 1] += 1
    suspect = [(votes[j][1] - votes[j][0], -alive[j][3], j) for j in tree.tree
               if votes[j][1] > votes[j][0]]
    if not suspect:
      break
    _, _, worst = max(suspect)
    dropped[keys[worst]] = (f"contradicts the graph ({votes[worst][1]} cycles against, "
                            f"{votes[worst][0]} for)")
  for k, (degrees, metres) in contradicting.items():
    dropped[keys[k]] = f"contradicts the graph ({degrees:.1f} deg, {metres:.2f} m off)"
  for k, why in dropped.items():
    s, t, transform, p, index = edges[k]
    edges_out[index] = SceneEdge(s, t, transform, p, False, why, shares.get(index, math.nan))
  kept = [k for k in range(len(edges)) if k not in dropped]
  alive = [edges[k] for k in kept]
  tree = _Tree(names, alive)
  groups = tree.components(names, reference)
  group_poses = []
  for group in groups:
    poses, pruned = _optimise(group, tree, alive, downs, support_radius)
    group_poses.append(poses)
    for k, (s, t, transform, p, index) in enumerate(alive):
      if s in poses:
        why = ("pruned by the pose graph" if k in pruned else
               "tree" if k in tree.tree else "loop closure")
        edges_out[index] = SceneEdge(s, t, transform, p, k not in pruned, why,
                                     shares.get(index, math.nan))
  ordered = [edges_out[i] for i in sorted(edges_out)]
  unplaced = [n for group in groups[1:] for n in group]
  if unplaced:
    logger.warning("%d of %d scans are not linked to %s: %s", len(unplaced), len(names),
                   reference, ", ".join(unplaced[:8]) + (" ..." if len(unplaced) > 8 else ""))
  return SceneResult(group_poses[0], reference, groups, group_poses, unplaced, ordered, "", {})


def _optimise(group: list, tree: "_Tree", edges: list, downs: dict,
              support_radius: float) -> tuple[dict, set]:
  """Open3D's global optimisation of one group: ({scan: pose}, pruned edge indices)."""
  poses, _ = tree.poses(group[0], edges)
  if len(group) == 1:
    return poses, set()
  from spinnet_jax.registration import alignment  # pylint: disable=g-import-not-at-top (open3d)
  voxel = support_radius / 12
  index = {name: i for i, name in enumerate(group)}
  members = [k for k, e in enumerate(edges) if e[0] in index]
  graph_edges = [(index[edges[k][0]], index[edges[k][1]], edges[k][2],
                  alignment.information_matrix(downs[edges[k][0]], downs[edges[k][1]],
                                               edges[k][2], 2 * voxel), k not in tree.tree)
                 for k in members]
  # The line process scales residuals by LINE_PROCESS_SCALE support radii: loop closures got here
  # by agreeing with the tree within 15 deg and one support radius, and the tree itself drifts
  # along its chains; at the 2 voxels of the information matrices it pruned right loop closures
  # that correct that drift (home_at: 29 onto 8, 0.8 deg from the truth, pruned while the chain
  # from 8 to 29 drifted 8-11 deg; docs/registration.md).
  optimised, survived = alignment.optimise_pose_graph([poses[name] for name in group],
                                                      graph_edges,
                                                      LINE_PROCESS_SCALE * support_radius)
  pruned = {k for k, keep in zip(members, survived) if not keep}
  # Node 0 (the group's first scan) is the reference: its pose stays the identity.
  first = np.linalg.inv(optimised[0])
  return {name: first @ optimised[index[name]] for name in group}, pruned
