"""The command-line programs: one module per command, and what they share.

* `register`: `spinnet-register` (`python -m spinnet_jax.cli.register`), with `register_output`
  for what it writes (transforms, tables, correspondences, pictures, aligned clouds).
* `describe`: `spinnet-describe` (`python -m spinnet_jax.cli.describe`).
* `common`: what every entry point shares, `train.py` and `evaluate.py` included: quiet start-up,
  plain log lines, one-line user errors and the flag parser that gives them.

Entry points may change process-wide state (log handlers, filters); the library never does.
"""
