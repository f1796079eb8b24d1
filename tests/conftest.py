"""Test configuration: physics comparisons run in float64, and silent rank broadcasting is an error."""
import os
import tempfile

import jax

# The CLI's compilation cache (jaxbiped.cli.compilation_cache_dir): CLI runs in tests (in process and as
# subprocesses) use a shared cache in the temp directory, not the user's ~/.cache.
os.environ.setdefault("JAXBIPED_CACHE_DIR", os.path.join(tempfile.gettempdir(), f"jaxbiped-test-xla-cache-{os.getuid()}"))

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
