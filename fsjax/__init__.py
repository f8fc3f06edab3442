"""fsjax: real-time freespace segmentation (obstacles and drop-offs) in JAX/Flax."""

__version__ = "0.1.0"
