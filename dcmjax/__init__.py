"""dcmjax: DCM push recovery as pure, batched, differentiable JAX."""

__version__ = "0.1.0"
