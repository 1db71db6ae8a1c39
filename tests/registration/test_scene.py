"""spinnet_jax.reconstruct's pose graph: a wrong edge with a high score is rejected, a scene that
falls apart is returned in groups, and the poses follow Open3D's conventions."""

from __future__ import annotations

import numpy as np
import pytest

from spinnet_jax.datasets.base import random_rotation
from spinnet_jax.registration import metrics, scene
from spinnet_jax.registration.result import Registration, Verdict


def _pose(seed: int, spread: float = 1.0) -> np.ndarray:
  pose = np.eye(4)
  pose[:3, :3] = random_rotation(seed)
  pose[:3, 3] = np.random.default_rng(seed).uniform(-spread, spread, 3)
  return pose


def _registration(transform: np.ndarray, probability: float) -> Registration:
  verdict = Verdict(probability, probability >= 0.5, 15.0, 0.3, {})
  return Registration(transform, verdict=verdict)


def _scene(num_scans: int, seed: int = 0):
  """Scans of one room (each sees all of it, in its own frame) and their true poses."""
  rng = np.random.default_rng(seed)
  world = rng.uniform(-1.5, 1.5, (2000, 3)) * [1.0, 1.0, 0.4]
  poses = {f"s{i}": (np.eye(4) if i == 0 else _pose(seed + i)) for i in range(num_scans)}
  downs = {n: (world - p[:3, 3]) @ p[:3, :3] for n, p in poses.items()}  # inv(pose) @ world
  return poses, downs


def _true(poses, source, target, noise_deg=0.3, seed=0):
  """x_target = T x_source, a little off (as a registration is)."""
  nudge = np.eye(4)
  nudge[:3, :3] = random_rotation(seed)[:3, :3]
  angle = np.deg2rad(noise_deg)
  axis = np.array([0.0, 0.0, 1.0])
  nudge[:3, :3] = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                            [0, 0, 1]])
  nudge[:3, 3] = 0.005 * axis
  return nudge @ np.linalg.inv(poses[target]) @ poses[source]


def _errors_to_truth(result, poses):
  out = {}
  for name, pose in result.poses.items():
    truth = np.linalg.inv(poses[result.reference]) @ poses[name]
    out[name] = (metrics.rotation_error_deg(pose, truth), metrics.translation_error(pose, truth))
  return out


def test_a_wrong_edge_with_the_highest_score_is_rejected_and_the_poses_hold():
  poses, downs = _scene(6)
  names = list(poses)
  registered = []
  for k, (i, j) in enumerate((i, j) for i in range(6) for j in range(i + 1, 6)):
    registered.append((names[j], names[i], _registration(_true(poses, names[j], names[i], seed=k),
                                                         0.9), None))
  # s5 onto s2: a symmetric room's wrong answer, 120 deg off, scored above every right one.
  wrong = _pose(99) @ np.linalg.inv(poses["s2"]) @ poses["s5"]
  registered = [r for r in registered if (r[0], r[1]) != ("s5", "s2")]
  registered.append(("s5", "s2", _registration(wrong, 0.99), None))
  # These scans are not what a sensor sees (points fill the room): the vote alone is under test.
  result = scene.solve(names, registered, downs, 0.30, "s0", free_space=False)
  by_pair = {(e.source, e.target): e for e in result.edges}
  assert not by_pair["s5", "s2"].used and "contradicts the graph" in by_pair["s5", "s2"].why
  assert sum(e.used for e in result.edges) == len(registered) - 1
  errors = _errors_to_truth(result, poses)
  assert set(errors) == set(names) and result.unplaced == []
  assert all(deg < 15 and m < 0.30 for deg, m in errors.values()), errors
  assert all(deg < 1.5 and m < 0.05 for deg, m in errors.values()), errors  # and close
  np.testing.assert_allclose(result.poses["s0"], np.eye(4), atol=1e-9)


