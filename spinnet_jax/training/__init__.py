"""Training SpinNet from raw fragments: data pipeline, loss, optimiser and the train loop.

`train_and_evaluate(config, workdir)` (in `loop`) is the library entry point that `train.py`
calls; `data` turns a raw data-set layout into batches of (anchor, positive) patches, `losses`
and `optim` hold the published objective and optimiser, `splits` the published scene lists.
"""
