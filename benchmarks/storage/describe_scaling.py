"""`spinnet-describe` on the shared 3DMatch fragments: 1 process vs 2 one-core processes, resume.

Runs, on the 34 fragments of the 62 staged pairs (or the first --max_fragments of them):
  1. one process on every core (`spinnet-describe LIST --output_dir one`);
  2. two processes through jax.distributed, each pinned to one core (`taskset -c i`);
  3. two processes again into a fresh folder, both killed (SIGKILL) once about half of the
     clouds are written, then the same command rerun: it must describe only the missing ones.
and prints one table: wall time, clouds described / skipped, per-process peak RSS (from the
kernel's rusage of each child), and whether the 2-process folder equals the 1-process one.

Run:  python benchmarks/storage/describe_scaling.py --out /tmp/describe_scaling [--keypoints 250]
          [--max_fragments 34] [--batch_size B]
Record `cat /proc/loadavg` beside its figures: the timings mean little on a loaded machine.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "3dmatch"


def _fragment_list(out: pathlib.Path, limit: int) -> pathlib.Path:
  sys.path.insert(0, str(ROOT))
  from spinnet_jax.datasets import threedmatch  # pylint: disable=g-import-not-at-top
  layout = threedmatch.layout_from_predator(DATA / "fragments_2p5cm", DATA / "benchmarks",
                                            out / "layout")
  dataset = threedmatch.ThreeDMatch(layout)
  files = [layout / "fragments" / scene / f"{fragment}.npz"
           for scene, fragment in dataset.fragments][:limit]
  listing = out / "fragments.txt"
  listing.write_text("".join(f"{f}\n" for f in files))
  return listing


def _port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _commands(listing, output_dir, args, processes: int) -> list[list[str]]:
  base = [sys.executable, "-m", "spinnet_jax.cli.describe", str(listing), "--output_dir",
          str(output_dir), "--keypoints", f"random:{args.keypoints}"]
  if args.batch_size:
    base += ["--batch_size", str(args.batch_size)]
  if processes == 1:
    return [base]
  address = f"127.0.0.1:{_port()}"
  return [["taskset", "-c", str(i % os.cpu_count()), *base, "--coordinator_address", address,
           "--num_processes", str(processes), "--process_id", str(i)] for i in range(processes)]


def _run(commands, log_dir: pathlib.Path, kill_when=None) -> dict:
  """Runs the processes; returns wall time, return codes, peak RSS (MB) and their output."""
  log_dir.mkdir(parents=True, exist_ok=True)
  env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
  start = time.perf_counter()
  logs = [open(log_dir / f"{i}.log", "w") for i in range(len(commands))]
  procs = [subprocess.Popen(c, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=ROOT,
                            start_new_session=True) for c, f in zip(commands, logs)]
  peaks, codes, killed = {}, {}, False
  while len(codes) < len(procs):
    for p in procs:
      if p.pid in codes:
        continue
      pid, status, usage = os.wait4(p.pid, os.WNOHANG)
      if pid:
        codes[p.pid] = os.waitstatus_to_exitcode(status)
        peaks[p.pid] = usage.ru_maxrss / 1024  # kB on Linux
    if kill_when is not None and not killed and kill_when():
      for p in procs:
        if p.pid not in codes:
          os.killpg(p.pid, signal.SIGKILL)
      killed = True
    time.sleep(0.2)
  for f in logs:
    f.close()
  text = "".join((log_dir / f"{i}.log").read_text() for i in range(len(commands)))
  return dict(seconds=time.perf_counter() - start, codes=[codes[p.pid] for p in procs],
              peak_mb=[peaks[p.pid] for p in procs], text=text, killed=killed)


def _counts(text: str) -> tuple[int, int]:
  described = sum(int(line.split(" described")[0].split()[-1]) for line in text.splitlines()
                  if " described, " in line)
  skipped = sum(int(line.split(" already done")[0].split()[-1]) for line in text.splitlines()
                if " already done" in line)
  return described, skipped


def _same(a: pathlib.Path, b: pathlib.Path) -> str:
  """'equal' (to the bit), or the largest descriptor difference; keypoints must be equal."""
  import numpy as np  # pylint: disable=g-import-not-at-top
  names = sorted(p.name for p in a.glob("*.npz"))
  if names != sorted(p.name for p in b.glob("*.npz")):
    return "different files"
  worst = 0.0
  for name in names:
    with np.load(a / name) as x, np.load(b / name) as y:
      if not np.array_equal(x["keypoints"], y["keypoints"]):
        return f"{name}: other keypoints"
      worst = max(worst, float(np.abs(x["descriptors"] - y["descriptors"]).max()))
  return "equal" if worst == 0 else f"within {worst:.1e} (max |diff| of a descriptor value)"


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", type=pathlib.Path, required=True)
  parser.add_argument("--keypoints", type=int, default=250)
  parser.add_argument("--max_fragments", type=int, default=34)
  parser.add_argument("--batch_size", type=int, default=None)
  args = parser.parse_args()
  args.out.mkdir(parents=True, exist_ok=True)
  listing = _fragment_list(args.out, args.max_fragments)
  total = len(listing.read_text().split())
  print(f"{total} fragments, {args.keypoints} keypoints each; {os.cpu_count()} cores; "
        f"load average before: {open('/proc/loadavg').read().split()[:3]}", flush=True)
  rows = []
  for name, processes in (("1 process, all cores", 1), ("2 processes, 1 core each", 2)):
    result = _run(_commands(listing, args.out / f"p{processes}", args, processes),
                  args.out / f"log_p{processes}")
    rows.append((name, result))
    print(f"  {name}: {result['seconds']:.0f} s, codes {result['codes']}", flush=True)
  resumed = args.out / "resume"
  half = lambda: len(list(resumed.glob("*.npz"))) >= total // 2
  killed = _run(_commands(listing, resumed, args, 2), args.out / "log_killed", kill_when=half)
  left = len(list(resumed.glob("*.npz")))
  rows.append((f"2 processes, killed at {left}/{total}", killed))
  rows.append(("  rerun of the same command", _run(_commands(listing, resumed, args, 2),
                                                   args.out / "log_rerun")))
  print(f"\nload average after: {open('/proc/loadavg').read().split()[:3]}")
  print(f"{'run':36} {'wall s':>8} {'described':>9} {'skipped':>8} {'peak RSS MB':>16}  exit")
  for name, r in rows:
    described, skipped = _counts(r["text"])
    peaks = "/".join(f"{p:.0f}" for p in r["peak_mb"])
    print(f"{name:36} {r['seconds']:8.0f} {described:9d} {skipped:8d} {peaks:>16}  "
          f"{'killed' if r['killed'] else r['codes']}")
  one, two = rows[0][1]["seconds"], rows[1][1]["seconds"]
  print(f"2 one-core processes vs 1 two-core process: {one / two:.2f}x.\n2-process folder vs "
        f"1-process folder: {_same(args.out / 'p1', args.out / 'p2')} (XLA:CPU's results depend "
        f"on its thread count: 1 core vs 2).\nKilled-and-rerun 2-process folder vs the "
        f"uninterrupted 2-process one: {_same(args.out / 'p2', resumed)}.")


if __name__ == "__main__":
  main()
