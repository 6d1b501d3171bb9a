"""Shared test set-up: float64 available, JAX's persistent compilation cache on."""

import os
import sys

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("DCMJAX_JAX_CACHE", os.path.expanduser("~/.cache/dcmjax/jax")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
sys.path.insert(0, os.path.dirname(__file__))
