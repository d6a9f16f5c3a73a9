"""clvit: caveline detection for AUV navigation inside underwater caves (CL-ViT, IROS 2023)."""

__version__ = "0.1.0"
