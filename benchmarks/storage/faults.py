"""Fault injection: damages checkpoints, clouds, caches and the weights cache, and grades each.

Trains a tiny run (the fixtures of tests/training/test_training.py: steps 2 and 4, a minute or two
on 2 cores), then injects every fault of issue 12 into copies of it, into a real 3DMatch fragment
and a real KITTI scan (../shared/data), into an evaluation cache and into a weights cache, and
prints one line per fault: `caught` (a clear error naming the file and the fix), `recovered`
(handled: fell back, recomputed or cleaned up, with a warning, nothing lost) or `silent` (used as if
nothing were wrong: a defect). Exits 1 if any line is silent.

Run:  python benchmarks/storage/faults.py [--shared ../shared] [--scratch /tmp/faults]
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import http.server
import logging
import multiprocessing
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import traceback

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "tests" / "training")]

# pylint: disable=g-import-not-at-top,wrong-import-position
import fault_injection as faults
import jax
from spinnet_jax.descriptor import checkpoints
from spinnet_jax.evaluation import runner
from spinnet_jax.storage import descriptor_cache
from spinnet_jax import io
from spinnet_jax.weights import released
from spinnet_jax.descriptor import model as model_lib
from spinnet_jax.training import loop
from test_training import tiny_config, write_scene

FRAGMENT = "data/3dmatch/fullres/7-scenes-redkitchen/cloud_bin_0.ply"
SMALL_FRAGMENT = "data/3dmatch/fragments_2p5cm/7-scenes-redkitchen/cloud_bin_0.npz"
SCAN = "data/kitti_lidar_overlapnet_demo/000000.bin"
RESULTS: list[tuple[str, str, str]] = []


class _Log(logging.Handler):
  """Collects the log records of one fault (the warnings that say what was recovered)."""

  def __init__(self):
    super().__init__(logging.INFO)
    self.text = ""

  def emit(self, record):
    self.text += record.getMessage() + "\n"


def fault(name: str):
  """Runs a check `() -> (grade, detail)` with logs captured; any surprise counts as silent."""

  def wrap(check):
    handler = _Log()
    logging.getLogger().addHandler(handler)
    try:
      grade, detail = check(handler)
    except Exception as e:  # pylint: disable=broad-except
      grade, detail = "silent", f"unexpected {type(e).__name__}: {str(e)[:200]}"
      traceback.print_exc(file=sys.stderr)
    finally:
      logging.getLogger().removeHandler(handler)
    RESULTS.append((name, grade, detail))
    print(f"{grade:9s} {name}: {detail}", flush=True)
    return check

  return wrap


def raises(fn, error, *needles) -> tuple[str, str]:
  """caught if `fn` raises `error` whose message holds every needle; else silent."""
  try:
    fn()
  except error as e:
    message = str(e)
    missing = [n for n in needles if str(n) not in message]
    return ("silent", f"message lacks {missing}: {message[:200]}") if missing else (
        "caught", message[:160].replace("\n", " ") + "...")
  return "silent", "no error"


def copy(workdir: pathlib.Path, scratch: pathlib.Path, name: str) -> pathlib.Path:
  target = scratch / name
  shutil.rmtree(target, ignore_errors=True)
  return pathlib.Path(shutil.copytree(workdir, target))


def variables(path: pathlib.Path):
  return checkpoints.network_variables(model_lib.restore_model(path).network)


def same(a, b) -> bool:
  return all(jax.tree.leaves(jax.tree.map(lambda x, y: np.array_equal(np.asarray(x),
                                                                      np.asarray(y)), a, b)))


def checkpoint_faults(root, cache, workdir, scratch):
  trainer = loop.Trainer(tiny_config(root, cache), steps_per_epoch=10)
  targets = dict(network_vars=trainer.network_vars(),
                 train_state={"opt_state": trainer.state["opt_state"],
                              "step": trainer.state["step"]})
  step2 = variables(workdir / "checkpoints" / "2")
  for name in faults.step_faults(pathlib.Path(".")):
    if "model" in name and "flip" in name:
      @fault(f"checkpoint: {name}, load_pretrained")
      def _(log, name=name):
        run = copy(workdir, scratch, "load")
        damaged = faults.step_faults(run / "checkpoints" / "4")[name]()
        return raises(lambda: model_lib.load_pretrained(run / "checkpoints" / "4"),
                      checkpoints.CheckpointIntegrityError, "step 4", damaged, "To fix")

    @fault(f"checkpoint: {name}, resume")
    def _(log, name=name):
      run = copy(workdir, scratch, "resume")
      faults.step_faults(run / "checkpoints" / "4")[name]()
      with checkpoints.TrainCheckpoints(run) as manager:
        step, restored = manager.restore_latest(**targets)
      aside = run / checkpoints.DAMAGED_SUBDIR / "4"
      if step != 2 or not aside.is_dir() or "resuming from step 2" not in log.text:
        return "silent", f"resumed from step {step}; damaged step kept aside: {aside.is_dir()}"
      if not same(jax.device_get(restored["network_vars"]), step2):
        return "silent", "step 2 did not restore intact"
      return "recovered", f"fell back to step 2; step 4 kept in {aside.relative_to(scratch)}"


def resume_faults(root, cache, workdir, scratch):
  @fault("resume: damaged latest step + partial metrics.jsonl line, full rerun")
  def _(log):
    run = copy(workdir, scratch, "rerun")
    faults.flip_bytes(faults.array_files(run / "checkpoints" / "4" / "train_state")[0])
    with open(run / "metrics.jsonl", "a") as f:
      f.write('{"step": 5, "loss": 0.')
    summary = loop.train_and_evaluate(tiny_config(root, cache), run)
    exact = same(variables(run / "checkpoints" / "4"), variables(workdir / "checkpoints" / "4"))
    if summary["start_step"] != 2 or not exact or "unreadable line" not in log.text:
      return "silent", f"start {summary['start_step']}, bit-exact {exact}"
    return "recovered", "resumed from step 2, step 4 bit-identical to the undamaged run"

  @fault("resume: config change that shapes the run (batch_size 4 -> 8)")
  def _(log):
    run = copy(workdir, scratch, "config")
    return raises(lambda: loop.train_and_evaluate(tiny_config(root, cache, batch_size=8), run),
                  checkpoints.ConfigMismatchError, "batch_size", "new workdir")

  @fault("resume: harmless config change (log_every_steps)")
  def _(log):
    run = copy(workdir, scratch, "harmless")
    summary = loop.train_and_evaluate(tiny_config(root, cache, log_every_steps=3), run)
    ok = summary["start_step"] == 4 and "log_every_steps changed from 1 to 3" in log.text
    return ("recovered", "allowed and logged") if ok else ("silent", log.text[-200:])


def cloud_faults(shared, scratch):
  fragment = shared / FRAGMENT
  half = scratch / "cloud_bin_0_half.ply"
  data = fragment.read_bytes()
  half.write_bytes(data[:len(data) // 2])

  @fault("cloud: real fragment cut to half its bytes")
  def _(log):
    return raises(lambda: io.read_point_cloud(half), io.PointCloudError, half, "truncated",
                  "again")

  @fault("cloud: header declares 100000 vertices over 1000 bytes")
  def _(log):
    lying = scratch / "lying.ply"
    lying.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100000\n"
                      b"property float x\nproperty float y\nproperty float z\nend_header\n" +
                      np.random.default_rng(0).bytes(1000))
    return raises(lambda: io.read_point_cloud(lying), io.PointCloudError, lying, "100000")

  @fault("cloud: truncated fragment through spinnet-register")
  def _(log):
    result = subprocess.run([sys.executable, "-m", "spinnet_jax.cli.register", str(half),
                             str(fragment)], capture_output=True, text=True, cwd=ROOT,
                            check=False, timeout=300)
    if result.returncode != 0 and "truncated" in result.stderr and "Traceback" not in \
        result.stderr:
      return "caught", f"exit {result.returncode}: {result.stderr.strip()[:120]}..."
    return "silent", f"exit {result.returncode}: {result.stderr[-200:]}"

  scan = io.read_point_cloud(shared / SCAN)
  for layout in ("float64 x 4", "float32 x 3"):
    @fault(f"cloud: real KITTI scan stored as {layout} .bin")
    def _(log, layout=layout):
      path = scratch / f"{layout.replace(' ', '')}.bin"
      records = np.column_stack([scan, np.full(len(scan), 0.5)])
      (records.astype(np.float64) if layout == "float64 x 4" else
       scan[:len(scan) // 4 * 4].astype(np.float32)).tofile(path)
      return raises(lambda: io.read_point_cloud(path), io.PointCloudError, path, "N x 4")


def _hammer(root: str, seed: int) -> int:
  """Writes one shared cache entry 150 times; returns the number of failed writes."""
  cache = descriptor_cache.DescriptorCache(pathlib.Path(root))
  path = pathlib.Path(root) / "shared.npz"
  descriptors = np.random.default_rng(seed).normal(size=(100, 32)).astype(np.float32)
  failures = 0
  for _ in range(150):
    try:
      cache._write(path, descriptors, np.zeros((100, 3)))  # pylint: disable=protected-access
    except OSError:
      failures += 1
  return failures


def cache_faults(shared, scratch):
  points = io.read_point_cloud(shared / SMALL_FRAGMENT)
  keypoints = points[np.random.default_rng(0).choice(len(points), 100, replace=False)]
  backend = runner.fpfh_backend(0.3)
  root = scratch / "eval_cache"
  shutil.rmtree(root, ignore_errors=True)
  reference = descriptor_cache.DescriptorCache(root).get_or_compute(backend, points, keypoints, 0)
  (entry,) = (root / backend.name).glob("*.npz")
  good = entry.read_bytes()

  def poison(values):
    with np.load(entry) as f:
      fields = {k: f[k] for k in f.files}
    np.savez(entry, **dict(fields, descriptors=values.astype(np.float32)))

  def bad_crc():
    data = bytearray(good)
    data[len(data) // 3] ^= 0xFF
    entry.write_bytes(bytes(data))

  injections = {
      "overwritten with NaN": lambda: poison(np.full_like(reference, np.nan)),
      "overwritten with random values": lambda: poison(
          np.random.default_rng(1).normal(size=reference.shape)),
      "zero bytes": lambda: entry.write_bytes(b""),
      "not a zip": lambda: entry.write_bytes(b"garbage"),
      "bad CRC": bad_crc,
  }
  for name, inject in injections.items():
    @fault(f"evaluation cache: entry {name} (real fragment, FPFH)")
    def _(log, inject=inject):
      entry.write_bytes(good)
      inject()
      cache = descriptor_cache.DescriptorCache(root)
      got = cache.get_or_compute(backend, points, keypoints, 0)
      if cache.recomputed == 1 and np.array_equal(got, reference) and str(entry) in log.text:
        return "recovered", "recomputed with a warning naming the entry"
      return "silent", f"recomputed {cache.recomputed}, equal {np.array_equal(got, reference)}"

  @fault("evaluation cache: two processes writing one entry 150 times each")
  def _(log):
    shared_root = scratch / "shared_cache"
    shutil.rmtree(shared_root, ignore_errors=True)
    shared_root.mkdir()
    with multiprocessing.get_context("spawn").Pool(2) as pool:
      failures = pool.starmap(_hammer, [(str(shared_root), 0), (str(shared_root), 1)])
    left = sorted(p.name for p in shared_root.iterdir())
    if sum(failures) == 0 and left == ["shared.npz"]:
      return "recovered", "0 of 300 writes failed, no temporary file left"
    return "silent", f"{failures} failures, files {left}"


@contextlib.contextmanager
def _env(**values):
  old = {k: os.environ.get(k) for k in values}
  os.environ.update(values)
  try:
    yield
  finally:
    for k, v in old.items():
      if v is None:
        os.environ.pop(k, None)
      else:
        os.environ[k] = v


def weights_faults(shared, scratch):
  @fault("weights cache: $SPINNET_JAX_HOME cannot be created")
  def _(log):
    blocker = scratch / "a_file"
    blocker.write_text("x")
    with _env(SPINNET_JAX_HOME=str(blocker / "home"),
              SPINNET_JAX_WEIGHTS_URL="http://127.0.0.1:9/"):
      return raises(lambda: released.fetch_official_weights("3DMatch"),
                    released.WeightsUnavailableError, blocker / "home", released.HOME_ENV)

  served = scratch / "served"
  shutil.rmtree(served, ignore_errors=True)
  served.mkdir()
  shutil.copy(shared / "weights" / "KITTI_best.pkl", served)
  handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(served))
  handler.log_message = lambda *a: None
  server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
  threading.Thread(target=server.serve_forever, daemon=True).start()
  home = scratch / "weights_home"
  shutil.rmtree(home, ignore_errors=True)
  home.mkdir()
  stale = home / ".KITTI_best.pkl.killed.part"
  stale.write_bytes(b"half")
  os.utime(stale, (time.time() - 7200,) * 2)
  try:
    with _env(SPINNET_JAX_HOME=str(home),
              SPINNET_JAX_WEIGHTS_URL=f"http://127.0.0.1:{server.server_address[1]}/"):
      path = released.fetch_official_weights("KITTI")
  finally:
    server.shutdown()

  @fault("weights cache: downloaded file's mode (shared cache)")
  def _(log):
    mode = path.stat().st_mode & 0o777
    return ("recovered", "0644") if mode == 0o644 else ("silent", oct(mode))

  @fault("weights cache: stale .part from a killed download")
  def _(log):
    return ("silent", f"{stale} left") if stale.exists() else ("recovered", "removed")

  @fault("weights by path: KITTI weights saved as 3DMatch_best.pkl")
  def _(log):
    disguised = scratch / "3DMatch_best.pkl"
    shutil.copy(shared / "weights" / "KITTI_best.pkl", disguised)
    name = model_lib.load_pretrained(disguised).preset.name
    if name == "kitti" and "SHA-256" in log.text:
      return "caught", "the kitti preset, chosen by SHA-256, with a warning"
    return "silent", f"preset {name}"


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--shared", type=pathlib.Path, default=ROOT.parent / "shared")
  parser.add_argument("--scratch", type=pathlib.Path,
                      default=pathlib.Path(tempfile.gettempdir()) / "spinnet_faults")
  args = parser.parse_args()
  logging.basicConfig(level=logging.ERROR, format="%(levelname)s %(name)s %(message)s")
  logging.getLogger("spinnet_jax").setLevel(logging.INFO)
  logging.getLogger().setLevel(logging.INFO)
  logging.getLogger().handlers[0].setLevel(logging.ERROR)  # only this script's lines on screen
  scratch = args.scratch
  shutil.rmtree(scratch, ignore_errors=True)
  scratch.mkdir(parents=True)
  start = time.time()
  root, cache, workdir = scratch / "fragments", scratch / "overlap", scratch / "trained"
  centres = [(0.9, 0.9), (1.3, 0.9), (1.3, 1.3), (0.9, 1.4)]
  for scene, seed in (("scene_a", 1), ("scene_b", 2), ("scene_val", 3)):
    write_scene(root, scene, seed, centres if scene != "scene_val" else centres[:3])
  loop.train_and_evaluate(tiny_config(root, cache), workdir)
  print(f"smoke workdir trained in {time.time() - start:.0f} s: {workdir}", flush=True)
  checkpoint_faults(root, cache, workdir, scratch)
  resume_faults(root, cache, workdir, scratch)
  cloud_faults(args.shared, scratch)
  cache_faults(args.shared, scratch)
  weights_faults(args.shared, scratch)
  silent = [name for name, grade, _ in RESULTS if grade == "silent"]
  print(f"{len(RESULTS)} faults: {len(RESULTS) - len(silent)} caught or recovered, "
        f"{len(silent)} silent; {time.time() - start:.0f} s in all")
  return 1 if silent else 0


if __name__ == "__main__":
  sys.exit(main())
