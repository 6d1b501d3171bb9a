"""`dcmjax.cpu`: the XLA:CPU settings, added only where XLA accepts them, and `materialise`."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dcmjax import cpu


def test_configure_adds_the_flags_and_keeps_what_is_set(monkeypatch):
  monkeypatch.setattr(cpu, "jaxlib_release", lambda: cpu.KNOWN_JAXLIB[0])
  env = {}
  assert cpu.configure(env) == cpu.FLAGS
  assert env["XLA_FLAGS"] == " ".join(cpu.FLAGS)
  assert cpu.configure(env) == ()  # once only
  env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
  cpu.configure(env)
  assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=4", *cpu.FLAGS]
  own = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true"}  # the user's choice stands
  assert cpu.configure(own) == ()
  assert own["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"


def test_an_unknown_jaxlib_gets_no_flags(monkeypatch):
  monkeypatch.setattr(cpu, "jaxlib_release", lambda: (99, 0))
  env = {}
  assert cpu.configure(env) == ()
  assert env == {}


@pytest.mark.skipif(cpu.jaxlib_release() not in cpu.KNOWN_JAXLIB,
                    reason="this jaxlib is not one dcmjax sets flags for")
def test_the_installed_xla_accepts_the_flags():
  """XLA aborts on a flag it does not know: a computation under the flags must run."""
  env = dict(os.environ, XLA_FLAGS=" ".join(cpu.FLAGS))
  code = "import jax.numpy as jnp; print(float(jnp.arange(3.0).sum()))"
  out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=120)
  assert out.returncode == 0, out.stderr[-2000:]
  assert out.stdout.strip() == "3.0"
  # The suite's own settings (tests/conftest.py), or the flag as the caller set it.
  names = {f.split("=")[0] for f in os.environ.get("XLA_FLAGS", "").split()}
  assert {f.split("=")[0] for f in cpu.FLAGS} <= names


def test_materialise_is_the_identity_and_is_kept_in_the_cpu_program():
  """Values and derivatives unchanged, under vmap and grad; the program lowered for XLA:CPU
  holds the optimization barrier, one lowered for an accelerator does not."""
  tree = {"a": jnp.arange(6.0).reshape(3, 2), "b": (jnp.array([1.5, -2.0, 0.0]),)}
  out = jax.jit(jax.vmap(cpu.materialise))(tree)
  jax.tree.map(np.testing.assert_array_equal, out, tree)
  grad = jax.grad(lambda x: jnp.sum(jnp.sin(cpu.materialise(x)) * x))(tree["a"])
  np.testing.assert_allclose(grad, np.cos(tree["a"]) * tree["a"] + np.sin(tree["a"]),
                             rtol=1e-6)
  text = jax.jit(lambda x: 2.0 * cpu.materialise(x)).lower(tree["a"]).as_text()
  assert ("optimization_barrier" in text) == (jax.default_backend() == "cpu")