def test_a_scene_in_two_groups_returns_both_and_names_the_unplaced():
  poses, downs = _scene(5, seed=3)
  registered = [("s1", "s0", _registration(_true(poses, "s1", "s0"), 0.9), None),
                ("s2", "s1", _registration(_true(poses, "s2", "s1"), 0.9), None),
                ("s4", "s3", _registration(_true(poses, "s4", "s3"), 0.9), None),
                # Between the groups only failures and a likely-wrong result: no link.
                ("s3", "s0", None, "SC2 found no consensus among 300 correspondences"),
                ("s4", "s2", _registration(_pose(7), 0.2), None)]
  result = scene.solve(list(poses), registered, downs, 0.30, "s0")
  assert result.groups == [["s0", "s1", "s2"], ["s3", "s4"]]
  assert result.unplaced == ["s3", "s4"] and set(result.poses) == {"s0", "s1", "s2"}
  assert set(result.group_poses[1]) == {"s3", "s4"}
  np.testing.assert_allclose(result.group_poses[1]["s3"], np.eye(4), atol=1e-9)
  truth = np.linalg.inv(poses["s3"]) @ poses["s4"]
  assert metrics.rotation_error_deg(result.group_poses[1]["s4"], truth) < 1.0
  why = {(e.source, e.target): e.why for e in result.edges}
  assert why["s3", "s0"].startswith("failed: SC2 found no consensus")
  assert why["s4", "s2"] == "likely wrong (probability 0.20)"


def test_likely_correct_pairs_below_the_graphs_bar_are_not_edges():
  poses, downs = _scene(3, seed=5)
  registered = [("s1", "s0", _registration(_true(poses, "s1", "s0"), 0.95), None),
                ("s2", "s1", _registration(_true(poses, "s2", "s1"), 0.7), None),
                ("s2", "s0", _registration(_true(poses, "s2", "s0"), 0.6), None)]
  result = scene.solve(list(poses), registered, downs, 0.30, "s0")
  assert result.unplaced == ["s2"] and scene.EDGE_PROBABILITY == 0.85
  why = {(e.source, e.target): e.why for e in result.edges}
  assert why["s2", "s1"] == "below the graph's bar (probability 0.70 < 0.85)"
  assert why["s2", "s0"] == "below the graph's bar (probability 0.60 < 0.85)"
  lenient = scene.solve(list(poses), registered, downs, 0.30, "s0", min_probability=0.5)
  assert lenient.unplaced == [] and all(e.used for e in lenient.edges)
  errors = _errors_to_truth(lenient, poses)
  assert all(deg < 15 and m < 0.30 for deg, m in errors.values()), errors
  for bad in (1.5, -0.1, "0.9"):
    with pytest.raises(ValueError, match="min_probability"):
      scene.solve(list(poses), registered, downs, 0.30, "s0", min_probability=bad)


def test_candidates_are_every_pair_of_a_small_scene_and_the_best_matching_of_a_large_one():
  class Described:
    def __init__(self, descriptors):
      self.descriptors, self.keypoints = descriptors, descriptors
  rng = np.random.default_rng(0)
  names = [f"s{i}" for i in range(30)]
  # Scan i shares half its descriptors with scan i + 5: its best match beyond its neighbours.
  base = {n: rng.normal(size=(40, 8)) for n in names}
  for i in range(25):
    base[names[i + 5]][:20] = base[names[i]][:20]
  described = {n: Described(d) for n, d in base.items()}
  small, rule = scene.candidate_pairs(names[:6], described, "auto", top=2)
  assert len(small) == 15 and "every pair" in rule
  large, rule = scene.candidate_pairs(names, described, "auto", top=2)
  pairs = {frozenset(p) for p in large}
  assert {frozenset(("s0", "s5")), frozenset(("s0", "s1"))} <= pairs and "best-matching" in rule
  assert len(large) < 30 * 29 / 2 / 4
  with pytest.raises(ValueError, match="not given"):
    scene.candidate_pairs(names, described, [("s0", "x")], top=2)


