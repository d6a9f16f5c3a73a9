"""Caveline data: datasets on disk, the synthetic cave renderer."""
