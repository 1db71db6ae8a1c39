"""How spinnet_jax compiles: per-executable XLA options, compile-once programs, the disk cache.

XLA options are chosen in one place, `compiler_options`, as a function of the backend and the
arithmetic precision, and passed to each of our own executables through
`jax.jit(..., compiler_options=...)`; nothing touches `XLA_FLAGS` or any other process-wide
setting. A jaxlib that does not know an option gets a logged warning and the program compiled with
XLA's defaults, never a crash. `Program` wraps such a jitted function: it announces its first
compilation for each input shape and counts its traces (the tests' compile counter). JAX's
persistent compilation cache under `$SPINNET_JAX_HOME` is process-wide, so only entry points
(the CLIs) switch it on, through `enable_persistent_cache`.
"""

from __future__ import annotations

import logging
import pathlib
from typing import Any, Callable, Literal

import jax

logger = logging.getLogger(__name__)

Precision = Literal["float32", "bfloat16"]

# XLA:CPU's YNNPACK fusions (on by default in jaxlib 0.10) run this network's float32
# convolutions slower than XLA's own kernels (docs/speed.md); bfloat16 dots, on
# the other hand, reach AMX speed only with YNNPACK on.
_YNN_FUSIONS_OFF = {"xla_cpu_experimental_ynn_fusion_type": ""}

# Option sets this jaxlib refused ("No such compile option"); programs then use XLA's defaults.
_REFUSED: set[tuple[tuple[str, Any], ...]] = set()


def compiler_options(backend: str | None = None,
                     precision: Precision = "float32") -> dict[str, Any]:
  """The XLA options our programs compile with on `backend` (default: JAX's default backend).

  Args:
    backend: "cpu", "gpu", "tpu" (None: `jax.default_backend()`).
    precision: the arithmetic the program's convolutions and dots use.

  Returns:
    Options for `jax.jit(..., compiler_options=...)` (empty where XLA's defaults are best).
  """
  backend = backend or jax.default_backend()
  if backend == "cpu" and precision == "float32":
    return dict(_YNN_FUSIONS_OFF)
  return {}


def _is_refusal(error: Exception) -> bool:
  return "No such compile option" in str(error)


class Program:
  """A function jitted once with our compiler options, reused for every call of the same shapes.

  Attributes:
    name: what the first-compilation log line calls it.
    traces: how many times the function was traced (once per new input shape or dtype).
  """

  def __init__(self, fun: Callable, name: str, *, precision: Precision = "float32",
               **jit_kwargs):
    self.name = name
    self.traces = 0
    self._fun = fun
    self._precision = precision
    self._jit_kwargs = jit_kwargs
    self._jitted: Callable | None = None
    self._options: dict[str, Any] | None = None

  def _traced(self, *args, **kwargs):
    self.traces += 1
    shapes = [getattr(a, "shape", None) for a in jax.tree.leaves(args)]
    logger.info("Compiling %s for input shapes %s (once per shape and process, or loaded from "
                "the persistent compilation cache where enabled).", self.name, shapes[:4])
    return self._fun(*args, **kwargs)

  def _build(self, options: dict[str, Any]) -> Callable:
    self._options = options
    self._jitted = jax.jit(self._traced, compiler_options=options or None, **self._jit_kwargs)
    return self._jitted

  @property
  def options(self) -> dict[str, Any]:
    """The XLA options this program is compiled with (after any fallback)."""
    if self._options is None:
      self._jit()
    return dict(self._options)

  def _jit(self) -> Callable:
    if self._jitted is None:
      options = compiler_options(precision=self._precision)
      if tuple(sorted(options.items())) in _REFUSED:
        options = {}
      self._build(options)
    return self._jitted

  def _with_fallback(self, method: Callable[[Callable], Any]) -> Any:
    jitted = self._jit()
    try:
      return method(jitted)
    except jax.errors.JaxRuntimeError as e:
      if not self._options or not _is_refusal(e):
        raise
      _REFUSED.add(tuple(sorted(self._options.items())))
      logger.warning("This jaxlib refused the XLA options %s (%s); compiling %s with XLA's "
                     "defaults, which may be slower.", self._options, str(e).splitlines()[0],
                     self.name)
      return method(self._build({}))

  def __call__(self, *args, **kwargs):
    return self._with_fallback(lambda jitted: jitted(*args, **kwargs))

  def compile(self, *args, **kwargs) -> jax.stages.Compiled:
    """The compiled executable for these arguments (to inspect its HLO or options)."""
    return self._with_fallback(lambda jitted: jitted.lower(*args, **kwargs).compile())


def enable_persistent_cache(directory: str | pathlib.Path | None = None) -> pathlib.Path:
  """Switches on JAX's persistent compilation cache, for entry points (it is process-wide).

  A second process then loads the compiled programs instead of spending 10-30 s compiling them.

  Args:
    directory: where to keep it (default: `$SPINNET_JAX_HOME/xla_cache`).

  Returns:
    The cache directory.
  """
  if directory is None:
    from spinnet_jax.weights import released  # pylint: disable=g-import-not-at-top
    directory = released.cache_dir() / "xla_cache"
  directory = pathlib.Path(directory).expanduser()
  try:
    directory.mkdir(parents=True, exist_ok=True)
  except OSError as e:
    logger.warning("Cannot create the compilation cache %s (%s); compiling without it.",
                   directory, e)
    return directory
  jax.config.update("jax_compilation_cache_dir", str(directory))
  # Our programs take seconds to compile; tiny helper programs are not worth a disk entry.
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
  logger.info("Compiled programs are cached in %s.", directory)
  return directory
