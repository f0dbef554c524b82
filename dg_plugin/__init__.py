"""DynamicGlue: sparse graph-attention feature matching for dynamic scenes."""

__version__ = "0.1.0"
