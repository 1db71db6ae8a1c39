"""`spinnet-register --pairs FILE` and `--sequence`: many pairs, each cloud described once.

`run` registers the pairs of a --pairs file (or each --sequence scan onto the previous one) with
`spinnet_jax.register_many`, prints each pair's verdict and transform, writes the table and the
correspondences, and returns the exit status: 0 when every pair is likely correct, 3 otherwise.
"""

from __future__ import annotations

import pathlib

import numpy as np

from spinnet_jax.cli import common, register_output
from spinnet_jax.cli.register_output import unscale_transform
from spinnet_jax.errors import InputError


def read_pairs(path) -> list[tuple[str, str]]:
  """The (source, target) paths of a --pairs file, relative to its folder."""
  path = pathlib.Path(path)
  pairs = []
  for number, line in enumerate(path.read_text().splitlines(), start=1):
    fields = line.split("#", 1)[0].split()
    if not fields:
      continue
    if len(fields) != 2:
      raise InputError(f"--pairs {path}, line {number}: expected 'source target', got "
                       f"{line.strip()!r}.")
    pairs.append(tuple(str(p if p.is_absolute() else path.parent / p)
                       for p in map(pathlib.Path, fields)))
  if not pairs:
    raise InputError(f"--pairs {path}: no 'source target' lines.")
  return pairs


def run(args, keypoints, sensor, icp, load_model, scale_warning, stored) -> int:
  """--pairs and --sequence: every cloud described once; a table, and exit 3 if any pair fails."""
  from spinnet_jax.registration import pipeline  # pylint: disable=g-import-not-at-top
  pairs = read_pairs(args.pairs) if args.pairs is not None else None
  names = list(dict.fromkeys(p for pair in pairs for p in pair)) if pairs else args.clouds
  for name in names:
    if not pathlib.Path(name).is_file():
      raise FileNotFoundError(f"{name}: file not found.")
  units, model, clouds, sensors = common.read_scaled_clouds(args, names, load_model,
                                                           scale_warning, sensor)
  scale = units.factor
  results = pipeline.register_many(clouds, pairs, sequence=args.sequence, model=model,
                                   keypoints=keypoints, sensors=sensors, seed=args.seed, icp=icp,
                                   precision=args.precision, cache_dir=args.cache_dir,
                                   estimator=args.estimator, free_space=not args.no_free_space,
                                   **stored(args, names, scale))
  trusted = 0
  np.set_printoptions(precision=6, suppress=True)
  for r in results:
    if r.registration is None:
      print(f"{r.source} -> {r.target}: failed: {r.error}")
      continue
    trusted += r.registration.verdict.likely_correct
    print(f"{r.source} -> {r.target}: {r.registration.verdict.line()}")
    print(unscale_transform(r.registration.transform, scale))
  print(f"{trusted} of {len(results)} pairs registered and likely correct (translations in "
        f"{units.label}).")
  if args.table:
    print(f"wrote {register_output.write_table(results, args.table, scale, units=units.label)}")
  if args.correspondences:
    folder = pathlib.Path(args.correspondences)
    for n, r in enumerate(results):
      if r.registration is not None:
        name = f"{n:04d}_{pathlib.Path(r.source).stem}_{pathlib.Path(r.target).stem}.csv"
        register_output.write_correspondences(r.registration, folder / name, scale)
    print(f"wrote the correspondences of {len(results)} pairs to {folder}/ (coordinates in "
          f"{units.label})")
  return 0 if trusted == len(results) else 3
