"""Learning shown on real scenes: train on four 3DMatch test scenes, select on a fifth, evaluate
on the sixth (held out), against the random initialisation, FPFH and the released weights.

  python benchmarks/training/learning_run.py --out /tmp/learning [--steps 1200]
      [--num_keypoints 250] [--train_scenes A,B,C,D] [--val_scene E] [--held_out F]
      [--released_json SIX_SCENES_JSON]
  python benchmarks/training/learning_run.py --out /tmp/learning --report_only  # table, PNG again

Data: `../shared/data/3dmatch/test_2p5cm/` (every fragment of six test scenes, 2.5 cm) staged as
the raw training layout (`<scene>/cloud_bin_<i>.npz` with `cloud_bin_<i>.pose.npy`), and the
benchmark's pairs of the held-out scene (`../shared/data/3dmatch/benchmarks/`). These are test
scenes: the run shows that training learns, not the paper's model (which trains on the 3DMatch
training scenes at the full grid on a GPU).

1. `python train.py --config configs/smoke.py` with the staged scenes and `--steps` steps (timed;
   the smoke geometry, 9 x 16 x 16 cylinders with 8 points per voxel and 256 points per patch: the
   grid that trains on 2 CPU cores in about an hour);
2. the random initialisation of the same seed and geometry saved as a model directory;
3. `evaluate.py --dataset 3dmatch --noregister` on the held-out scene's 3DMatch pairs for the
   trained model, the random initialisation and FPFH; the released weights' figures are read
   from a `benchmarks/evaluation/six_scenes.py` result of that scene (`--released_json`, the default
   protocol at the same keypoint count) or, without it, evaluated here (full grid: slow);
4. `<out>/learning.md` (the table) and `<out>/loss_curve.png` (training loss per log window and
   validation loss per epoch against the step).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import time
import zlib

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
DATA = ROOT.parent / "shared" / "data" / "3dmatch"
TRAIN = ("7-scenes-redkitchen", "sun3d-home_at-home_at_scan1_2013_jan_1",
         "sun3d-home_md-home_md_scan9_2012_sep_30", "sun3d-mit_76_studyroom-76-1studyroom2")
VAL = "sun3d-hotel_uc-scan3"
HELD_OUT = "sun3d-hotel_umd-maryland_hotel1"


def stage(data: pathlib.Path, scenes, out: pathlib.Path) -> pathlib.Path:
  """The raw training layout: each npz linked, its embedded pose written as .pose.npy."""
  for scene in scenes:
    folder = out / scene
    folder.mkdir(parents=True, exist_ok=True)
    for npz in sorted((data / "test_2p5cm" / scene).glob("cloud_bin_*.npz")):
      link = folder / npz.name
      if not link.exists():
        link.symlink_to(npz.resolve())
      pose = folder / f"{npz.stem}.pose.npy"
      if not pose.exists():
        with np.load(npz) as z:
          np.save(pose, z["pose_fragment_to_scene"])
  return out


def _evaluate(layout, scene, label, out, extra, num_keypoints) -> dict:
  output = out / f"heldout_{label}.json"
  if not output.exists():
    subprocess.run([sys.executable, str(ROOT / "evaluate.py"), "--dataset", "3dmatch",
                    "--data_dir", str(layout), "--scenes", scene, "--num_keypoints",
                    str(num_keypoints), "--noregister", "--output", str(output)] + extra,
                   check=True)
  return json.loads(output.read_text())["overall"]


# --- a dependency-free PNG of the loss curves --------------------------------------------------

_DIGITS = {  # 3 x 5 bitmaps, rows top to bottom
    "0": "111101101101111", "1": "010110010010111", "2": "111001111100111",
    "3": "111001111001111", "4": "101101111001001", "5": "111100111001111",
    "6": "111100111101111", "7": "111001001001001", "8": "111101111101111",
    "9": "111101111001111", ".": "000000000000010", "-": "000000111000000",
}


def _text(image, x, y, text, colour, scale=2):
  for char in text:
    bits = _DIGITS.get(char)
    if bits is not None:
      for r in range(5):
        for c in range(3):
          if bits[3 * r + c] == "1":
            image[y + r * scale:y + (r + 1) * scale, x + c * scale:x + (c + 1) * scale] = colour
    x += 4 * scale


def _line(image, x0, y0, x1, y1, colour, width=2):
  n = int(max(abs(x1 - x0), abs(y1 - y0))) + 1
  for t in np.linspace(0, 1, n):
    x, y = int(round(x0 + t * (x1 - x0))), int(round(y0 + t * (y1 - y0)))
    image[max(0, y - width // 2):y + width // 2 + 1, max(0, x - width // 2):x + width // 2 + 1] = \
        colour


def loss_png(path: pathlib.Path, train, val, size=(900, 500)) -> None:
  """Training loss (blue) and validation loss (orange, dots) against the step; tick labels on
  both axes. `train`, `val`: lists of (step, loss)."""
  width, height = size
  left, right, top, bottom = 70, 20, 20, 50
  image = np.full((height, width, 3), 255, np.uint8)
  steps = [s for s, _ in train + val]
  losses = [v for _, v in train + val]
  x_max = max(steps)
  y_min, y_max = min(losses), max(losses)
  pad = 0.05 * (y_max - y_min or 1.0)
  y_min, y_max = y_min - pad, y_max + pad
  px = lambda s: left + (width - left - right) * s / x_max  # noqa: E731
  py = lambda v: top + (height - top - bottom) * (y_max - v) / (y_max - y_min)  # noqa: E731
  grey, black = (220, 220, 220), (0, 0, 0)
  for k in range(6):
    v = y_min + (y_max - y_min) * k / 5
    _line(image, left, py(v), width - right, py(v), grey, 1)
    _text(image, 5, int(py(v)) - 5, f"{v:.3f}", black)
    s = x_max * k / 5
    _line(image, px(s), top, px(s), height - bottom, grey, 1)
    _text(image, int(px(s)) - 10, height - bottom + 10, f"{s:.0f}", black)
  _line(image, left, top, left, height - bottom, black, 1)
  _line(image, left, height - bottom, width - right, height - bottom, black, 1)
  for (s0, v0), (s1, v1) in zip(train, train[1:]):
    _line(image, px(s0), py(v0), px(s1), py(v1), (31, 119, 180), 2)
  for (s0, v0), (s1, v1) in zip(val, val[1:]):
    _line(image, px(s0), py(v0), px(s1), py(v1), (255, 127, 14), 2)
  for s, v in val:
    x, y = int(px(s)), int(py(v))
    image[y - 4:y + 5, x - 4:x + 5] = (255, 127, 14)
  raw = b"".join(b"\x00" + image[r].tobytes() for r in range(height))
  chunk = lambda kind, data: (len(data).to_bytes(4, "big") + kind + data +  # noqa: E731
                              zlib.crc32(kind + data).to_bytes(4, "big"))
  header = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
  path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) +
                   chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def report(args) -> str:
  run = args.out / "run"
  rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
  train = [(r["step"], r["loss"]) for r in rows if "loss" in r]
  val = [(r["step"], r["val_loss"]) for r in rows if "val_loss" in r]
  loss_png(args.out / "loss_curve.png", train, val)
  timing = json.loads((args.out / "timing.json").read_text())
  results = json.loads((args.out / "heldout.json").read_text())
  lines = [f"Held-out scene {args.held_out}: {results['trained']['pairs']} 3DMatch pairs, "
           f"{args.num_keypoints} keypoints per fragment (default protocol: FMR at inlier "
           "distance 0.1 m and inlier ratio 0.05).", "",
           "| descriptor | FMR | IR |", "|---|---|---|"]
  names = {"random": "random initialisation (smoke geometry, seed 0)",
           "trained": f"trained here (smoke geometry, best step {timing['best_step']})",
           "fpfh": "FPFH (open3d)", "released": "released 3DMatch weights (full grid)"}
  for key in ("random", "trained", "fpfh", "released"):
    if key in results:
      r = results[key]
      lines.append(f"| {names[key]} | {100 * r['FMR']:.1f} % | {100 * r['IR']:.1f} % |")
  lines += ["", f"Training: {timing['steps']} steps in {timing['minutes']:.0f} min; loss "
            f"{train[0][1]:.3f} (step {train[0][0]}) -> {train[-1][1]:.3f} (step {train[-1][0]}); "
            f"validation loss {val[0][1]:.3f} (step {val[0][0]}) -> best "
            f"{min(v for _, v in val):.3f}."]
  text = "\n".join(lines)
  (args.out / "learning.md").write_text(text + "\n")
  return text


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--out", type=pathlib.Path, required=True)
  parser.add_argument("--data", type=pathlib.Path, default=DATA)
  parser.add_argument("--steps", type=int, default=1200)
  parser.add_argument("--num_keypoints", type=int, default=250)
  parser.add_argument("--train_scenes", default=",".join(TRAIN))
  parser.add_argument("--val_scene", default=VAL)
  parser.add_argument("--held_out", default=HELD_OUT)
  parser.add_argument("--released_json", type=pathlib.Path, default=None,
                      help="a benchmarks/evaluation/six_scenes.py result of the held-out scene "
                           "(default protocol, same keypoints): the released weights' FMR and IR")
  parser.add_argument("--report_only", action="store_true")
  args = parser.parse_args()
  sys.path.insert(0, str(ROOT))
  if not args.report_only:
    run_all(args)
  print(report(args))


def run_all(args) -> None:
  # pylint: disable=g-import-not-at-top
  from flax import nnx
  from spinnet_jax.descriptor import checkpoints, model, network
  from spinnet_jax.datasets import threedmatch
  args.out.mkdir(parents=True, exist_ok=True)
  train_scenes = args.train_scenes.split(",")
  layout = stage(args.data, train_scenes + [args.val_scene], args.out / "train_layout")
  run = args.out / "run"
  command = [sys.executable, str(ROOT / "train.py"), "--config", str(ROOT / "configs/smoke.py"),
             "--workdir", str(run), f"--config.data.root={layout}",
             f"--config.data.train_scenes={tuple(train_scenes)!r}",
             f"--config.data.val_scenes={(args.val_scene,)!r}",
             f"--config.num_train_steps={args.steps}", "--config.checkpoint_every_steps=100",
             "--config.eval.every_steps=-1"]  # validation once per epoch
  timing_path = args.out / "timing.json"
  if not timing_path.exists():
    start = time.time()
    subprocess.run(command, check=True)
    timing_path.write_text(json.dumps({"minutes": (time.time() - start) / 60, "steps": args.steps,
                                       "best_step": checkpoints.best_step(run),
                                       "command": " ".join(command[1:])}))
  trained = model.restore_model(run)
  random_net = network.SpinNet(rngs=nnx.Rngs(0))  # the smoke config's seed
  random_net.eval()
  random_dir = args.out / "random_init"
  if not random_dir.exists():
    checkpoints.save_model(model.SpinNetModel(random_net, trained.preset,
                                              "random initialisation (seed 0)"), random_dir)
  heldout = threedmatch.layout_from_predator(args.data / "test_2p5cm", args.data / "benchmarks",
                                             args.out / "eval_layout")
  results = {}
  for label, extra in (("trained", ["--model", str(run), "--descriptor", "spinnet"]),
                       ("random", ["--model", str(random_dir), "--descriptor", "spinnet"]),
                       ("fpfh", ["--descriptor", "fpfh"])):
    results[label] = _evaluate(heldout, args.held_out, label, args.out, extra, args.num_keypoints)
  if args.released_json:
    scene = json.loads(args.released_json.read_text())["scenes"][args.held_out]
    results["released"] = {"FMR": scene["FMR"], "IR": scene["IR"], "pairs": scene["pairs"],
                           "source": str(args.released_json)}
  else:
    results["released"] = _evaluate(heldout, args.held_out, "released", args.out,
                                    ["--descriptor", "spinnet"], args.num_keypoints)
  (args.out / "heldout.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
  main()