def _room_scans(sensors: dict, seed: int = 0):
  """Scans of a 6 x 4 x 3 m room (walls, floor, ceiling, a table): each the surface points within
  4 m of its sensor, in a frame with the sensor at the origin turned by a yaw of its own."""
  rng = np.random.default_rng(seed)
  size = np.array([6.0, 3.0, 4.0])  # x, y (up), z
  faces = []
  for axis in range(3):
    for side in (0.0, 1.0):
      p = rng.uniform(0, 1, (3000, 3)) * size
      p[:, axis] = side * size[axis]
      faces.append(p)
  table = rng.uniform(0, 1, (800, 3)) * [1.2, 0.0, 0.8] + [1.0, 0.75, 1.0]
  world = np.concatenate(faces + [table]) - size / 2
  poses, scans = {}, {}
  for k, (name, position) in enumerate(sensors.items()):
    yaw = np.deg2rad(40.0 * k + 10.0)
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]
    pose[:3, 3] = position  # the scan's frame (its sensor at the origin) into the room's
    near = world[np.linalg.norm(world - position, axis=1) < 4.0]
    poses[name], scans[name] = pose, (near - pose[:3, 3]) @ pose[:3, :3]
  return poses, scans


def _turn(degrees: float) -> np.ndarray:
  out, a = np.eye(4), np.deg2rad(degrees)
  out[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
  return out


def test_an_edge_that_puts_walls_in_a_sensors_free_space_is_rejected():
  poses, scans = _room_scans({"a": [-1.0, 0.0, 0.0], "b": [1.0, 0.2, 0.5]})
  right = np.linalg.inv(poses["a"]) @ poses["b"]  # b into a
  # A right-angle answer about the room's centre: its walls cut through a's empty room.
  wrong = np.linalg.inv(poses["a"]) @ _turn(90.0) @ poses["b"]
  assert scene.free_space_share(scans["b"], scans["a"], right, 0.30) < 0.01
  assert scene.free_space_share(scans["b"], scans["a"], wrong, 0.30) > 0.2
  for transform, used in ((right, True), (wrong, False)):
    result = scene.solve(["a", "b"], [("b", "a", _registration(transform, 0.99), None)], scans,
                         0.30, "a")
    (edge,) = result.edges
    assert edge.used == used and (edge.free_space > scene.FREE_SPACE_CONFLICT) == (not used)
    if not used:
      assert edge.why.startswith("occupies free space") and result.unplaced == ["b"]
      assert edge.to_dict()["free_space"] == pytest.approx(edge.free_space)
    off = scene.solve(["a", "b"], [("b", "a", _registration(transform, 0.99), None)], scans,
                      0.30, "a", free_space=False)
    assert off.edges[0].used and np.isnan(off.edges[0].free_space)


def test_free_space_reads_each_scans_sensor_position():
  poses, scans = _room_scans({"a": [-1.0, 0.0, 0.0], "b": [1.0, 0.2, 0.5]}, seed=1)
  wrong = np.linalg.inv(poses["a"]) @ _turn(90.0) @ poses["b"]
  # The same scans in frames whose origin is not the sensor: moved by `shift`, sensors given.
  shift = {"a": np.array([2.0, -1.0, 3.0]), "b": np.array([-0.5, 0.4, 1.5])}
  moved = {n: p + shift[n] for n, p in scans.items()}
  move = lambda n: np.block([[np.eye(3), shift[n][:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
  wrong_moved = move("a") @ wrong @ np.linalg.inv(move("b"))
  expected = scene.free_space_share(scans["b"], scans["a"], wrong, 0.30)
  assert scene.free_space_share(moved["b"], moved["a"], wrong_moved, 0.30, shift["b"],
                                shift["a"]) == pytest.approx(expected)
  registered = [("b", "a", _registration(wrong_moved, 0.99), None)]
  given = scene.solve(["a", "b"], registered, moved, 0.30, "a", sensors=shift)
  assert given.edges[0].free_space == pytest.approx(expected) and not given.edges[0].used


def test_a_right_loop_closure_corrects_the_trees_drift_instead_of_being_pruned():
  # Eight scans in a chain, each link 1.2 deg off about the room's vertical (a tree that drifts
  # by 8.4 deg along it), and the link from the last to the first right: the pose graph must
  # keep it (its residual is some 0.1 m, beyond the information matrices' 2 voxels) and spread
  # the drift, not prune it.
  poses, downs = _scene(8, seed=11)
  names = list(poses)
  turn = np.eye(4)
  a = np.deg2rad(1.2)
  turn[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
  link = lambda s, t, w: np.linalg.inv(poses[t]) @ w @ poses[s]  # x_t = T x_s, off by w
  registered = [(names[k + 1], names[k], _registration(link(names[k + 1], names[k], turn), 0.99),
                 None) for k in range(7)]
  registered.append((names[7], names[0], _registration(link(names[7], names[0], np.eye(4)), 0.9),
                     None))
  drifted = scene.solve(names, registered[:7], downs, 0.30, "s0", free_space=False)
  result = scene.solve(names, registered, downs, 0.30, "s0", free_space=False)
  closure = result.edges[-1]
  assert closure.why == "loop closure" and closure.used, closure.why
  before = _errors_to_truth(drifted, poses)
  after = _errors_to_truth(result, poses)
  assert before["s7"][0] > 8.0  # the chain's drift
  assert max(deg for deg, _ in after.values()) < 0.5 * before["s7"][0], (before, after)


def test_scans_far_from_their_sensor_are_not_checked_for_free_space(caplog):
  poses, scans = _room_scans({"a": [-1.0, 0.0, 0.0], "b": [1.0, 0.2, 0.5]}, seed=2)
  wrong = np.linalg.inv(poses["a"]) @ _turn(90.0) @ poses["b"]
  # Georeferenced: both scans 5 km from the origin of their coordinates, no sensors given.
  offset = np.array([5000.0, 0.0, 3000.0])
  far = {n: p + offset for n, p in scans.items()}
  move = np.eye(4)
  move[:3, 3] = offset
  registered = [("b", "a", _registration(move @ wrong @ np.linalg.inv(move), 0.99), None)]
  result = scene.solve(["a", "b"], registered, far, 0.30, "a")
  assert result.edges[0].used and np.isnan(result.edges[0].free_space)
  assert "free space not checked for 2 scans" in caplog.text


def test_free_space_says_so_when_it_rejects_most_edges(caplog):
  # Every edge above the bar rejected by free space: what a user sees when the scans are not in
  # their sensors' frames (here four right-angle answers), with the way out named.
  sensors = {"a": [-1.0, 0.0, 0.0], "b": [1.0, 0.2, 0.5], "c": [0.0, 0.1, -1.0], "d": [1.5, 0, 1]}
  poses, scans = _room_scans(sensors, seed=3)
  wrong = {n: np.linalg.inv(poses["a"]) @ _turn(90.0) @ poses[n] for n in "bcd"}
  registered = [(n, "a", _registration(wrong[n], 0.99), None) for n in "bcd"]
  registered += [("c", "b", _registration(np.linalg.inv(poses["b"]) @ _turn(90.0) @ poses["c"],
                                          0.99), None)]
  result = scene.solve(list(sensors), registered, scans, 0.30, "a")
  assert not any(e.used for e in result.edges)
  assert "free space rejected 4 of the 4 pairs above the graph's bar" in caplog.text
  assert "free_space=False" in caplog.text


@pytest.mark.parametrize("free_space", [True, False])
def test_reconstruct_passes_free_space_to_every_registration(monkeypatch, free_space):
  """`free_space=False` is for scans not in their sensors' frames: the graph's check and the
  verdict's share must both be off, so every registration is asked without the share."""
  from spinnet_jax.descriptor import presets  # pylint: disable=g-import-not-at-top
  from spinnet_jax.registration import pipeline  # pylint: disable=g-import-not-at-top
  poses, downs = _scene(3)
  asked = []

  class FakeCloudSet:
    def __init__(self, named, **kwargs):
      self.describer = type("D", (), {"preset": presets.get_preset("3dmatch")})()

    def get(self, name):
      return type("C", (), {"down": downs[name]})(), 0.0

    def align(self, source, target, **options):
      asked.append(options["free_space"])
      return _registration(_true(poses, source, target), 0.99)

  monkeypatch.setattr(pipeline, "CloudSet", FakeCloudSet)
  result = scene.reconstruct({n: downs[n] for n in downs}, pairs=[("s1", "s0"), ("s2", "s0")],
                             free_space=free_space)
  assert asked == [free_space, free_space]
  assert sorted(result.poses) == ["s0", "s1", "s2"]
