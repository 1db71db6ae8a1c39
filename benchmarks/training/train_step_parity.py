r"""The package's training step against steps of the official trainer (a float64 golden).

  python benchmarks/training/train_step_parity.py \
      --golden ../shared/golden/spinnet_train_step_golden.npz [--weights 3dmatch] [--json OUT]

The golden holds, for S steps of `ThreeDMatch/Train/trainer.py` from the released weights:
`anchors`/`positives` (S, B, n, 3) network inputs (keypoint in the last row), `loss` (S,), the
step-0 gradient of every parameter (`grad0/<torch name>`) and the whole state dict after the
last step (`after/<torch name>`, running statistics included). This script builds the trainer
`train.py` builds (`spinnet_jax.training.loop.Trainer`: the same jitted train step, Adam with
torch's weight decay, BatchNorm in train mode, two forward calls per step) from the same weights,
feeds it the same inputs and prints, per parameter tensor:

- the relative Frobenius error of the step-0 gradient (the one the first train step applies
  the optimiser to, returned by that step: `Trainer(return_gradients=True)`). A tensor whose
  true gradient is zero (a convolution bias before a training-mode BatchNorm: its gradient is
  float noise in any implementation) is measured against 1e-3 of the largest tensor's gradient
  norm instead, and left out of the update check, since Adam turns that noise into full-size
  steps;
- the parameters after the S steps: |ours - golden| / |golden - initial| (the error relative to
  the update the steps made);
- the BatchNorm running mean and variance after the S steps, relative Frobenius error.

Bounds (issue 26): step-0 loss 1e-4 relative, gradients 5e-3, parameters 5e-2 of the update,
running statistics 2e-3. Exit status 1 when any figure is out of bounds, 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

BOUNDS = {"loss": 1e-4, "gradient": 5e-3, "update": 5e-2, "statistics": 2e-3}
# A golden gradient below this share of the largest tensor's is taken as exactly zero.
ZERO_GRADIENT = 1e-4
# The floor a zero-gradient tensor is measured against, as a share of the largest gradient norm.
ZERO_FLOOR = 1e-3


def _flat(tree, prefix=""):
  out = {}
  for key, value in tree.items():
    name = f"{prefix}/{key}" if prefix else str(key)
    if isinstance(value, dict):
      out.update(_flat(value, name))
    else:
      out[name] = np.asarray(value, np.float64)
  return out


def _torch_to_ours(state_dict: dict, like: dict) -> dict:
  """{'params', 'batch_stats'} flat dicts from torch-named tensors (missing ones filled with 0).

  `like` is a complete torch state dict giving the shapes of entries `state_dict` lacks (a
  gradient dict has no running statistics).
  """
  # pylint: disable=g-import-not-at-top
  from flax import nnx
  from spinnet_jax.descriptor import checkpoints, network as network_lib, torch_layout
  full = {k: np.asarray(state_dict.get(k, np.zeros_like(v)), np.float32) for k, v in like.items()}
  net = network_lib.unfilled_spinnet()
  state = nnx.state(net)
  nnx.replace_by_pure_dict(state, torch_layout.torch_state_dict_to_variables(full))
  nnx.update(net, state)
  variables = checkpoints.network_variables(net)
  return {"params": _flat(variables["params"]), "batch_stats": _flat(variables["batch_stats"])}


def _relative(a: np.ndarray, b: np.ndarray, scale: float) -> float:
  return float(np.linalg.norm(a - b) / max(scale, 1e-30))


def load_golden(path: pathlib.Path) -> dict:
  golden = dict(np.load(path))
  missing = [k for k in ("anchors", "positives", "loss") if k not in golden]
  if missing or not any(k.startswith("grad0/") for k in golden) or not any(
      k.startswith("after/") for k in golden):
    raise ValueError(f"{path}: not a train-step golden (missing "
                     f"{missing or 'grad0/ or after/ entries'}); see the docstring for the keys.")
  return golden


def measure(golden: dict, weights: str) -> dict:
  """The package's own figures on the golden's inputs: step-0 loss and gradient, the losses of
  every step, and the parameters and statistics before and after the steps (flat dicts)."""
  # pylint: disable=g-import-not-at-top
  import jax
  from spinnet_jax.training import defaults, loop
  anchors, positives = golden["anchors"], golden["positives"]
  steps, batch_size = anchors.shape[:2]
  config = defaults.default_config("3dmatch")
  config.init_from = weights
  config.batch_size = int(batch_size)
  config.preset.points_per_patch = int(anchors.shape[2])
  # One long epoch: the learning rate stays the published 1e-3 for every step.
  # The step returns the gradient it applied: one compiled program gives step 0's gradient and
  # every step. The separate gradient program this used before compiled and ran the forward and
  # backward passes once more (the check took 82 s in the suite with it, 56 s without, on a
  # 2-core AVX2 EPYC).
  trainer = loop.Trainer(config, steps_per_epoch=10_000, devices=jax.devices()[:1],
                         return_gradients=True)

  def variables():
    v = jax.tree.map(np.asarray, jax.device_get(trainer.network_vars()))
    return {"params": _flat(v["params"]), "batch_stats": _flat(v["batch_stats"])}

  def batch(s: int) -> dict:
    a, p = anchors[s].astype(np.float32), positives[s].astype(np.float32)
    return trainer.device_batch(dict(
        anchor_offsets=a - a[:, -1:], positive_offsets=p - p[:, -1:],
        anchor_keypoints=a[:, -1], positive_keypoints=p[:, -1]))

  initial = variables()
  losses, grads = [], None
  for s in range(steps):
    trainer.state, metrics = trainer.train_step(trainer.state, batch(s))  # donates the state
    losses.append(float(jax.device_get(metrics["loss"])))
    if s == 0:
      grads = jax.tree.map(np.asarray, jax.device_get(metrics["gradients"]))
  return dict(loss0=losses[0], gradients=_flat(grads), losses=losses, initial=initial,
              final=variables())


def compare(golden: dict, ours: dict) -> list[dict]:
  """One row per checked figure: kind, tensor name, error, bound, ok."""
  after = {k[len("after/"):]: v for k, v in golden.items() if k.startswith("after/")}
  like = {k: v for k, v in after.items() if not k.endswith("num_batches_tracked")}
  gold_grad = _torch_to_ours({k[len("grad0/"):]: v for k, v in golden.items()
                              if k.startswith("grad0/")}, like)["params"]
  gold_after = _torch_to_ours(like, like)
  largest = max(np.linalg.norm(v) for v in gold_grad.values())
  rows = []
  loss_error = abs(ours["loss0"] - float(golden["loss"][0])) / abs(float(golden["loss"][0]))
  rows.append(dict(kind="loss", name="step-0 loss", error=loss_error, bound=BOUNDS["loss"]))
  for name in sorted(gold_grad):
    g, o = gold_grad[name], ours["gradients"][name]
    zero = bool(np.linalg.norm(g) <= ZERO_GRADIENT * largest)
    scale = ZERO_FLOOR * largest if zero else np.linalg.norm(g)
    rows.append(dict(kind="gradient", name=name, zero_gradient=zero, error=_relative(o, g, scale),
                     bound=BOUNDS["gradient"]))
    if not zero:
      moved = np.linalg.norm(gold_after["params"][name] - ours["initial"]["params"][name])
      rows.append(dict(kind="update", name=name, bound=BOUNDS["update"], error=_relative(
          ours["final"]["params"][name], gold_after["params"][name], moved)))
  for name in sorted(gold_after["batch_stats"]):
    g = gold_after["batch_stats"][name]
    rows.append(dict(kind="statistics", name=name, bound=BOUNDS["statistics"],
                     error=_relative(ours["final"]["batch_stats"][name], g, np.linalg.norm(g))))
  for row in rows:
    row["ok"] = bool(row["error"] <= row["bound"])
  return rows


def run(golden_path: pathlib.Path, weights: str) -> dict:
  """Every figure of the comparison, with pass/fail per line."""
  golden = load_golden(golden_path)
  ours = measure(golden, weights)
  rows = compare(golden, ours)
  return dict(golden=str(golden_path), steps=int(golden["anchors"].shape[0]),
              batch_size=int(golden["anchors"].shape[1]), losses=ours["losses"],
              golden_losses=[float(v) for v in golden["loss"]], rows=rows,
              ok=all(r["ok"] for r in rows))


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--golden", type=pathlib.Path, required=True)
  parser.add_argument("--weights", default="3dmatch",
                      help="the weights the golden started from: a preset name (cached official "
                           "weights) or a 3DMatch_best.pkl path")
  parser.add_argument("--json", type=pathlib.Path, default=None, help="also write the figures")
  args = parser.parse_args()
  if not args.golden.is_file():
    print(f"error: no golden at {args.golden}", file=sys.stderr)
    return 2
  try:
    result = run(args.golden, args.weights)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"{result['golden']}: {result['steps']} steps of batch {result['batch_size']}; losses "
        f"ours {['%.6f' % v for v in result['losses']]}, golden "
        f"{['%.6f' % v for v in result['golden_losses']]}")
  print(f"{'check':<11} {'tensor':<28} {'error':>10} {'bound':>8}  ok")
  for r in result["rows"]:
    note = " (zero true gradient: against 1e-3 of the largest norm)" if r.get("zero_gradient") \
        else ""
    print(f"{r['kind']:<11} {r['name']:<28} {r['error']:10.2e} {r['bound']:8.0e}  "
          f"{'yes' if r['ok'] else 'NO'}{note}")
  worst = {k: max(r["error"] for r in result["rows"] if r["kind"] == k) for k in BOUNDS}
  print("worst: " + ", ".join(f"{k} {v:.2e} (bound {BOUNDS[k]:.0e})" for k, v in worst.items()))
  print("PASS" if result["ok"] else "FAIL")
  if args.json:
    args.json.write_text(json.dumps(dict(result, worst=worst), indent=1))
  return 0 if result["ok"] else 1


if __name__ == "__main__":
  sys.exit(main())
